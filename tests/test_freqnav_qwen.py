"""QwenVLBackbone on a tiny randomly initialised Qwen2.5-VL: patches, shapes, routing, a train step, inference."""

from __future__ import annotations

import numpy as np
import pytest
import torch

transformers = pytest.importorskip("transformers", reason="transformers is not installed")
pytest.importorskip("peft", reason="peft is not installed")
if not hasattr(transformers, "Qwen2_5_VLForConditionalGeneration"):
    pytest.skip(f"transformers {transformers.__version__} has no Qwen2.5-VL classes", allow_module_level=True)

from flightapp.freqnav.backbones import tiny_qwen_overrides
from flightapp.freqnav.config import FreqNavConfig
from flightapp.freqnav.model import FreqNavModel

pytestmark = pytest.mark.timeout(120)


def qwen_config(**kw) -> FreqNavConfig:
    return FreqNavConfig(backbone="qwen2.5-vl", hidden=64, qwen_overrides=tiny_qwen_overrides(64, 2, 2),
                         lora_r=8, lora_alpha=16, dit_hidden=64, dit_blocks=2, dit_heads=4, **kw)


def batch(b: int = 2) -> dict:
    rng = np.random.default_rng(0)
    return {"front": rng.integers(0, 255, (b, 224, 224, 3), dtype=np.uint8),
            "down": rng.integers(0, 255, (b, 224, 224, 3), dtype=np.uint8),
            "instruction": ["land on the red truck", "car"][:b], "state": rng.standard_normal((b, 6)).astype(np.float32),
            "history": np.zeros((b, 7), np.float32),
            "action": rng.uniform(-1, 1, (b, 3)).astype(np.float32), "stop": np.array([0, 1][:b], np.float32),
            "heatmap": np.full((b, 16, 8), 1 / 128, np.float32), "target_visible": np.ones(b, np.float32)}


@pytest.fixture(scope="module")
def model() -> FreqNavModel:
    torch.manual_seed(0)
    return FreqNavModel(qwen_config())


def test_patches_put_front_in_the_top_eight_merged_rows(model) -> None:
    bb = model.backbone
    stacked = torch.zeros(1, 448, 224, 3, dtype=torch.uint8)
    stacked[:, 224:] = 255  # down view white, front view black
    pixels, thw = bb.pixel_patches(stacked)
    assert pixels.shape == (512, 3 * 2 * 14 * 14) and thw.tolist() == [[1, 32, 16]]
    per_patch = pixels.mean(-1)
    # merged tokens are raster over a 16x8 grid, 4 patches each: the first 8*8*4 patches are the front view
    assert (per_patch[:256] < 0).all() and (per_patch[256:] > 0).all()
    front, down = bb.encode_vision(stacked)
    assert front.shape == (1, 8, 8, 64) and down.shape == (1, 8, 8, 64)


def test_shapes_routing_and_lora(model) -> None:
    assert model.backbone.hidden == 64
    lora = [n for n, p in model.named_parameters() if "lora_" in n]
    assert lora and all(p.requires_grad for n, p in model.named_parameters() if "lora_" in n)
    # the vision tower is frozen; the base LM weights too
    assert not any(p.requires_grad for n, p in model.named_parameters() if ".visual." in n)
    assert not any(p.requires_grad for n, p in model.named_parameters()
                   if "language_model" in n and "lora_" not in n)
    model.eval()
    per = model.perceive({**batch(), **{k: torch.as_tensor(v) for k, v in batch().items() if k != "instruction"}})
    assert per.q_states.shape == (2, 128, 64) and per.bank.shape == (2,) and per.route_probs.shape == (2, 6)
    unrouted = FreqNavModel(qwen_config(routed=False)).eval()
    assert unrouted.router(*unrouted.backbone.encode_vision(torch.zeros(1, 448, 224, 3, dtype=torch.uint8)),
                           None).tokens.shape == (1, 128, 64)


def test_one_train_step_and_one_inference_step(model) -> None:
    model.train()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=1e-3)
    lora_b = next(p for n, p in model.named_parameters() if "lora_B" in n)
    before = lora_b.detach().clone()
    losses = model.forward_train(batch())
    assert set(losses) >= {"flow", "stop", "heatmap", "grounded", "total"}
    losses["total"].backward()
    assert model.router.route.weight.grad.abs().sum() > 0
    assert lora_b.grad is not None and lora_b.grad.abs().sum() > 0
    opt.step()
    assert not torch.equal(before, lora_b.detach())
    model.eval()
    actions, stop, bank, heat = model.predict(batch())
    assert actions.shape == (2, 1, 3) and stop.shape == (2,) and heat.shape == (2, 16, 8)
    assert ((bank >= 0) & (bank < 6)).all()
