"""Frequency Token Router (preprint Sec. 3.1).

Per view, the 8x8 visual feature grid is moved to frequency space with an orthonormal 2-D DCT-II
applied per channel as two matrix products (``C = D F D^T``). A fixed low-pass core per view is
cropped and reconstructed to the spatial domain; six adaptive banks ({front, down} x {low, mid,
high} on the radius ``r = max(i, j)``) are masked, reconstructed and resampled to ``N_bank`` tokens;
the target-text embedding picks one bank with a straight-through Gumbel-softmax. Every transform is
a fixed matrix held in a buffer, so the router runs on any device and traces/exports cleanly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flightapp.freqnav.config import GRID, FreqNavConfig

VIEWS = ("front", "down")
BANDS = ("low", "mid", "high")
BANK_NAMES = tuple(f"{v}-{b}" for v in VIEWS for b in BANDS)  # index order of the routing logits


def dct_matrix(n: int, dtype: torch.dtype = torch.float32) -> Tensor:
    """Orthonormal DCT-II matrix D (n x n): ``D @ x`` is the DCT of x, ``D.T @ X`` its inverse."""
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    d = torch.cos(math.pi * (2 * i + 1) * k / (2 * n)) * math.sqrt(2.0 / n)
    d[0] /= math.sqrt(2.0)
    return d.to(dtype)


def band_masks(n: int = GRID) -> dict[str, Tensor]:
    """The preprint's overlapping bands on r(i, j) = max(i, j): low r<=2, mid 2<=r<=4, high r>=4."""
    r = torch.maximum(torch.arange(n)[:, None], torch.arange(n)[None, :])
    return {"low": (r <= 2).float(), "mid": ((r >= 2) & (r <= 4)).float(), "high": (r >= 4).float()}


def dct2(f: Tensor, d: Tensor) -> Tensor:
    """2-D DCT over the two spatial axes of a (B, n, n, H) grid, channels independent: D F D^T."""
    d = d.to(f.dtype)
    return torch.einsum("ki,bijh,lj->bklh", d, f, d)


def idct2(c: Tensor, d_rows: Tensor, d_cols: Tensor | None = None) -> Tensor:
    """Inverse 2-D DCT of (B, a, b, H) coefficients: D_a^T C D_b (d_cols defaults to d_rows)."""
    d_cols = d_rows if d_cols is None else d_cols
    return torch.einsum("ki,bklh,lj->bijh", d_rows.to(c.dtype), c, d_cols.to(c.dtype))


def pool_matrix(n_in: int, n_out: int) -> Tensor:
    """(n_out, n_in) matrix equal to adaptive_avg_pool1d over n_in ordered positions."""
    return F.adaptive_avg_pool1d(torch.eye(n_in)[None], n_out)[0].T.contiguous()


def straight_through_gumbel(logits: Tensor, tau: float, noise: bool) -> tuple[Tensor, Tensor]:
    """One-hot of argmax in the forward pass, soft (Gumbel-)softmax gradients in the backward pass.

    Returns (weights, soft probabilities). With ``noise=False`` it is a plain argmax (inference).
    """
    if noise:
        g = -torch.empty_like(logits).exponential_().log()  # Gumbel(0, 1) = -log(Exp(1))
        soft = F.softmax((logits + g) / tau, dim=-1)
    else:
        soft = F.softmax(logits / tau, dim=-1)
    hard = F.one_hot(soft.argmax(-1), logits.shape[-1]).to(soft.dtype)
    return hard - soft.detach() + soft, soft


def routing_information_loss(logits: Tensor, tau: float = 1.0) -> Tensor:
    """``log K - I(instruction; bank)`` over a batch of routing logits (B, K); 0 is its minimum.

    I = H(mean p) - mean H(p), p = softmax(logits / tau): high when every sample is routed
    confidently and the batch spreads over the banks. Not in the preprint: without it the router
    collapses (one bank for every instruction at argmax, near-uniform soft choices while training,
    so what stage 2 learns on and what inference routes to differ). With it the bank follows the
    target, but closed-loop success (`flightapp eval`) does not rise.
    """
    logp = F.log_softmax(logits.float() / tau, dim=-1)
    p = logp.exp()
    mean_p = p.mean(0)
    h_mean = -(mean_p * mean_p.clamp_min(1e-9).log()).sum()
    mean_h = -(p * logp).sum(-1).mean()
    return math.log(logits.shape[-1]) - h_mean + mean_h


@dataclass
class RouterOutput:
    tokens: Tensor  # (B, N, H): [T_core_front, T_core_down, B_chosen] (routed) or 128 raw tokens
    bank: Tensor  # (B,) chosen bank index into BANK_NAMES; -1 when unrouted
    probs: Tensor | None  # (B, 6) soft routing probabilities (Gumbel-perturbed while training)
    logits: Tensor | None  # (B, 6)


class FrequencyTokenRouter(nn.Module):
    """Routes two 8x8 view grids to ``n_visual_tokens`` tokens; passes 128 through when unrouted."""

    def __init__(self, config: FreqNavConfig, text_dim: int) -> None:
        super().__init__()
        self.config = config
        self.routed = config.routed
        self.tau = config.gumbel_tau
        n = GRID
        self.register_buffer("d", dct_matrix(n), persistent=False)
        if self.routed:
            rows, cols = config.core_crop
            self.core_rows, self.core_cols = rows, cols
            self.register_buffer("d_core_rows", dct_matrix(rows), persistent=False)
            self.register_buffer("d_core_cols", dct_matrix(cols), persistent=False)
            masks = band_masks(n)
            self.register_buffer("masks", torch.stack([masks[b] for b in BANDS]), persistent=False)  # (3, 8, 8)
            self.register_buffer("pool", pool_matrix(n * n, config.n_bank_tokens), persistent=False)
            self.route = nn.Linear(text_dim, len(BANK_NAMES))
            # small init: near-uniform routing at the start, so every bank gets gradient signal early
            nn.init.normal_(self.route.weight, std=0.02)
            nn.init.zeros_(self.route.bias)

    def core(self, c: Tensor) -> Tensor:
        """Low-pass core: crop the (rows x cols) lowest coefficients and invert with matching DCTs.

        Inverting the crop at its own size is DCT-domain downsampling: a (rows x cols) spatial grid
        that keeps the global layout; the sqrt factor keeps a constant feature map constant.
        """
        rows, cols = self.core_rows, self.core_cols
        crop = c[:, :rows, :cols] * math.sqrt(rows * cols / (GRID * GRID))
        return idct2(crop, self.d_core_rows, self.d_core_cols).flatten(1, 2)  # (B, rows*cols, H), raster order

    def banks(self, c: Tensor) -> Tensor:
        """Three band banks of one view: mask, inverse DCT, flatten (raster), pool to N_bank tokens."""
        masked = c[:, None] * self.masks.to(c.dtype)[None, :, :, :, None]  # (B, 3, 8, 8, H)
        b, nb, n, _, h = masked.shape
        spatial = idct2(masked.reshape(b * nb, n, n, h), self.d).reshape(b, nb, n * n, h)
        return torch.einsum("on,bknh->bkoh", self.pool.to(c.dtype), spatial)  # (B, 3, N_bank, H)

    def forward(self, front: Tensor, down: Tensor, text_embedding: Tensor | None,
                stochastic: bool | None = None) -> RouterOutput:
        """front/down: (B, 8, 8, H) grids; text_embedding e_g: (B, text_dim).

        ``stochastic`` defaults to ``self.training``: Gumbel noise while training, argmax otherwise.
        """
        bsz = front.shape[0]
        # fixed transforms in float32 (a bf16 VLM's grids included): DCT round trips stay exact
        front, down = front.float(), down.float()
        if not self.routed:
            tokens = torch.cat([front.flatten(1, 2), down.flatten(1, 2)], dim=1)
            return RouterOutput(tokens, torch.full((bsz,), -1, dtype=torch.long, device=front.device), None, None)
        if text_embedding is None:
            raise ValueError("the routed router needs the target-text embedding e_g")
        c_front, c_down = dct2(front, self.d), dct2(down, self.d)
        banks = torch.cat([self.banks(c_front), self.banks(c_down)], dim=1)  # (B, 6, N_bank, H), BANK_NAMES order
        logits = self.route(text_embedding.float())
        noise = self.training if stochastic is None else stochastic
        weights, probs = straight_through_gumbel(logits, self.tau, noise)
        chosen = torch.einsum("bk,bknh->bnh", weights, banks)
        tokens = torch.cat([self.core(c_front), self.core(c_down), chosen], dim=1)
        return RouterOutput(tokens, weights.argmax(-1), probs, logits)
