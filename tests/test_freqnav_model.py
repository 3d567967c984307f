"""FreqNavModel (tiny backbone, real frozen MiniLM): training signals, stages, checkpoints, policy, bench."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from flightapp.freqnav.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from flightapp.freqnav.config import tiny
from flightapp.freqnav.model import FreqNavModel
from flightapp.policies.protocol import Observation
from mission.action import DEFAULT_ACTION_SPEC as SPEC
from mission.spec import DirectionPrior

pytestmark = pytest.mark.timeout(120)


def small(**kw):
    """The tiny preset shrunk further so the tests stay fast on 2 cores."""
    return tiny(hidden=64, vision_channels=(16, 32), seq_layers=1, seq_ff=128, dit_hidden=64, dit_blocks=2,
                dit_heads=4, **kw)


def make_batch(b: int = 8, seed: int = 0) -> dict:
    rng = np.random.default_rng(seed)
    state = rng.standard_normal((b, 6)).astype(np.float32)
    act = np.stack([rng.uniform(SPEC.dx_min, SPEC.dx_max, b), rng.uniform(SPEC.dz_min, SPEC.dz_max, b),
                    rng.uniform(-SPEC.dyaw_max, SPEC.dyaw_max, b)], axis=1).astype(np.float32)
    heat = np.zeros((b, 16, 8), np.float32)
    heat[np.arange(b), rng.integers(0, 16, b), rng.integers(0, 8, b)] = 1.0
    return {"front": rng.integers(0, 255, (b, 224, 224, 3), dtype=np.uint8),
            "down": rng.integers(0, 255, (b, 224, 224, 3), dtype=np.uint8),
            "instruction": [("land on the red truck", "find the blue car")[i % 2] for i in range(b)],
            "state": state, "history": rng.standard_normal((b, 7)).astype(np.float32), "action": act,
            "stop": (state[:, 0] > 0).astype(np.float32), "heatmap": heat,
            "target_visible": (state[:, 1] > 0).astype(np.float32)}


@pytest.fixture(scope="module")
def trained() -> tuple[FreqNavModel, dict, dict]:
    """A small model trained jointly for 30 steps on one fixed batch, with losses before/after."""
    torch.manual_seed(0)
    model = FreqNavModel(small())
    batch = make_batch(4)

    def eval_losses() -> dict:
        torch.manual_seed(123)  # same tau/eps draws before and after
        model.eval()
        with torch.no_grad():
            out = {k: float(v) for k, v in model.forward_train(batch).items()}
        model.train()
        return out

    before = eval_losses()
    opt = torch.optim.AdamW([p for p in model.parameters() if p.requires_grad], lr=3e-3)
    model.train()
    for _ in range(30):
        loss = model.forward_train(batch)["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    return model, before, eval_losses()


def test_flow_matching_loss_falls() -> None:
    """The DiT head alone on fixed contexts: the flow loss must fall well below its start."""
    from flightapp.freqnav.dit import ActionHead

    torch.manual_seed(0)
    head = ActionHead(small(), 64)
    q, st, hist = torch.randn(8, 128, 64), torch.randn(8, 6), torch.randn(8, 7)
    a = torch.rand(8, 1, 3) * 2 - 1

    def ev() -> float:
        torch.manual_seed(1)  # the same tau/eps draws, 8 per sample, before and after
        with torch.no_grad():
            return float(head.loss(head.context(q.repeat(8, 1, 1), st.repeat(8, 1), hist.repeat(8, 1)),
                                   a.repeat(8, 1, 1)))

    opt = torch.optim.AdamW(head.parameters(), lr=3e-3)
    before = ev()
    for _ in range(70):
        loss = head.loss(head.context(q, st, hist), a)
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert ev() < 0.6 * before
    x = head.sample(head.context(q, st, hist))
    assert x.shape == (8, 1, 3) and x.abs().max() <= 1.0


def test_stop_heatmap_grounded_losses_fall(trained) -> None:
    _, before, after = trained
    assert after["flow"] < before["flow"] * 1.2, (before, after)  # trained jointly, must not blow up
    assert after["stop"] < 0.5 * before["stop"], (before, after)
    assert after["heatmap"] < before["heatmap"] - 0.5, (before, after)
    assert after["grounded"] < before["grounded"], (before, after)


def test_predict_shapes_and_range(trained) -> None:
    model, _, _ = trained
    model.eval()
    batch = make_batch(4, seed=1)
    actions, stop, bank, heat = model.predict(batch)
    assert actions.shape == (4, 1, 3) and stop.shape == (4,) and bank.shape == (4,) and heat.shape == (4, 16, 8)
    assert (actions[..., 0] >= SPEC.dx_min - 1e-6).all() and (actions[..., 0] <= SPEC.dx_max + 1e-6).all()
    assert (actions[..., 2].abs() <= SPEC.dyaw_max + 1e-6).all()
    assert torch.allclose(heat.sum((1, 2)), torch.ones(4), atol=1e-5)
    assert ((stop >= 0) & (stop <= 1)).all() and ((bank >= 0) & (bank < 6)).all()


def test_stages_select_trainable_parts() -> None:
    model = FreqNavModel(small())
    batch = make_batch(2)
    model.set_stage(2).train()
    model.forward_train(batch)["total"].backward()
    assert all(p.grad is None for p in model.backbone.parameters())
    assert all(p.grad is None for p in model.router.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in model.action_head.parameters())
    model.zero_grad(set_to_none=True)
    model.set_stage(1)
    model.forward_train(batch)["total"].backward()
    assert all(p.grad is None for p in model.action_head.parameters())
    assert model.router.route.weight.grad is not None and model.router.route.weight.grad.abs().sum() > 0
    assert model.num_parameters(trainable_only=True) < model.num_parameters()


def test_checkpoint_round_trip_identical(trained, tmp_path: Path) -> None:
    model, _, _ = trained
    model.eval()
    path = save_checkpoint(model, tmp_path / "ck", meta={"steps": 60})
    size = (path / "model.safetensors").stat().st_size
    assert size < 5e6  # MiniLM (90 MB) is not inside
    again = load_checkpoint(path)
    assert not any("minilm" in k.lower() or "bert" in k.lower() for k in again.state_dict())
    batch = make_batch(3, seed=2)
    a = model.predict(batch, generator=torch.Generator().manual_seed(5))
    b = again.predict(batch, generator=torch.Generator().manual_seed(5))
    for x, y in zip(a, b):
        assert torch.equal(x, y)


def test_checkpoint_errors(trained, tmp_path: Path) -> None:
    model, _, _ = trained
    path = save_checkpoint(model, tmp_path / "ck")
    with pytest.raises(CheckpointError, match="no such directory"):
        load_checkpoint(tmp_path / "nothing")
    weights = path / "model.safetensors"
    good = weights.read_bytes()
    weights.write_bytes(b"\x00garbage" * 10)
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="corrupt"):
        load_checkpoint(path, verify_hash=False)
    weights.write_bytes(good)
    cfg = (path / "config.json").read_text()
    (path / "config.json").write_text(cfg.replace('"dit_hidden": 64', '"dit_hidden": 96'))
    with pytest.raises(CheckpointError, match="do not match"):
        load_checkpoint(path)
    (path / "config.json").write_text("{not json")
    with pytest.raises(CheckpointError, match="config.json"):
        load_checkpoint(path)
    (path / "config.json").unlink()
    with pytest.raises(CheckpointError, match="missing config.json"):
        load_checkpoint(path)
    for e in (CheckpointError("x"),):
        assert isinstance(e, ValueError)


def test_policy_protocol(trained) -> None:
    from flightapp.freqnav.policy import FreqNavPolicy

    model, _, _ = trained
    pol = FreqNavPolicy(model)
    pol.reset("land on the red truck")
    rng = np.random.default_rng(0)
    obs = Observation(step=0, capture_time_s=0.0, front=rng.integers(0, 255, (224, 224, 3), dtype=np.uint8),
                      down=rng.integers(0, 255, (120, 160, 3), dtype=np.uint8), instruction="land on the red truck",
                      prior=DirectionPrior(0.3, "front-right", 80.0, False), position_ned=np.zeros(3),
                      velocity_ned=np.array([1.0, 0.0, 0.0]), yaw_rad=0.1, altitude_m=10.0)
    r1 = pol.predict(obs)
    assert pol.name == "freqnav" and isinstance(r1.grounded, bool) and 0 <= r1.stop_prob <= 1
    assert r1.heatmap.shape == (16, 8) and r1.bank in range(6) and r1.info["bank_name"].split("-")[0] in ("front", "down")
    assert SPEC.dx_min <= r1.waypoint.dx <= SPEC.dx_max and abs(r1.waypoint.dyaw) <= SPEC.dyaw_max + 1e-9
    assert math.isfinite(r1.confidence)
    pol.reset("land on the red truck")
    r2 = pol.predict(obs)  # same seed after reset -> same answer
    assert r2.waypoint == r1.waypoint
    r1.for_state_machine()


def test_bench_keys() -> None:
    from flightapp.evaluation.bench_policy import bench_policy

    out = bench_policy(configs=("tiny",), steps=2, warmup=0, print_fn=None)
    t = out["configs"]["tiny"]
    assert t["routed"]["visual_tokens"] == 50 and t["unrouted"]["visual_tokens"] == 128
    assert t["unrouted"]["seq_len"] - t["routed"]["seq_len"] == 78
    assert out["speedup_routed_vs_unrouted"] > 0 and "p95_ms" in t["routed"]["action_head"]


def test_film_added_to_a_checkpoint_starts_as_identity_then_trains(trained, tmp_path: Path) -> None:
    """--film on --init: the new FiLM is zero-initialised (same predictions), its weights are the only
    ones allowed to be missing, and a few steps make the vision features depend on the instruction."""
    model, _, _ = trained
    model.eval()
    path = save_checkpoint(model, tmp_path / "ck")
    filmed = load_checkpoint(path, config_changes={"film": True})
    assert filmed.config.film and filmed.backbone.vision.film is not None
    batch = make_batch(3, seed=4)
    a = model.predict(batch, generator=torch.Generator().manual_seed(1))
    b = filmed.predict(batch, generator=torch.Generator().manual_seed(1))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    from safetensors.torch import load_file, save_file

    weights = load_file(str(path / "model.safetensors"))
    weights.pop("backbone.text_proj.weight")  # not FiLM's: the change must not excuse it
    save_file(weights, str(path / "model.safetensors"))
    with pytest.raises(CheckpointError, match="1 missing"):
        load_checkpoint(path, verify_hash=False, config_changes={"film": True})

    def features(m: FreqNavModel, instruction: str) -> torch.Tensor:
        with torch.no_grad():
            stacked = torch.zeros(1, 448, 224, 3, dtype=torch.uint8) + 90
            return m.backbone.encode_vision(stacked, m.backbone.encode_text([instruction]))[0]

    assert torch.equal(features(filmed, "land on the red truck"), features(filmed, "land on the blue car"))
    filmed.set_stage(1).train()
    opt = torch.optim.AdamW([p for p in filmed.parameters() if p.requires_grad], lr=3e-3)
    for _ in range(5):
        loss = filmed.forward_train(make_batch(4))["total"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert filmed.backbone.vision.film.out.weight.abs().sum() > 0
    assert not torch.allclose(features(filmed, "land on the red truck"), features(filmed, "land on the blue car"))
    with pytest.raises(ValueError, match="needs the instruction"):
        filmed.backbone.encode_vision(torch.zeros(1, 448, 224, 3, dtype=torch.uint8))


def test_mask_heads_train_on_target_cells_and_reach_the_film() -> None:
    """The query and grid target-mask losses are computed where labels exist, and the grid head's
    gradient flows straight into the FiLM-conditioned vision encoder."""
    torch.manual_seed(0)
    model = FreqNavModel(small(film=True, target_mask_weight=1.0, grid_mask_weight=1.0)).set_stage(1)
    batch = make_batch(4)
    mask = np.zeros((4, 16, 8), np.float32)
    mask[:, 3, 4] = 1.0
    batch.update(target_mask=mask, has_mask=np.array([1, 1, 0, 1], np.float32))
    out = model.forward_train(batch)
    assert out["target_mask"] > 0 and out["grid_mask"] > 0
    out["grid_mask"].backward()
    assert model.grid_mask_head.weight.grad.abs().sum() > 0
    assert model.backbone.vision.refine[0].weight.grad.abs().sum() > 0
    assert model.grounding.mask_head[1].weight.grad is None  # the grid loss does not touch the query head
    batch["has_mask"][:] = 0  # no labels: no loss
    assert float(model.forward_train(batch)["grid_mask"].detach()) == 0.0
    with pytest.raises(ValueError, match="target_mask_weight"):
        small(grounded_source="mask")
    with pytest.raises(ValueError, match="n_bank_tokens"):  # the router's checks still run beside it
        small(n_bank_tokens=70, n_visual_tokens=110)


def test_grid_mask_to_queries_starts_as_identity_and_carries_the_grid_mask_into_the_queries(tmp_path: Path) -> None:
    """Added to a checkpoint with a grid head, the zero vector changes nothing; once it is non-zero,
    the query states depend on the grid mask, and the query losses train the vector and the grid head."""
    torch.manual_seed(0)
    model = FreqNavModel(small(target_mask_weight=1.0, grid_mask_weight=1.0)).eval()
    path = save_checkpoint(model, tmp_path / "ck")
    fed = load_checkpoint(path, config_changes={"grid_mask_to_queries": True}).eval()
    batch = make_batch(3, seed=5)
    a = model.predict(batch, generator=torch.Generator().manual_seed(1))
    b = fed.predict(batch, generator=torch.Generator().manual_seed(1))
    for x, y in zip(a, b):
        assert torch.equal(x, y)
    from flightapp.freqnav.inputs import to_tensors

    with torch.no_grad():
        fed.grid_mask_query.fill_(0.5)
        before = fed.perceive(to_tensors(batch, fed.device), stochastic=False).q_states
        fed.grid_mask_head.bias += 2.0  # another grid mask, same everything else
        after = fed.perceive(to_tensors(batch, fed.device), stochastic=False).q_states
    assert not torch.allclose(before, after)
    fed.set_stage(1).train()
    mask = np.zeros((3, 16, 8), np.float32)
    mask[:, 9, 2] = 1.0
    batch.update(target_mask=mask, has_mask=np.ones(3, np.float32))
    out = fed.forward_train(batch)
    out["target_mask"].backward()  # the query head's loss alone
    assert fed.grid_mask_query.grad.abs().sum() > 0 and fed.grid_mask_head.weight.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="grid_mask_weight"):
        small(grid_mask_to_queries=True)


def test_route_info_weight_adds_the_routing_loss_to_stage_one_only() -> None:
    torch.manual_seed(0)
    model = FreqNavModel(small(route_info_weight=0.5)).set_stage(1).train()
    batch = make_batch(4)
    torch.manual_seed(1)
    out = model.forward_train(batch)
    assert 0 < float(out["route_info"].detach()) <= np.log(6) + 1e-5
    model.config = model.config.replace(route_info_weight=0.0)
    torch.manual_seed(1)  # the same Gumbel noise and flow draws
    plain = model.forward_train(batch)
    assert "route_info" not in plain
    assert float((out["total"] - plain["total"]).detach()) == pytest.approx(0.5 * float(out["route_info"].detach()), rel=1e-4)
    model.config = model.config.replace(route_info_weight=0.5)
    out["route_info"].backward()
    assert model.router.route.weight.grad.abs().sum() > 0
    control = model.set_stage(2).forward_train(batch)  # stage 2: the control losses alone
    assert float(control["total"].detach()) == pytest.approx(float((control["flow"] + control["stop"]).detach()), rel=1e-5)


def test_category_loss_is_a_softmax_over_the_cells_that_show_one_category() -> None:
    from flightapp.freqnav.model import category_loss

    labels = torch.zeros(2, 16, 8, 6)
    labels[0, 3, 4, 2] = 1  # one category: counts
    labels[0, 5, 5, [1, 3]] = 1  # two objects meet in this cell: left out
    labels[1, 9, 0, 4] = 1  # a sample without pair labels: left out
    valid = torch.tensor([True, False])
    logits = torch.zeros(2, 16, 8, 6, requires_grad=True)
    loss = category_loss(logits, labels, valid)
    assert math.isclose(float(loss.detach()), math.log(6), rel_tol=1e-6)  # uniform logits on the one cell that counts
    loss.backward()
    touched = logits.grad.abs().sum(-1).nonzero().tolist()
    assert touched == [[0, 3, 4]]
    right = torch.zeros(2, 16, 8, 6)
    right[0, 3, 4, 2] = 20.0
    assert float(category_loss(right, labels, valid)) < 1e-6
    assert float(category_loss(right, labels, torch.tensor([False, False]))) == 0.0


def test_the_category_head_classes_are_the_seen_split_s_categories():
    # the model's config names its classes itself (onboard code never reads the simulator's tables);
    # training labels them from the split, and the two must agree
    from flightapp.freqnav.config import FreqNavConfig
    from flightapp.training.referents import CATEGORY_CLASSES

    assert FreqNavConfig().category_classes == CATEGORY_CLASSES
