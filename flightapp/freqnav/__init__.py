"""FreqNav: frequency-routed aerial VLN policy (Frequency Token Router, Phase-dependent Grounding,
DiT flow-matching action head), after the preprint in shared/seed/freqnav-preprint.tex.

Modules: config (FreqNavConfig, tiny/paper presets), router, backbones, grounding, dit, inputs
(batch layout, action normalisation), model (FreqNavModel), checkpoint, policy (FreqNavPolicy),
bench (latency benchmark). Import the submodules directly; this package import stays cheap.
"""

from flightapp.freqnav.config import FreqNavConfig, paper, tiny

__all__ = ["FreqNavConfig", "paper", "tiny"]
