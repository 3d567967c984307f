"""Model inputs: view stacking, the history vector h_t, action normalisation, the batch layout.

Batch dict consumed by ``FreqNavModel.forward_train`` / ``predict`` (B samples):

=================  ==========================  =========  ==============================================
key                shape                       dtype      meaning
=================  ==========================  =========  ==============================================
front, down        (B, 224, 224, 3)            uint8      RGB views (HWC), stacked front-on-top inside
instruction        list[str] of length B       str        target description g
state              (B, 6)                      float32    p_t = Observation.state_vector()
history            (B, 7)                      float32    h_t = history_vector(prior, previous action)
action             (B, K, 3) or (B, 3)         float32    expert <dx m, dz m, dyaw rad> (train only)
stop               (B,)                        float32    1 = expert stops at this step (train only)
heatmap            (B, 16, 8)                  float32    heatmap_target(...) of the waypoint h_g=3
                                                          steps ahead; all-zero rows are unsupervised
target_visible     (B,)                        float32    optional; 1 = target in either view (the
                                                          grounded head; absent = loss skipped)
=================  ==========================  =========  ==============================================

Numpy arrays or torch tensors are both accepted; ``to_tensors`` moves them to the model's device.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
from torch import Tensor

from flightapp.freqnav.config import FreqNavConfig

HISTORY_DIM = 7


def history_vector(prior: Any | None, prev_action_norm: np.ndarray | None = None) -> np.ndarray:
    """h_t: the direction prior eta_t and the previous executed action (normalised to [-1, 1]).

    [sin eta, cos eta, has_prior, inside_radius (+1 / -1 / 0 unknown), prev dx, prev dz, prev dyaw].
    ``prior`` is a mission.spec.DirectionPrior (or None); the previous action is zeros at episode start.
    """
    h = np.zeros(HISTORY_DIM, dtype=np.float32)
    if prior is not None:
        h[0], h[1], h[2] = math.sin(prior.eta_rad), math.cos(prior.eta_rad), 1.0
        h[3] = 0.0 if prior.inside_radius is None else (1.0 if prior.inside_radius else -1.0)
    if prev_action_norm is not None:
        h[4:7] = np.asarray(prev_action_norm, dtype=np.float32).reshape(-1)[:3]
    return h


class ActionNormalizer:
    """Affine map of each command to [-1, 1] over its ActionSpec range (dx [-1, 6] m -> [-1, 1], ...).

    The flow is learned in this space so the three commands have comparable scale and the Euler
    sample can be clipped to [-1, 1], i.e. exactly to the command range, before denormalising.
    """

    def __init__(self, config: FreqNavConfig) -> None:
        lo, hi = zip(config.dx_range, config.dz_range, config.dyaw_range)
        self.lo = torch.tensor(lo, dtype=torch.float32)
        self.hi = torch.tensor(hi, dtype=torch.float32)

    def normalize(self, a: Tensor) -> Tensor:
        lo, hi = self.lo.to(a.device, a.dtype), self.hi.to(a.device, a.dtype)
        return 2.0 * (a - lo) / (hi - lo) - 1.0

    def denormalize(self, a: Tensor) -> Tensor:
        lo, hi = self.lo.to(a.device, a.dtype), self.hi.to(a.device, a.dtype)
        return lo + (a.clamp(-1.0, 1.0) + 1.0) * 0.5 * (hi - lo)


def stack_views(front: Tensor, down: Tensor) -> Tensor:
    """(B, 224, 224, 3) x2 -> (B, 448, 224, 3): front on top, down below (as the preprint stacks them)."""
    return torch.cat([front, down], dim=1)


def _as_tensor(x: Any, device: torch.device, dtype: torch.dtype | None = None) -> Tensor:
    t = x if isinstance(x, Tensor) else torch.as_tensor(np.asarray(x))
    return t.to(device=device, dtype=dtype) if dtype is not None else t.to(device)


def to_tensors(batch: Mapping[str, Any], device: torch.device) -> dict[str, Any]:
    """Batch dict with arrays turned into tensors on ``device`` (images stay uint8)."""
    out: dict[str, Any] = {}
    for k, v in batch.items():
        if k == "instruction":
            out[k] = [v] if isinstance(v, str) else list(v)
        elif k in ("front", "down"):
            t = _as_tensor(v, device)
            out[k] = t[None] if t.ndim == 3 else t
        elif v is None:
            continue
        else:
            out[k] = _as_tensor(v, device, torch.float32)
    return out
