"""Phase-dependent Grounding (preprint Sec. 3.2): grounding queries and the heatmap they predict.

128 learnable queries sit on a 16x8 grid matching the stacked 448x224 image (rows 0-7 front view,
rows 8-15 down view) and carry a 2-D sinusoidal positional encoding. They are appended after the
instruction and the routed visual tokens; their final hidden states Q_t feed the action head. A
heatmap head on Q_t predicts where the expert waypoint ``h_g`` steps ahead projects onto the
stacked views (softmax over the 128 cells), supervised by a Gaussian target (cross-entropy).
A grounded head (target visible in either view) gives the state machine its SEARCH->REACH signal.
"""

from __future__ import annotations

import math

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flightapp.freqnav.config import GRID, VIEW_PX, FreqNavConfig


def sincos_2d(rows: int, cols: int, dim: int) -> Tensor:
    """(rows*cols, dim) 2-D sinusoidal encoding: half the channels encode the row, half the column."""
    if dim % 4:
        raise ValueError(f"2-D sinusoidal encoding needs dim divisible by 4, got {dim}")
    quarter = dim // 4
    omega = 1.0 / (10000 ** (torch.arange(quarter, dtype=torch.float64) / quarter))
    r, c = torch.meshgrid(torch.arange(rows, dtype=torch.float64), torch.arange(cols, dtype=torch.float64),
                          indexing="ij")
    out_r, out_c = r.flatten()[:, None] * omega[None], c.flatten()[:, None] * omega[None]
    return torch.cat([out_r.sin(), out_r.cos(), out_c.sin(), out_c.cos()], dim=1).float()


def heatmap_target(uv_front: tuple[float, float] | None, uv_down: tuple[float, float] | None,
                   sigma: float = 28.0, rows: int = 2 * GRID, cols: int = GRID,
                   view_px: int = VIEW_PX) -> np.ndarray:
    """Gaussian target (rows x cols, sums to 1) for a waypoint seen at pixel (u, v) in a 224 px view.

    ``uv_front`` / ``uv_down`` are (u = column, v = row) pixel coordinates in that view, or None when
    the waypoint does not project into it. ``sigma`` is in view pixels (28 = one grid cell). Each view's
    Gaussian stays on its own 8 rows (the seam between views is not a spatial neighbour). Returns all
    zeros when neither view sees the waypoint: the model treats that sample as unsupervised.
    """
    half = rows // 2
    cell = view_px / cols
    centres = (np.arange(cols) + 0.5) * cell
    out = np.zeros((rows, cols), dtype=np.float64)
    for k, uv in enumerate((uv_front, uv_down)):
        if uv is None:
            continue
        u, v = float(uv[0]), float(uv[1])
        if not (np.isfinite(u) and np.isfinite(v)):
            continue
        cy = (np.arange(half) + 0.5) * (view_px / half)
        g = np.exp(-((cy[:, None] - v) ** 2 + (centres[None, :] - u) ** 2) / (2.0 * sigma ** 2))
        out[k * half:(k + 1) * half] += g / max(g.sum(), 1e-12)
    total = out.sum()
    return (out / total).astype(np.float32) if total > 0 else out.astype(np.float32)


def target_mask_grid(front: np.ndarray, down: np.ndarray, cols: int = GRID) -> np.ndarray:
    """(16, 8) float32: 1 where a cell of the stacked views holds any visible target pixel, front on
    top; the grid of the grounding queries, so each query can be told whether the named object is
    in its cell."""
    out = []
    for m in (front, down):
        h, w = m.shape
        out.append(m.reshape(cols, h // cols, cols, w // cols).any(axis=(1, 3)))
    return np.concatenate(out).astype(np.float32)


# Target cells are ~2 % of the 128; weighting them x10 makes the head find them without drowning the
# absent-target negatives (all-zero masks). mask_probs() takes the weight's log off again.
MASK_POS_WEIGHT = 10.0


def target_mask_loss(logits: Tensor, target: Tensor, valid: Tensor) -> Tensor:
    """Per-cell BCE (target cells weighted MASK_POS_WEIGHT) over the samples with a mask label."""
    if not bool(valid.any()):
        return logits.sum() * 0.0
    pos_weight = torch.tensor(MASK_POS_WEIGHT, device=logits.device)
    return F.binary_cross_entropy_with_logits(logits[valid].flatten(1), target[valid].flatten(1).float(),
                                              pos_weight=pos_weight)


def mask_probs(logits: Tensor) -> Tensor:
    """Calibrated per-cell probabilities from the mask head's logits (pos-weight shift removed)."""
    return torch.sigmoid(logits - math.log(MASK_POS_WEIGHT))


class GroundingQueries(nn.Module):
    """The 128 learnable queries (+ 2-D PE), the heatmap head and the grounded head on Q_t."""

    def __init__(self, config: FreqNavConfig, hidden: int, embed_scale: float = 1.0) -> None:
        super().__init__()
        self.rows, self.cols = config.query_rows, config.query_cols
        # queries and their PE start at the backbone's token-embedding scale (Qwen's table is ~0.02,
        # far below a unit sinusoid), so they neither vanish nor dominate the residual stream
        self.queries = nn.Parameter(torch.randn(config.n_queries, hidden) * 0.5 * embed_scale)
        self.register_buffer("pe", sincos_2d(self.rows, self.cols, hidden), persistent=False)
        self.pe_scale = nn.Parameter(torch.tensor(float(embed_scale)))
        self.heatmap_head = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden // 2), nn.GELU(),
                                          nn.Linear(hidden // 2, 1))
        self.grounded_head = nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, hidden // 2), nn.GELU(),
                                           nn.Linear(hidden // 2, 1))
        # Not in the preprint: with target_mask_weight > 0 each query also says whether the named
        # object is in its cell, a dense grounding signal that a from-scratch backbone needs to tell
        # the red truck from the blue one (the waypoint heatmap alone does not make it look at colour).
        self.mask_head = (nn.Sequential(nn.LayerNorm(hidden), nn.Linear(hidden, 1))
                          if config.target_mask_weight > 0 else None)

    def embeddings(self, batch: int) -> Tensor:
        """(B, n_queries, H) query inputs for the backbone sequence."""
        q = self.queries + self.pe_scale * self.pe.to(self.queries.dtype)
        return q[None].expand(batch, -1, -1)

    def heatmap_logits(self, q_states: Tensor) -> Tensor:
        """(B, 16, 8) logits; softmax over all 128 cells gives the heatmap."""
        return self.heatmap_head(q_states).squeeze(-1).float().view(-1, self.rows, self.cols)

    def mask_logits(self, q_states: Tensor) -> Tensor | None:
        """(B, 16, 8) per-cell logits that the named object is there (None without the mask head)."""
        if self.mask_head is None:
            return None
        return self.mask_head(q_states).squeeze(-1).float().view(-1, self.rows, self.cols)

    def grounded_logit(self, q_states: Tensor) -> Tensor:
        """(B,) logit that the target is visible in either view (mean-pooled query states)."""
        return self.grounded_head(q_states.mean(1)).squeeze(-1).float()


def heatmap_probs(logits: Tensor) -> Tensor:
    b, r, c = logits.shape
    return F.softmax(logits.reshape(b, r * c), dim=-1).view(b, r, c)


def heatmap_loss(logits: Tensor, target: Tensor) -> Tensor:
    """Cross-entropy to the Gaussian target (= KL up to a constant), averaged over supervised samples."""
    b = logits.shape[0]
    target = target.reshape(b, -1).float()
    mass = target.sum(-1)
    valid = mass > 0
    if not bool(valid.any()):
        return logits.sum() * 0.0
    t = target[valid] / mass[valid, None]
    logp = F.log_softmax(logits.reshape(b, -1)[valid], dim=-1)
    return -(t * logp).sum(-1).mean()


