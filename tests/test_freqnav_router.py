"""Frequency Token Router: DCT, band masks, token counts, straight-through routing; grounding targets."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from flightapp.freqnav.config import FreqNavConfig, paper, tiny
from flightapp.freqnav.grounding import heatmap_loss, heatmap_target, sincos_2d
from flightapp.freqnav.router import (
    BANK_NAMES,
    FrequencyTokenRouter,
    band_masks,
    dct2,
    dct_matrix,
    idct2,
    routing_information_loss,
    straight_through_gumbel,
)

H, TEXT = 16, 12


def _router(**kw) -> FrequencyTokenRouter:
    return FrequencyTokenRouter(tiny(**kw), TEXT)


def _grids(b: int = 3, seed: int = 0) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return torch.randn(b, 8, 8, H, generator=g), torch.randn(b, 8, 8, H, generator=g), torch.randn(b, TEXT, generator=g)


@pytest.mark.parametrize("n", [4, 5, 8])
def test_dct_matrix_is_orthonormal(n: int) -> None:
    d = dct_matrix(n, torch.float64)
    assert torch.allclose(d @ d.T, torch.eye(n, dtype=torch.float64), atol=1e-12)
    # row 0 is the DC basis, 1/sqrt(n) everywhere (DCT-II orthonormal scaling)
    assert torch.allclose(d[0], torch.full((n,), n ** -0.5, dtype=torch.float64))


def test_dct_round_trip_and_channel_independence() -> None:
    f = torch.randn(2, 8, 8, H)
    d = dct_matrix(8)
    c = dct2(f, d)
    assert torch.allclose(idct2(c, d), f, atol=1e-5)
    # per channel it is the textbook matrix product C = D F D^T
    assert torch.allclose(c[1, :, :, 3], d @ f[1, :, :, 3] @ d.T, atol=1e-5)
    # Parseval: an orthonormal transform keeps the energy
    assert torch.allclose((c ** 2).sum(), (f ** 2).sum(), rtol=1e-5)


def test_band_masks_follow_max_radius_with_overlaps() -> None:
    m = band_masks(8)
    for i in range(8):
        for j in range(8):
            r = max(i, j)
            assert m["low"][i, j] == (r <= 2)
            assert m["mid"][i, j] == (2 <= r <= 4)
            assert m["high"][i, j] == (r >= 4)
    both_low_mid = (m["low"] * m["mid"]).nonzero().tolist()
    assert both_low_mid and all(max(i, j) == 2 for i, j in both_low_mid)
    both_mid_high = (m["mid"] * m["high"]).nonzero().tolist()
    assert both_mid_high and all(max(i, j) == 4 for i, j in both_mid_high)
    assert ((m["low"] + m["mid"] + m["high"]) > 0).all()
    assert int(m["low"].sum()) == 9 and int(m["mid"].sum()) == 25 - 4 and int(m["high"].sum()) == 64 - 16


def test_core_crop_derived_from_budget() -> None:
    assert tiny().core_crop == (4, 5) and tiny().n_core_per_view == 20
    assert tiny(n_bank_tokens=20).core_crop == (3, 5)
    with pytest.raises(ValueError):
        tiny(n_visual_tokens=51)


def test_token_counts_routed_and_unrouted() -> None:
    front, down, e = _grids()
    out = _router().eval()(front, down, e)
    assert out.tokens.shape == (3, 50, H) and out.probs.shape == (3, 6) and out.bank.shape == (3,)
    out = _router(routed=False)(front, down, e)
    assert out.tokens.shape == (3, 128, H) and (out.bank == -1).all() and out.probs is None
    assert torch.equal(out.tokens[:, :64], front.flatten(1, 2))


def test_core_keeps_a_constant_map_and_is_the_low_pass_reconstruction() -> None:
    r = _router().eval()
    const = torch.full((1, 8, 8, H), 2.5)
    core = r.core(dct2(const, r.d))
    assert core.shape == (1, 20, H) and torch.allclose(core, torch.full_like(core, 2.5), atol=1e-5)


def test_forward_selects_exactly_one_bank() -> None:
    front, down, e = _grids()
    r = _router().train()
    out = r(front, down, e)
    banks = torch.cat([r.banks(dct2(front, r.d)), r.banks(dct2(down, r.d))], dim=1)
    for b in range(3):
        assert torch.allclose(out.tokens[b, 40:], banks[b, int(out.bank[b])], atol=1e-6)
    assert len(BANK_NAMES) == 6 and BANK_NAMES[0] == "front-low" and BANK_NAMES[5] == "down-high"


def test_straight_through_gradients_reach_the_text_projection() -> None:
    front, down, e = _grids()
    r = _router().train()
    w = torch.randn(3, 50, H)
    (r(front, down, e).tokens * w).sum().backward()
    assert r.route.weight.grad is not None and r.route.weight.grad.abs().sum() > 0
    # forward weights are exactly one-hot
    wts, soft = straight_through_gumbel(torch.randn(4, 6), 1.0, noise=True)
    assert torch.allclose(wts.detach().sum(-1), torch.ones(4)) and set(wts.detach().unique().tolist()) <= {0.0, 1.0}


def test_inference_is_deterministic_argmax() -> None:
    front, down, e = _grids()
    r = _router().eval()
    a, b = r(front, down, e), r(front, down, e)
    assert torch.equal(a.tokens, b.tokens) and torch.equal(a.bank, b.bank)
    assert torch.equal(a.bank, r.route(e).argmax(-1))


def test_routing_information_loss_is_zero_only_for_confident_spread_routing() -> None:
    spread = 50.0 * torch.eye(6)  # six samples, each sure of its own bank
    collapsed = 50.0 * torch.eye(6)[[2] * 6]  # all sure of the same bank
    unsure = torch.zeros(6, 6)  # every sample uniform: the batch spreads, no sample chooses
    assert float(routing_information_loss(spread)) == pytest.approx(0.0, abs=1e-6)
    assert float(routing_information_loss(collapsed)) == pytest.approx(np.log(6), abs=1e-6)
    assert float(routing_information_loss(unsure)) == pytest.approx(np.log(6), abs=1e-6)


def test_routing_information_loss_unties_a_collapsed_router() -> None:
    torch.manual_seed(0)
    r = _router()
    with torch.no_grad():  # start where the shipped routers sat: one bank favoured for every text
        r.route.bias.copy_(torch.tensor([0.0, 0.0, 2.0, 0.0, 0.0, 0.0]))
    e = torch.randn(24, TEXT)  # 24 distinct target embeddings
    assert set(r.route(e).argmax(-1).tolist()) == {2}
    opt = torch.optim.Adam(r.route.parameters(), lr=0.05)
    for _ in range(300):
        opt.zero_grad()
        routing_information_loss(r.route(e)).backward()
        opt.step()
    assert float(routing_information_loss(r.route(e)).detach()) < 0.2
    assert len(set(r.route(e).argmax(-1).tolist())) == 6  # every bank in use, chosen by the text


def test_config_json_round_trip() -> None:
    for cfg in (tiny(routed=False), paper()):
        again = FreqNavConfig.from_json(cfg.to_json())
        assert again == cfg
        json.dumps(cfg.to_dict())
    with pytest.raises(ValueError):
        FreqNavConfig.from_dict({"nope": 1})


def test_heatmap_target() -> None:
    t = heatmap_target((14.0, 14.0), None)
    assert t.shape == (16, 8) and abs(t.sum() - 1) < 1e-5 and np.unravel_index(t.argmax(), t.shape) == (0, 0)
    assert t[8:].sum() == 0  # the front Gaussian stays on the front rows
    t = heatmap_target(None, (210.0, 210.0))
    assert np.unravel_index(t.argmax(), t.shape) == (15, 7) and t[:8].sum() == 0
    assert heatmap_target(None, None).sum() == 0
    both = heatmap_target((112, 112), (112, 112))
    assert abs(both[:8].sum() - 0.5) < 1e-5
    # an all-zero target is unsupervised; a matching prediction has the lower loss
    logits = torch.zeros(2, 16, 8)
    tgt = torch.stack([torch.from_numpy(t), torch.zeros(16, 8)])
    sharp = torch.log(torch.from_numpy(t) + 1e-6)[None].repeat(2, 1, 1)
    assert heatmap_loss(sharp, tgt) < heatmap_loss(logits, tgt)
    assert sincos_2d(16, 8, 32).shape == (128, 32)
