"""DiT flow-matching action head and the parallel stop head (preprint Sec. 3.3).

Flow matching on the linear path ``X_tau = (1 - tau) eps + tau A*`` with target velocity
``V* = A* - eps``, ``tau ~ U(e, 1 - e)``. The velocity network is a DiT over the K action tokens:
adaLN-Zero conditioning on the flow-time embedding, then per block self-attention over the action
tokens, cross-attention to the context [Q_t, p_t, h_t] and an MLP. Inference integrates from
N(0, I) with uniform Euler steps; the context (and each block's cross-attention keys/values) is
computed once per step of the policy, not once per Euler step.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from flightapp.freqnav.config import FreqNavConfig


def timestep_embedding(tau: Tensor, dim: int, max_period: float = 10000.0) -> Tensor:
    """Sinusoidal embedding of flow time tau in [0, 1] (scaled by 1000 like DiT's integer steps)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=tau.device, dtype=torch.float32) / half)
    args = (tau.float() * 1000.0)[:, None] * freqs[None]
    return torch.cat([args.cos(), args.sin()], dim=-1)


def modulate(x: Tensor, shift: Tensor, scale: Tensor) -> Tensor:
    return x * (1 + scale[:, None]) + shift[:, None]


class Attention(nn.Module):
    """Multi-head attention whose keys/values can be precomputed (cross-attention to a fixed context)."""

    def __init__(self, dim: int, heads: int) -> None:
        super().__init__()
        self.heads = heads
        self.q = nn.Linear(dim, dim)
        self.kv = nn.Linear(dim, 2 * dim)
        self.out = nn.Linear(dim, dim)

    def _split(self, x: Tensor) -> Tensor:
        b, n, d = x.shape
        return x.view(b, n, self.heads, d // self.heads).transpose(1, 2)

    def kv_of(self, ctx: Tensor) -> tuple[Tensor, Tensor]:
        k, v = self.kv(ctx).chunk(2, dim=-1)
        return self._split(k), self._split(v)

    def forward(self, x: Tensor, kv: tuple[Tensor, Tensor] | None = None) -> Tensor:
        k, v = kv if kv is not None else self.kv_of(x)
        o = F.scaled_dot_product_attention(self._split(self.q(x)), k, v)
        return self.out(o.transpose(1, 2).reshape(x.shape))


class DiTBlock(nn.Module):
    """adaLN-Zero block: self-attention, cross-attention to the context, MLP; each gated by tau."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.self_attn = Attention(dim, heads)
        self.norm2 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.cross_attn = Attention(dim, heads)
        self.norm3 = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        hidden = int(dim * mlp_ratio)
        self.mlp = nn.Sequential(nn.Linear(dim, hidden), nn.GELU(approximate="tanh"), nn.Linear(hidden, dim))
        self.ada = nn.Sequential(nn.SiLU(), nn.Linear(dim, 9 * dim))
        nn.init.zeros_(self.ada[1].weight)  # adaLN-Zero: every block starts as the identity
        nn.init.zeros_(self.ada[1].bias)

    def forward(self, x: Tensor, c: Tensor, ctx_kv: tuple[Tensor, Tensor]) -> Tensor:
        s1, sc1, g1, s2, sc2, g2, s3, sc3, g3 = self.ada(c).chunk(9, dim=-1)
        x = x + g1[:, None] * self.self_attn(modulate(self.norm1(x), s1, sc1))
        x = x + g2[:, None] * self.cross_attn(modulate(self.norm2(x), s2, sc2), ctx_kv)
        return x + g3[:, None] * self.mlp(modulate(self.norm3(x), s3, sc3))


class ActionHead(nn.Module):
    """DiT velocity field V_theta(X_tau, tau | Q_t, p_t, h_t) plus the stop-probability head."""

    def __init__(self, config: FreqNavConfig, query_dim: int) -> None:
        super().__init__()
        d = config.dit_hidden
        self.k, self.a_dim, self.steps, self.eps = config.chunk, config.action_dim, config.euler_steps, config.flow_eps
        # context: Q_t projected, p_t and h_t as one token each, plus a type embedding per source
        self.q_proj = nn.Sequential(nn.LayerNorm(query_dim), nn.Linear(query_dim, d))
        self.p_proj = nn.Sequential(nn.Linear(config.state_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.h_proj = nn.Sequential(nn.Linear(config.history_dim, d), nn.SiLU(), nn.Linear(d, d))
        self.ctx_type = nn.Parameter(torch.zeros(3, d))
        self.ctx_norm = nn.LayerNorm(d)
        # action tokens and flow time
        self.x_in = nn.Linear(self.a_dim, d)
        self.x_pos = nn.Parameter(torch.zeros(self.k, d))
        self.t_mlp = nn.Sequential(nn.Linear(d, d), nn.SiLU(), nn.Linear(d, d))
        self.blocks = nn.ModuleList(DiTBlock(d, config.dit_heads, config.dit_mlp_ratio)
                                    for _ in range(config.dit_blocks))
        self.final_norm = nn.LayerNorm(d, elementwise_affine=False, eps=1e-6)
        self.final_ada = nn.Sequential(nn.SiLU(), nn.Linear(d, 2 * d))
        self.x_out = nn.Linear(d, self.a_dim)
        for m in (self.final_ada[1], self.x_out):
            nn.init.zeros_(m.weight)
            nn.init.zeros_(m.bias)
        # parallel stop head on the pooled context (query states + state + history)
        self.stop_head = nn.Sequential(nn.Linear(3 * d, d), nn.SiLU(), nn.Linear(d, 1))

    # context ---------------------------------------------------------------------------------
    def context(self, q_states: Tensor, state: Tensor, history: Tensor) -> Tensor:
        """(B, n_queries + 2, D) context [Q_t, p_t, h_t]."""
        q = self.q_proj(q_states.to(self.x_in.weight.dtype)) + self.ctx_type[0]
        p = self.p_proj(state.to(q.dtype))[:, None] + self.ctx_type[1]
        h = self.h_proj(history.to(q.dtype))[:, None] + self.ctx_type[2]
        return self.ctx_norm(torch.cat([q, p, h], dim=1))

    def stop_logit(self, ctx: Tensor) -> Tensor:
        pooled = torch.cat([ctx[:, :-2].mean(1), ctx[:, -2], ctx[:, -1]], dim=-1)
        return self.stop_head(pooled).squeeze(-1).float()

    def context_kv(self, ctx: Tensor) -> list[tuple[Tensor, Tensor]]:
        return [blk.cross_attn.kv_of(ctx) for blk in self.blocks]

    # velocity field --------------------------------------------------------------------------
    def velocity(self, x: Tensor, tau: Tensor, ctx_kv: list[tuple[Tensor, Tensor]]) -> Tensor:
        """V_theta for (B, K, 3) normalised actions at flow time tau (B,)."""
        h = self.x_in(x) + self.x_pos
        c = self.t_mlp(timestep_embedding(tau, h.shape[-1]).to(h.dtype))
        for blk, kv in zip(self.blocks, ctx_kv):
            h = blk(h, c, kv)
        shift, scale = self.final_ada(c).chunk(2, dim=-1)
        return self.x_out(modulate(self.final_norm(h), shift, scale))

    def loss(self, ctx: Tensor, actions: Tensor, keep: Tensor | None = None) -> Tensor:
        """Flow-matching MSE for normalised expert actions (B, K, 3), over the samples `keep` marks (all by default)."""
        a = actions.to(ctx.dtype)
        eps = torch.randn_like(a)
        tau = torch.rand(a.shape[0], device=a.device, dtype=a.dtype) * (1 - 2 * self.eps) + self.eps
        x = (1 - tau[:, None, None]) * eps + tau[:, None, None] * a
        v = self.velocity(x, tau, self.context_kv(ctx))
        per_sample = ((v.float() - (a - eps).float()) ** 2).mean(dim=(1, 2))
        if keep is None:
            return per_sample.mean()
        w = keep.to(per_sample.dtype)
        return (per_sample * w).sum() / w.sum().clamp_min(1.0)

    @torch.no_grad()
    def sample(self, ctx: Tensor, steps: int | None = None, generator: torch.Generator | None = None) -> Tensor:
        """Uniform Euler integration from N(0, I) at tau=0 to tau=1; returns (B, K, 3) clipped to [-1, 1]."""
        steps = steps or self.steps
        b = ctx.shape[0]
        x = torch.randn(b, self.k, self.a_dim, device=ctx.device, dtype=ctx.dtype, generator=generator)
        kv = self.context_kv(ctx)
        dt = 1.0 / steps
        for i in range(steps):
            tau = torch.full((b,), i * dt, device=ctx.device, dtype=ctx.dtype)
            x = x + dt * self.velocity(x, tau, kv)
        return x.clamp(-1.0, 1.0)
