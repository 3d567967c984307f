"""`flightapp collect` + `flightapp train` on a tiny dataset: checkpoints, resume, determinism, DDP."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import load_file

from flightapp.freqnav.checkpoint import load_checkpoint
from flightapp.freqnav.config import FreqNavConfig
from flightapp.freqnav.inputs import stack_views, to_tensors
from flightapp.training.collect import collect
from flightapp.training.train import ShardDataset, TrainArgs, train

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data")
    meta = collect(out, "seen", episodes=2, workers=1, noise=0.3, beta=1.0, checkpoint=None, max_steps=12)
    assert meta["samples"] > 10 and meta["format_version"] == 1
    return out


def test_collect_refuses_the_scenarios_that_eval_scores(tmp_path: Path) -> None:
    from flightapp.sitl.episodes import MAX_EVAL_EPISODES, episode_scenario
    from flightapp.training.collect import COLLECT_SEED_BASE, evaluation_overlap
    from sim.scenario import random_scenario
    from tests.test_mission_cli import assert_one_line_error, flightapp

    # Why: seen collection index 10000 is the very world of seen evaluation episode 0.
    assert random_scenario(COLLECT_SEED_BASE["seen"] + 10_000, "seen") == episode_scenario("seen", 0)
    assert evaluation_overlap("seen", 9_900, 300) is not None
    assert evaluation_overlap("seen", 9_900, 100) is None and evaluation_overlap("seen", 11_000, 300) is None
    assert "unseen-object" in evaluation_overlap("unseen-map", 13_000, 1)  # seed 20000: another split's eval world
    out = tmp_path / "leak"
    assert_one_line_error(flightapp("collect", "--out", str(out), "--episodes", "2", "--start-index", "9999"),
                          "seen evaluation scenarios")
    assert not list(out.glob("shard-*.npz"))
    assert_one_line_error(flightapp("eval", "--episodes", str(MAX_EVAL_EPISODES + 1)), "--episodes")


def test_a_missing_init_or_dagger_checkpoint_or_an_out_that_is_a_file_is_one_line_before_any_step(
        dataset: Path, tmp_path: Path) -> None:
    from tests.test_mission_cli import assert_one_line_error, flightapp

    nowhere = str(tmp_path / "no-checkpoint")
    run = str(tmp_path / "run")
    assert_one_line_error(flightapp("train", "--data", str(dataset), "--init", nowhere, "--out", run),
                          "--init: checkpoint", "no such directory")
    a_file = tmp_path / "notes.txt"
    a_file.write_text("not a folder")
    assert_one_line_error(flightapp("train", "--data", str(dataset), "--out", str(a_file),
                                    "--stage1-steps", "1", "--stage2-steps", "1"),
                          "cannot create the checkpoint folder")
    assert_one_line_error(flightapp("collect", "--episodes", "1", "--start-index", "5000", "--dagger",
                                    nowhere, "--out", str(tmp_path / "d")),
                          "--dagger: checkpoint", "no such directory")
    assert not list((tmp_path / "d").glob("shard-*.npz"))


def test_collected_samples_are_labelled_consistently(dataset: Path) -> None:
    data = ShardDataset(dataset)
    b = data.batch(np.arange(4))
    assert b["front"].shape == (4, 224, 224, 3) and b["front"].dtype == np.uint8
    assert b["action"].shape == (4, 3) and b["heatmap"].shape == (4, 16, 8)
    sums = data.arrays["heatmap"].reshape(len(data), -1).sum(1)
    assert np.all((np.abs(sums - 1) < 1e-4) | (sums == 0)) and (sums > 0).mean() > 0.5
    assert np.all(data.arrays["action"][:, 0] <= 6.0 + 1e-6)


def test_target_mask_marks_the_cells_where_the_target_is_seen(dataset: Path) -> None:
    from flightapp.freqnav.grounding import target_mask_grid

    data = ShardDataset(dataset)
    mask, visible = data.arrays["target_mask"], data.arrays["target_visible"]
    assert mask.shape == (len(data), 16, 8) and data.arrays["has_mask"].all()
    assert np.array_equal(mask.reshape(len(data), -1).any(1), visible > 0)  # a target cell iff the target is seen
    front, down = np.zeros((224, 224), bool), np.zeros((224, 224), bool)
    front[30, 200], down[223, 0] = True, True  # cell (1, 7) of the front view, (7, 0) of the down view
    grid = target_mask_grid(front, down)
    assert grid.sum() == 2 and grid[1, 7] == 1 and grid[8 + 7, 0] == 1


def test_stop_radius_widens_the_stop_label_to_the_samples_near_the_target(dataset: Path) -> None:
    plain, wide = ShardDataset(dataset), ShardDataset([dataset], stop_radius_m=15.0)
    dist = plain.arrays["target_distance"]
    assert np.isfinite(dist).all() and (dist >= 0).all()
    near = dist <= 15.0
    assert np.array_equal(wide.arrays["stop"], np.maximum(plain.arrays["stop"], near))
    # the expert stops only within 3 m, so its own labels are a subset of the widened ones
    assert np.all(dist[plain.arrays["stop"] == 1] <= 3.0 + 1e-4)


def test_absent_target_negatives_name_nothing_in_the_world_and_carry_no_target(dataset: Path) -> None:
    from flightapp.training.collect import COLLECT_SEED_BASE
    from sim.scenario import parse_target, random_scenario

    data = ShardDataset([dataset], negatives=0.9)
    idx = np.arange(len(data))
    plain = data.batch(idx)
    b = data.batch(idx, np.random.default_rng(0))
    neg = b["negative"]
    assert 0.6 < neg.mean() < 1.0 and "negative" not in plain  # no rng: the plain samples
    for j in np.nonzero(neg)[0]:
        world = random_scenario(COLLECT_SEED_BASE["seen"] + int(data.arrays["episode"][j]), "seen").world()
        (c0, k0), (c1, k1) = parse_target(plain["instruction"][j]), parse_target(b["instruction"][j])
        assert (c1, k1) not in {(o.colour, o.category) for o in world.objects}
        assert (c1 == c0) != (k1 == k0)  # one attribute swapped: the hard negatives
    assert not b["stop"][neg].any() and not b["target_visible"][neg].any() and not b["heatmap"][neg].any()
    assert not b["target_mask"][neg].any() and b["has_mask"][neg].all()  # a labelled "nowhere"
    keep = ~neg
    for key in ("stop", "target_visible", "heatmap", "action", "target_mask"):
        assert np.array_equal(b[key][keep], plain[key][keep])
    assert [b["instruction"][j] for j in np.nonzero(keep)[0]] == [plain["instruction"][j] for j in np.nonzero(keep)[0]]


def test_pair_cells_mark_every_object_in_view_and_agree_with_the_target_mask(dataset: Path) -> None:
    from flightapp.training.referents import pair_cells_grid, pair_mask, visible_pairs
    from sim.scenario import parse_target
    from sim.world import WorldObject

    data = ShardDataset(dataset)
    cells = data.arrays["pair_cells"]
    assert cells.dtype == np.uint64 and cells.shape == (len(data), 16, 8) and data.arrays["has_pairs"].all()
    for j in range(len(data)):
        colour, category = parse_target(str(data.arrays["instruction"][j]))
        assert np.array_equal(pair_mask(cells[j], colour, category), data.arrays["target_mask"][j])
    assert max(len(visible_pairs(c)) for c in cells) >= 2  # the distractors are labelled too
    objs = (WorldObject("truck", "red", 0, 0, 0, 1, 1, 1, True), WorldObject("car", "blue", 0, 0, 0, 1, 1, 1))
    front, down = np.zeros((224, 224), np.uint16), np.zeros((224, 224), np.uint16)
    front[0, 0], front[30, 200], down[223, 0], down[100, 100] = 1, 2, 2, 9  # label 9: clutter, not an object
    grid = pair_cells_grid(front, down, objs)
    assert visible_pairs(grid) == [("red", "truck"), ("blue", "car")]
    assert pair_mask(grid, "red", "truck").sum() == 1 and pair_mask(grid, "red", "truck")[0, 0] == 1
    blue = pair_mask(grid, "blue", "car")
    assert blue.sum() == 2 and blue[1, 7] == 1 and blue[8 + 7, 0] == 1
    # A "wide" training word has no bit: it is in view but never a referent, and its cells stay clear.
    wide = (*objs[:1], WorldObject("tractor", "purple", 0, 0, 0, 1, 1, 1))
    assert visible_pairs(pair_cells_grid(front, down, wide)) == [("red", "truck")]


def test_referents_name_another_object_in_view_and_label_its_cells(dataset: Path) -> None:
    from flightapp.training.referents import pair_mask, visible_pairs
    from sim.scenario import parse_target

    data = ShardDataset([dataset], referents=0.9)
    idx = np.arange(len(data))
    plain = data.batch(idx)
    b = data.batch(idx, np.random.default_rng(0))
    ref = b["negative"]
    assert ref.mean() > 0.3
    for j in np.nonzero(ref)[0]:
        own, named = parse_target(plain["instruction"][j]), parse_target(b["instruction"][j])
        assert named != own and named in visible_pairs(data.arrays["pair_cells"][j])
        assert np.array_equal(b["target_mask"][j], pair_mask(data.arrays["pair_cells"][j], *named))
        assert b["target_mask"][j].any()
    assert b["target_visible"][ref].all() and not b["stop"][ref].any() and not b["heatmap"][ref].any()
    for key in ("stop", "target_visible", "heatmap", "target_mask"):
        assert np.array_equal(b[key][~ref], plain[key][~ref])
    stage2 = data.batch(idx, np.random.default_rng(0), referents=False)  # stage 2 learns stop/flow: none there
    assert stage2["instruction"] == plain["instruction"]


def test_referent_contrast_names_a_same_colour_object_of_another_category_when_one_is_in_view(
        dataset: Path) -> None:
    from flightapp.training.referents import visible_pairs
    from sim.scenario import parse_target

    def same_colour_share(contrast: float) -> tuple[float, int]:
        data = ShardDataset([dataset], referents=0.9, referent_contrast=contrast)
        idx = np.arange(len(data))
        plain, b = data.batch(idx), data.batch(idx, np.random.default_rng(0))
        same = could = 0
        for j in np.nonzero(b["negative"])[0]:
            own, named = parse_target(plain["instruction"][j]), parse_target(b["instruction"][j])
            if any(p[0] == own[0] and p != own for p in visible_pairs(data.arrays["pair_cells"][j])):
                could += 1
                same += named[0] == own[0] and named[1] != own[1]
        return same / max(could, 1), could

    contrasted, could = same_colour_share(1.0)
    assert could >= 3  # the fixture's views hold same-colour distractors
    assert contrasted == 1.0
    assert same_colour_share(0.0)[0] < 1.0  # without it, the name is drawn from every pair in view


def test_stop_referents_rename_stop_samples_to_an_object_out_of_reach(dataset: Path) -> None:
    import math

    from flightapp.training.collect import COLLECT_SEED_BASE
    from mission.metrics import SUCCESS_RADIUS_M
    from sim.scenario import parse_target, random_scenario

    data = ShardDataset([dataset], stop_radius_m=17.0, stop_referents=0.9)
    idx = np.arange(len(data))
    plain = data.batch(idx)
    assert plain["stop"].sum() >= 2  # the fixture's first episode ends within 17 m of its target
    renamed_any = 0
    for seed in range(4):
        b = data.batch(idx, np.random.default_rng(seed), negatives=False)
        ren = b["negative"]
        assert not ren[plain["stop"] < 0.5].any()  # only the stop samples are renamed
        renamed_any += int(ren.sum())
        for j in np.nonzero(ren)[0]:
            world = random_scenario(COLLECT_SEED_BASE["seen"] + int(data.arrays["episode"][j]), "seen").world()
            named = parse_target(b["instruction"][j])
            assert named != parse_target(plain["instruction"][j])
            copies = [o for o in world.objects if (o.colour, o.category) == named]
            reach = SUCCESS_RADIUS_M + float(data.arrays["target_distance"][j])
            assert copies and all(math.hypot(o.north - world.target_north, o.east - world.target_east) > reach
                                  for o in copies)
        assert not b["stop"][ren].any() and not b["heatmap"][ren].any()
        for key in ("stop", "action", "heatmap", "target_mask"):
            assert np.array_equal(b[key][~ren], plain[key][~ren])
    assert renamed_any >= 2
    stage1 = data.batch(idx, np.random.default_rng(0), negatives=False, stop_referents=False)
    assert stage1["instruction"] == plain["instruction"] and "negative" not in stage1


def test_retarget_instruction_keeps_the_template_and_refuses_what_it_cannot_rewrite() -> None:
    from sim.scenario import retarget_instruction

    assert retarget_instruction("find the red truck and land on it", "blue", "car") == "find the blue car and land on it"
    assert retarget_instruction("land on the red lorry", "blue", "car") is None  # a synonym it cannot replace
    assert retarget_instruction("land on it", "blue", "car") is None


def test_negatives_are_left_out_of_the_flow_loss(dataset: Path) -> None:
    import torch

    from flightapp.freqnav.config import tiny
    from flightapp.freqnav.model import FreqNavModel

    data = ShardDataset([dataset], negatives=0.5)
    b = data.batch(np.arange(8), np.random.default_rng(1))
    assert 0 < b["negative"].sum() < 8
    model = FreqNavModel(tiny()).eval()
    moved = {**b, "action": b["action"].copy()}
    moved["action"][b["negative"]] += 3.0  # an action no negative should be scored on

    def flow(batch: dict) -> float:
        torch.manual_seed(0)
        return float(model.forward_train(batch)["flow"].detach())

    assert flow(moved) == pytest.approx(flow(b), rel=1e-6)
    moved["action"][~b["negative"]] += 3.0
    assert flow(moved) != pytest.approx(flow(b), rel=1e-3)


def test_probe_shows_the_passes_on_the_same_samples_and_the_cli_prints_them(dataset: Path, tmp_path: Path) -> None:
    import contextlib
    import io

    from flightapp.cli.probe import main
    from flightapp.policies.registry import SHIPPED_CHECKPOINTS
    from flightapp.training.grounding_probe import probe

    passes = probe(SHIPPED_CHECKPOINTS["freqnav"], [dataset], samples=12)
    (true, n), (swapped, n_swapped) = passes["true"], passes["absent target"]
    assert 0 < n <= 12 and n_swapped == n and "other in view" in passes  # the shards label the objects in view
    for r, _ in passes.values():
        assert 0.0 <= r.grounded_above <= 1.0 and 0.0 <= r.grounded_mean <= 1.0 and 0.0 <= r.stop_above <= 1.0
    # the passes differ only in the instruction, so a text-blind model would score them equally;
    # the shipped model is not entirely text-blind: its mean grounded probability moves
    assert true.grounded_mean != swapped.grounded_mean
    has_mask_head = load_checkpoint(SHIPPED_CHECKPOINTS["freqnav"]).config.target_mask_weight > 0
    assert (true.mask_peak_mean == true.mask_peak_mean) == has_mask_head  # nan without a mask head
    near = probe(SHIPPED_CHECKPOINTS["freqnav"], [dataset], samples=12, max_distance_m=1e6)["true"]
    assert near[1] == n and near[0].stop_above == true.stop_above and near[0].grounded_mean == true.grounded_mean
    # with a mask head: its peak on the named object's cells is measured on the passes that name one
    tuned = tmp_path / "mask"
    train(TrainArgs(dataset, tuned, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1, target_mask=1.0))
    masked = probe(tuned, [dataset], samples=12)
    for name in ("true", "other in view"):
        assert 0.0 <= masked[name][0].mask_on_named <= 1.0
    assert masked["absent target"][0].mask_on_named != masked["absent target"][0].mask_on_named  # nan: nothing named
    from flightapp.common.errors import UserError

    with pytest.raises(UserError, match="no visible-target sample"):
        probe(SHIPPED_CHECKPOINTS["freqnav"], [dataset], samples=12, max_distance_m=-1.0)
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["--data", str(dataset), "--samples", "12"]) == 0
    lines = buf.getvalue().splitlines()
    assert lines[0].startswith(f"{n} visible-target samples") and lines[2].startswith("true")
    assert lines[3].startswith("absent target") and lines[4].startswith("other in view")


def test_fine_tuning_starts_from_the_init_checkpoint(dataset: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    train(TrainArgs(dataset, base, routed=False, stage1_steps=2, stage2_steps=0, batch_size=4, threads=1))
    before = load_file(str(base / "model.safetensors"))
    tuned = tmp_path / "tuned"
    train(TrainArgs([dataset, dataset], tuned, stage1_steps=0, stage2_steps=1, batch_size=4, threads=1, init=base))
    after = load_file(str(tuned / "model.safetensors"))
    assert not load_checkpoint(tuned).config.routed  # the init's config is kept
    # stage 2 trains only the action head: perception weights are the init's, the head moved
    assert np.array_equal(before["backbone.encoder.layers.0.linear1.weight"], after["backbone.encoder.layers.0.linear1.weight"])
    assert any(not np.array_equal(before[k], after[k]) for k in before if k.startswith("action_head."))


def test_fine_tuning_adds_film_and_the_mask_head_at_their_own_learning_rate(dataset: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    tuned = tmp_path / "tuned"
    train(TrainArgs(dataset, tuned, stage1_steps=3, stage2_steps=0, batch_size=4, threads=1, init=base, film=True,
                    target_mask=1.0, grounded_source="mask", new_lr=1e-2, referents=0.5))
    before, after = load_file(str(base / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    cfg = load_checkpoint(tuned).config
    assert json.loads((tuned / "meta.json").read_text())["referents"] == 0.5
    assert cfg.film and cfg.target_mask_weight == 1.0 and cfg.grounded_source == "mask"
    added = sorted(set(after) - set(before))
    assert added and all(k.startswith(("backbone.vision.film.", "grounding.mask_head.")) for k in added)
    film_out = after["backbone.vision.film.out.weight"]
    assert np.abs(film_out).max() > 1e-3  # moved off its zero init (at 1e-2 it moves ~1e-2 a step)
    old = before["backbone.encoder.layers.0.linear1.weight"]
    assert np.abs(after["backbone.encoder.layers.0.linear1.weight"] - old).max() < 1e-3  # --lr 1e-4: ~3e-4
    history = json.loads((tuned / "train_state.json").read_text())["history"]
    assert history and "target_mask" in history[-1]


def test_category_cells_name_each_cells_category_whatever_its_colour(dataset: Path) -> None:
    from flightapp.training.referents import CATEGORY_CLASSES, category_cells, pair_cells_grid, pair_mask
    from sim.world import COLOUR_NAMES, WorldObject

    objs = (WorldObject("truck", "red", 0, 0, 0, 1, 1, 1, True), WorldObject("truck", "blue", 0, 0, 0, 1, 1, 1),
            WorldObject("boat", "red", 0, 0, 0, 1, 1, 1))
    front, down = np.zeros((224, 224), np.uint16), np.zeros((224, 224), np.uint16)
    front[0, 0], front[30, 200], down[100, 100] = 1, 2, 3
    labels = category_cells(pair_cells_grid(front, down, objs))
    truck = CATEGORY_CLASSES.index("truck")
    assert labels.shape == (16, 8, len(CATEGORY_CLASSES)) and labels.sum() == 2  # the held-out boat: no class
    assert labels[0, 0, truck] == labels[1, 7, truck] == 1
    data = ShardDataset(dataset)
    batch = data.batch(np.arange(len(data)), np.random.default_rng(0))
    cells = data.arrays["pair_cells"]
    for j in range(len(data)):  # each class's cells are the union of its pairs' cells over the colours
        for k, category in enumerate(CATEGORY_CLASSES):
            union = np.max([pair_mask(cells[j], c, category) for c in COLOUR_NAMES], axis=0)
            assert np.array_equal(batch["category_cells"][j, ..., k], union)
    assert batch["category_cells"].sum() > 0 and batch["has_pairs"].all()


def test_the_category_head_is_added_to_an_init_and_its_loss_falls(dataset: Path, tmp_path: Path) -> None:
    from flightapp.cli.train import main
    from flightapp.common.errors import UserError

    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    data = ShardDataset(dataset)
    batch = data.batch(np.arange(min(len(data), 16)))
    loss = {}
    for steps in (1, 40):
        out = tmp_path / f"cat-{steps}"
        train(TrainArgs(dataset, out, stage1_steps=steps, stage2_steps=0, batch_size=8, threads=1, init=base,
                        category=1.0, new_lr=1e-2))
        model = load_checkpoint(out)
        assert model.config.category_weight == 1.0
        loss[steps] = float(model.set_stage(1).forward_train(batch)["category"].detach())
    before, after = load_file(str(base / "model.safetensors")), load_file(str(out / "model.safetensors"))
    assert sorted(set(after) - set(before)) == ["category_head.bias", "category_head.weight"]
    assert loss[40] < 0.5 * loss[1]  # from about log 6 (six classes) on the cells that show one object
    with pytest.raises(UserError, match="--category must be"):
        main(["--data", str(dataset), "--out", str(tmp_path / "bad"), "--category", "-1"])


def test_joint_stage_one_trains_the_action_head_with_perception(dataset: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    before = load_file(str(base / "model.safetensors"))
    for joint in (False, True):
        out = tmp_path / f"joint-{joint}"
        train(TrainArgs(dataset, out, stage1_steps=2, stage2_steps=0, batch_size=4, threads=1, init=base, joint=joint))
        after = load_file(str(out / "model.safetensors"))
        head_moved = any(not np.array_equal(before[k], after[k]) for k in before if k.startswith("action_head."))
        assert head_moved == joint  # the preprint's stage 1 leaves the DiT alone; --joint trains it
        assert not np.array_equal(before["backbone.text_proj.weight"], after["backbone.text_proj.weight"])


def test_route_info_joins_stage_one_and_refuses_the_unrouted_model(dataset: Path, tmp_path: Path) -> None:
    from flightapp.cli.train import main
    from flightapp.common.errors import UserError

    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    before = load_file(str(base / "model.safetensors"))
    moved = {}
    for router_lr in (None, 1e-2):
        out = tmp_path / f"info-{router_lr}"
        train(TrainArgs(dataset, out, stage1_steps=2, stage2_steps=1, batch_size=4, threads=1, init=base,
                        route_info=0.5, router_lr=router_lr))
        assert load_checkpoint(out).config.route_info_weight == 0.5
        assert json.loads((out / "meta.json").read_text())["router_lr"] == router_lr
        history = json.loads((out / "train_state.json").read_text())["history"]
        assert all(0 < h["route_info"] <= np.log(6) + 1e-4 for h in history if h["stage"] == 1)
        after = load_file(str(out / "model.safetensors"))
        moved[router_lr] = np.abs(after["router.route.weight"] - before["router.route.weight"]).max()
        backbone = "backbone.encoder.layers.0.linear1.weight"
        assert np.abs(after[backbone] - before[backbone]).max() < 1e-3  # the rest stays at --lr 1e-4
    assert moved[None] < 1e-3 < 5e-3 < moved[1e-2]  # Adam moves each weight about lr a step
    with pytest.raises(UserError, match="unrouted model has none"):
        main(["--data", str(dataset), "--out", str(tmp_path / "u"), "--unrouted", "--route-info", "0.5",
              "--stage1-steps", "1", "--stage2-steps", "0"])


def test_near_weight_draws_the_samples_near_the_target_more_often_in_stage_one(dataset: Path,
                                                                              tmp_path: Path) -> None:
    from flightapp.cli.train import main
    from flightapp.common.errors import UserError
    from flightapp.training.train import _batch_indices

    n, bs = 1000, 50
    weights = np.where(np.arange(n) < 100, 3.0, 1.0)  # the first 100 "near": 300 of 1,200 weight units
    epoch = np.concatenate([_batch_indices(n, bs, 0, 1, step, 0, 1, weights) for step in range(n // bs)])
    assert 0.2 < np.mean(epoch < 100) < 0.3  # 0.1 without the weights
    again = np.concatenate([_batch_indices(n, bs, 0, 1, step, 0, 1, weights) for step in range(n // bs)])
    assert np.array_equal(epoch, again)  # still a function of (seed, stage, epoch, step): resumable
    plain = np.concatenate([_batch_indices(n, bs, 0, 1, step, 0, 1) for step in range(n // bs)])
    assert np.array_equal(np.sort(plain), np.arange(n))  # no weights: a permutation, as before the option
    out = tmp_path / "near"
    train(TrainArgs(dataset, out, stage1_steps=2, stage2_steps=1, batch_size=4, threads=1, near_weight=3.0))
    assert json.loads((out / "meta.json").read_text())["near_weight"] == 3.0
    with pytest.raises(UserError, match="--near-weight"):
        main(["--data", str(dataset), "--out", str(tmp_path / "bad"), "--near-weight", "0.5"])


def test_colour_synonyms_rename_colours_to_look_alikes_and_the_lexicon_is_added_to_an_init(
        dataset: Path, tmp_path: Path) -> None:
    from flightapp.cli.train import main
    from flightapp.common.errors import UserError
    from flightapp.lexicon.colours import colour_word

    sets = ShardDataset(dataset), ShardDataset(dataset, colour_synonyms=1.0)
    idx = np.arange(len(sets[0]))
    for ds in sets:  # the fixture names blue and black, which have no look-alike: half become red
        ds.arrays["instruction"][: len(idx) // 2] = "search for the red bus, then land on it"
    plain, renamed = (ds.batch(idx, np.random.default_rng(0)) for ds in sets)
    names = sets[1]._look_alikes
    changed = 0
    for before, after in zip(plain["instruction"], renamed["instruction"]):
        word = colour_word(before)
        if names.get(word):
            changed += 1
            assert colour_word(after) in names[word] and after.replace(colour_word(after), word) == before
        else:
            assert after == before
    assert changed > 0
    for key in ("stop", "target_visible", "action"):  # the same look: every label stays
        assert np.array_equal(plain[key], renamed[key])

    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    tuned = tmp_path / "tuned"
    train(TrainArgs(dataset, tuned, stage1_steps=2, stage2_steps=0, batch_size=4, threads=1, init=base,
                    colour_lexicon=True, colour_synonyms=0.5, new_lr=1e-2))
    before, after = load_file(str(base / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    assert load_checkpoint(tuned).config.colour_lexicon
    assert json.loads((tuned / "meta.json").read_text())["colour_synonyms"] == 0.5
    assert sorted(set(after) - set(before)) == ["backbone.lexicon.bias", "backbone.lexicon.weight"]
    assert np.abs(after["backbone.lexicon.weight"]).max() > 1e-3  # learnt off its zero init
    with pytest.raises(UserError, match="--colour-lexicon"):
        main(["--data", str(dataset), "--out", str(tmp_path / "s"), "--colour-synonyms", "0.3"])


def test_the_size_lexicon_is_added_to_an_init_and_learns_off_its_zero_init(dataset: Path, tmp_path: Path) -> None:
    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    tuned = tmp_path / "tuned"
    train(TrainArgs(dataset, tuned, stage1_steps=2, stage2_steps=0, batch_size=4, threads=1, init=base,
                    size_lexicon=True, new_lr=1e-2))
    before, after = load_file(str(base / "model.safetensors")), load_file(str(tuned / "model.safetensors"))
    assert load_checkpoint(tuned).config.size_lexicon and not load_checkpoint(base).config.size_lexicon
    assert sorted(set(after) - set(before)) == ["backbone.size_lexicon.bias", "backbone.size_lexicon.weight"]
    assert np.abs(after["backbone.size_lexicon.weight"]).max() > 1e-3
    from flightapp.common.errors import UserError
    with pytest.raises(UserError, match="widens the size lexicon"):  # its projection would change shape
        train(TrainArgs(dataset, tmp_path / "alt", stage1_steps=1, stage2_steps=0, batch_size=4, threads=1,
                        init=tuned, size_lexicon=True, size_altitude=True))
    altitude = tmp_path / "altitude"
    train(TrainArgs(dataset, altitude, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1, init=base,
                    size_lexicon=True, size_altitude=True))
    assert load_file(str(altitude / "model.safetensors"))["backbone.size_lexicon.weight"].shape == (128, 5)


def test_grid_attention_is_added_to_an_init_as_the_identity_and_then_learns(dataset: Path, tmp_path: Path) -> None:
    import torch

    base = tmp_path / "base"
    train(TrainArgs(dataset, base, stage1_steps=1, stage2_steps=0, batch_size=4, threads=1))
    model = load_checkpoint(base).eval()
    batch = ShardDataset(dataset).batch(np.arange(4))
    added = load_checkpoint(base, config_changes={"grid_attention": True}).eval()
    with torch.no_grad():
        t = to_tensors(batch, model.device)
        plain = model.backbone.encode_vision(stack_views(t["front"], t["down"]),
                                             model.backbone.encode_text(t["instruction"], t["state"]))
        new = added.backbone.encode_vision(stack_views(t["front"], t["down"]),
                                           added.backbone.encode_text(t["instruction"], t["state"]))
    assert all(torch.equal(a, b) for a, b in zip(plain, new))  # the zero-initialised block changes nothing
    tuned = tmp_path / "tuned"
    train(TrainArgs(dataset, tuned, stage1_steps=2, stage2_steps=0, batch_size=4, threads=1, init=base,
                    grid_attention=True, new_lr=1e-2))
    after = load_file(str(tuned / "model.safetensors"))
    assert load_checkpoint(tuned).config.grid_attention
    assert all(k.startswith("backbone.vision.grid_attention.") for k in set(after) - set(load_file(
        str(base / "model.safetensors"))))
    assert np.abs(after["backbone.vision.grid_attention.out.weight"]).max() > 1e-3
    with pytest.raises(ValueError, match="grid_attention is for the tiny backbone"):
        FreqNavConfig(backbone="qwen2.5-vl", grid_attention=True)


def run(dataset: Path, out: Path, resume: bool = False, stop_after: int | None = None,
        ema: float = 0.0) -> dict[str, np.ndarray]:
    train(TrainArgs(dataset, out, stage1_steps=3, stage2_steps=3, batch_size=4, seed=0, save_every=100,
                    resume=resume, threads=1, stop_after=stop_after, ema=ema))
    return load_file(str(out / "model.safetensors"))


def test_training_is_deterministic_and_resumable(dataset: Path, tmp_path: Path) -> None:
    a = run(dataset, tmp_path / "a")
    b = run(dataset, tmp_path / "b")
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    # Interrupted after 2 steps of stage 1, then resumed: the same weights as the straight run.
    partial = run(dataset, tmp_path / "c", stop_after=2)
    assert not all(np.array_equal(a[k], partial[k]) for k in a)
    c = run(dataset, tmp_path / "c", resume=True)
    assert all(np.allclose(a[k], c[k], atol=1e-6) for k in a)
    assert load_checkpoint(tmp_path / "c").config.routed


def test_ema_ends_each_stage_on_the_weight_average_and_resumes_exactly(dataset: Path, tmp_path: Path) -> None:
    plain = run(dataset, tmp_path / "plain")
    # A decay of ~0 averages nothing in: the last iterate, i.e. the plain run's weights.
    last = run(dataset, tmp_path / "last", ema=1e-12)
    assert all(np.allclose(plain[k], last[k], atol=1e-6) for k in plain)
    averaged = run(dataset, tmp_path / "avg", ema=0.5)
    moved = [k for k in plain if not np.allclose(plain[k], averaged[k], atol=1e-6)]
    assert any(k.startswith("backbone.") for k in moved)  # stage 1's average
    assert any(k.startswith("action_head.") for k in moved)  # stage 2's
    assert json.loads((tmp_path / "avg" / "meta.json").read_text())["ema"] == 0.5
    # Stopped mid stage 1 and resumed: the average is restored with the optimiser, the same weights.
    run(dataset, tmp_path / "resumed", stop_after=2, ema=0.5)
    resumed = run(dataset, tmp_path / "resumed", resume=True, ema=0.5)
    assert all(np.allclose(averaged[k], resumed[k], atol=1e-6) for k in averaged)


def test_torchrun_ddp_with_two_gloo_processes(dataset: Path, tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    out = tmp_path / "ddp"
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    proc = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2",
                           "--master_addr", "127.0.0.1", "--master_port", str(free_port("tcp")), "-m", "flightapp.cli.main", "train",
                           "--data", str(dataset), "--out", str(out), "--stage1-steps", "2", "--stage2-steps", "2",
                           "--batch-size", "2", "--threads", "1"],
                          capture_output=True, text=True, timeout=600, cwd=REPO, env=env)
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert load_checkpoint(out).num_parameters() > 0
