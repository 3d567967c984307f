"""The learned landing verifier: its metric view, its checkpoint files, and that training teaches it."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from flightapp.verifier import (GROUND_M_PER_PX, NONE, VIEW_PX, Verifier, VerifierConfig, VerifierError,
                                knows_words, load_verifier, metric_view, save_verifier, verdicts)
from flightapp.verifier_train import render_views, score, train_verifier
from sim.camera import FOCAL_PX, IMAGE_SIZE


def _white_extent(view: np.ndarray) -> int:
    """Pixels across the bright square along the middle row."""
    return int((view[VIEW_PX // 2] > 127).sum())


@pytest.mark.parametrize("altitude_m", [8.0, 15.0, 28.0])
def test_the_metric_view_shows_the_same_ground_at_the_same_scale_from_any_altitude(altitude_m: float) -> None:
    half_m = 3.0  # a 6 m square of ground under the camera
    half_px = FOCAL_PX * half_m / altitude_m
    c = (IMAGE_SIZE - 1) / 2
    u = np.arange(IMAGE_SIZE)
    inside = np.abs(u - c) <= half_px
    img = np.where(inside[:, None] & inside[None, :], 255.0, 0.0).astype(np.float32)
    x = torch.from_numpy(np.stack([img] * 3))[None]
    view = metric_view(x, torch.tensor([altitude_m]))[0, 0].numpy()
    assert view.shape == (VIEW_PX, VIEW_PX)
    assert abs(_white_extent(view) - 2 * half_m / GROUND_M_PER_PX) <= 2


def test_a_verifier_checkpoint_round_trips_and_a_broken_one_gives_one_line(tmp_path: Path) -> None:
    torch.manual_seed(0)
    model = Verifier(VerifierConfig()).eval()
    save_verifier(model, tmp_path / "v", {"steps": "0"})
    back = load_verifier(tmp_path / "v")
    imgs = np.random.default_rng(0).integers(0, 255, (2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    assert verdicts(model, imgs, np.array([10.0, 20.0]), "red", "truck") == \
        verdicts(back, imgs, np.array([10.0, 20.0]), "red", "truck")
    (tmp_path / "v" / "weights.safetensors").write_bytes(b"not a safetensors file")
    with pytest.raises(VerifierError) as err:
        load_verifier(tmp_path / "v")
    assert "\n" not in str(err.value) and "cannot load" in str(err.value)
    with pytest.raises(VerifierError):
        load_verifier(tmp_path / "missing")


def test_words_the_verifier_never_learnt_are_not_judged() -> None:
    model = Verifier(VerifierConfig()).eval()
    imgs = np.zeros((1, IMAGE_SIZE, IMAGE_SIZE, 3), np.uint8)
    v = verdicts(model, imgs, np.array([12.0]), "orange", "boat")[0]
    assert v.category is None and v.colour is None
    v = verdicts(model, imgs, np.array([12.0]), "red", "truck")[0]
    assert v.category is not None and v.colour is not None
    cfg = model.config
    assert knows_words(cfg, "red", "truck") and knows_words(cfg, "", "truck")
    assert not knows_words(cfg, "silver", "truck") and not knows_words(cfg, "red", "boat")


def test_training_on_rendered_views_teaches_objects_from_bare_ground() -> None:
    rng = np.random.default_rng(0)
    train = render_views(("seen",), 400_000, 40, rng, randomize=False)
    test = render_views(("seen",), 500_000, 12, rng, randomize=False)
    none = VerifierConfig().categories.index(NONE)
    assert (train.category == none).any() and (train.category != none).any()
    untrained = score(Verifier(VerifierConfig()).eval(), test, 0.2)
    # 300 steps: half the views are from 6-14 m now, where a long object is seen only in part
    model = train_verifier(train, test, steps=300, batch=32, lr=2e-3, seed=0)
    s = score(model, test, 0.2)
    # bare ground is a third of the views; telling it from an object needs the pixels, not the prior
    assert s.empty_rejected > 70.0 and s.own_accepted > 50.0
    assert s.category_accuracy > untrained.category_accuracy + 20.0
