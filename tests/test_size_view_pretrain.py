"""flightapp pretrain-size-view: rendered object views, the match question, the frozen hand-over to train."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flightapp.cli.main import main as cli_main
from flightapp.common.errors import UserError
from flightapp.freqnav.config import tiny
from flightapp.freqnav.model import FreqNavModel
from flightapp.lexicon.sizes import size_word
from flightapp.training.size_view_pretrain import (
    ObjectViews,
    load_size_view,
    match_logits,
    pretrain,
    question_rows,
    render_object_views,
    save_size_view,
)
from flightapp.training.train import TrainArgs, train
from sim.scenario import HELD_OUT_CATEGORIES, HELD_OUT_COLOURS, SPLITS, parse_target


@pytest.fixture(scope="module")
def views() -> ObjectViews:
    return render_object_views("seen", 200_000, 4, np.random.default_rng(0))


def test_views_look_down_at_every_object_of_training_worlds_only(views: ObjectViews) -> None:
    n = len(views.category)
    assert n >= 12 and views.images.shape == (n, 224, 224, 3) and views.images.dtype == np.uint8
    # nothing held out, not even on distractors
    assert set(views.category) <= set(SPLITS["seen"]["categories"])
    assert not set(views.category) & set(HELD_OUT_CATEGORIES)
    assert not set(views.colour) & set(HELD_OUT_COLOURS)
    assert ((views.altitude_m >= 10) & (views.altitude_m <= 25)).all()
    # an object under the centre: the view's middle differs from its corners (the ground) far more
    # often than chance would have it
    mid = views.images[:, 100:124, 100:124].reshape(n, -1, 3).mean(1)
    corner = views.images[:, :24, :24].reshape(n, -1, 3).mean(1)
    assert (np.abs(mid - corner).sum(1) > 30).mean() > 0.7


def test_randomize_recolours_the_ground_not_the_objects(views: ObjectViews,
                                                        monkeypatch: pytest.MonkeyPatch) -> None:
    from flightapp.training import size_view_pretrain

    # a fixed dark tint (and no draws from the generator, so the poses are the fixture's)
    monkeypatch.setattr(size_view_pretrain, "random_ground_tint", lambda rng: (0.6, 0.6, 0.6))
    tinted = render_object_views("seen", 200_000, 4, np.random.default_rng(0), randomize=True)
    assert np.array_equal(tinted.altitude_m, views.altitude_m)
    ratio = tinted.images[:, :24, :24].mean() / views.images[:, :24, :24].mean()  # corners: ground
    assert 0.5 < ratio < 0.7
    # every view has its object, untouched: a patch of pixels that the tint did not change
    same = (np.abs(tinted.images.astype(int) - views.images).max(axis=3) <= 1).sum(axis=(1, 2))
    assert (same >= 50).all()


def test_each_view_is_asked_three_times_own_then_another_category_then_another_colour(
        views: ObjectViews) -> None:
    idx = np.arange(6)
    seen = SPLITS["seen"]
    images, alts, texts, labels = question_rows(views, idx, seen["categories"], seen["colours"],
                                                np.random.default_rng(1))
    assert images.shape[0] == 18
    assert torch.equal(images[:6], images[6:12]) and torch.equal(images[:6], images[12:])
    assert labels.tolist() == [1] * 6 + [0] * 12
    assert np.array_equal(alts[:6], alts[6:12]) and np.array_equal(alts[:6], alts[12:])
    for i in idx:
        own, other, recoloured = (parse_target(texts[k]) for k in (i, 6 + i, 12 + i))
        assert own == (views.colour[i], views.category[i])
        assert other[0] == views.colour[i] and other[1] != views.category[i]
        assert recoloured[1] == views.category[i] and recoloured[0] != views.colour[i]
        assert recoloured[0] in seen["colours"]


def test_half_the_other_categories_are_the_nearest_in_length() -> None:
    broad = SPLITS["broad"]["categories"]
    car = ObjectViews(np.zeros((1, 224, 224, 3), np.uint8), np.array([15.0], np.float32), np.array(["car"]),
                      np.array(["red"]))
    picks = [question_rows(car, np.array([0]), broad, ("red", "blue"), np.random.default_rng(k))[2][1]
             for k in range(200)]
    near = {"coupe", "convertible", "roller", "humvee"}  # 4.5-4.6 m long in the size lexicon, as a car
    named = [size_word(t) for t in picks]
    share = sum(c in near for c in named) / len(named)
    # half from the NEAR_SIZE nearest, plus the few of them that a uniform draw over 86 gives
    assert 0.35 < share < 0.7 and "car" not in named and len(set(named)) > 30


def test_pretraining_moves_only_the_size_view_and_the_head_learns(views: ObjectViews) -> None:
    torch.manual_seed(0)
    model = FreqNavModel(tiny(film=True, size_view=True))
    before = {k: v.clone() for k, v in model.state_dict().items()}
    head, score = pretrain(model, views, views, SPLITS["seen"]["categories"], SPLITS["seen"]["colours"],
                           steps=120, batch=16, lr=1e-3, seed=0)
    changed = {k for k, v in model.state_dict().items() if not torch.equal(v, before[k])}
    trained = ("backbone.vision.size_view.stem.", "backbone.vision.size_view.film.")
    assert changed and all(k.startswith(trained) for k in changed)
    # on the views it trained on (balanced over one match and two mismatches): it can learn the question
    assert score.accuracy > 75.0 and score.own_accepted > 75.0 and score.other_colour_rejected > 75.0
    logits = match_logits(model, head, torch.from_numpy(views.images[:2]), views.altitude_m[:2],
                          ["land on the red truck", "land on the red truck"])
    assert logits.shape == (2,) and torch.isfinite(logits).all()


def test_a_saved_size_view_loads_frozen_and_refuses_a_mismatch(tmp_path: Path) -> None:
    torch.manual_seed(0)
    src = FreqNavModel(tiny(film=True, size_view=True))
    for p in src.backbone.vision.size_view.parameters():
        torch.nn.init.normal_(p)
    path = tmp_path / "sv.safetensors"
    save_size_view(src, path, {"init_sha256": "abc"})
    dst = FreqNavModel(tiny(film=True, size_view=True, size_view_frozen=True))
    load_size_view(dst, path, "abc")
    a, b = src.backbone.vision.size_view.state_dict(), dst.backbone.vision.size_view.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a if not k.startswith("out."))
    assert torch.count_nonzero(b["out.weight"]) == 0  # the projection is not pretrained: it starts at zero
    dst.set_stage(1)
    view = dst.backbone.vision.size_view
    assert not any(p.requires_grad for p in (*view.stem.parameters(), *view.film.parameters()))
    assert all(p.requires_grad for p in view.out.parameters())
    assert dst.backbone.vision.stem[0].weight.requires_grad  # the rest of the encoder still trains
    with pytest.raises(UserError, match="another --init checkpoint"):
        load_size_view(dst, path, "def")
    (tmp_path / "bad.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(UserError, match="not a readable safetensors file"):
        load_size_view(dst, tmp_path / "bad.safetensors", None)
    with pytest.raises(ValueError, match="size_view_frozen needs size_view"):
        tiny(size_view_frozen=True)


def test_cli_bad_input_is_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:  # out of range: the parser's one line, exit 2
        cli_main(["pretrain-size-view", "--steps", "0"])
    assert exc.value.code == 2
    assert cli_main(["train", "--size-view-init", "x.safetensors", "--data", "nowhere"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and "argument --steps: must be >= 1, got 0" in err[0] and "add the --init" in err[1]
    with pytest.raises(UserError, match="add the --init"):  # the API refuses it too, not only the CLI
        train(TrainArgs(data=Path("nowhere"), out=Path("nowhere"), size_view_init=Path("x.safetensors")))
