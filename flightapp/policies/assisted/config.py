"""freqnav-assisted's tuning (flightapp/policies/assisted/policy.py): mission TOML ``[config.assisted]``."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AssistedConfig:
    #: Radius (m) of the prior's area FreqNav is given around the baseline's confirmed object. Small:
    #: the object is confirmed, so FreqNav should land on it, not look around it for another (with the
    #: training prior's 40 m it wandered off).
    handover_radius_m: float = 10.0
    #: FreqNav answers, counted from the baseline's first confirmation, before the baseline flies the
    #: rest of the mission (the red-truck mission stops after about 30).
    handover_patience: int = 40
    #: Over a confirmed object and higher than this (m) above the baseline's final_alt_m, the baseline's
    #: own descent flies first: handed the flight at the search height, FreqNav flew off and came back,
    #: a state its demonstrations (always descending on the approach) hardly show; from a few metres
    #: over the baseline's final height it mostly stops within 1-3 answers.
    descent_handover_margin_m: float = 2.0
    #: FreqNav's stop requests on what the baseline has not confirmed before the baseline searches again
    #: (nothing confirmed) or takes over (away from the confirmed object).
    stuck_stops: int = 5
