"""The learned landing verifier: its metric view, its checkpoint files, and that training teaches it."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from flightapp.lexicon.colours import LEXICON_RGB
from flightapp.lexicon.sizes import SIZES_M
from flightapp.policies.landing.config import LandingCheckConfig
from flightapp.policies.landing.verifier import (
    GROUND_M_PER_PX,
    NONE,
    VIEW_PX,
    Reading,
    Verifier,
    VerifierConfig,
    VerifierError,
    colour_probability,
    judge,
    judges_words,
    knows_words,
    load_verifier,
    mean_reading,
    metric_view,
    save_verifier,
    size_probability,
    verdicts,
)
from flightapp.training.verifier_train import fit_attribute_head, render_views, score, train_verifier
from sim.camera import FOCAL_PX, IMAGE_SIZE
from sim.world import ALL_COLOURS

THRESHOLD = LandingCheckConfig().verifier_threshold  # the learned landing check's bar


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
    # 200 steps (here: empty 90 %, own 64 %, category 57 %; 300 steps: 94, 74, 57): half the views are from
    # 6-14 m, where a long object is seen only in part
    model = train_verifier(train, test, steps=200, batch=32, lr=2e-3, seed=0)
    s = score(model, test, 0.2)
    # bare ground is a third of the views; telling it from an object needs the pixels, not the prior
    assert s.empty_rejected > 70.0 and s.own_accepted > 50.0
    assert s.category_accuracy > untrained.category_accuracy + 20.0


def test_an_unlearnt_colour_is_read_against_the_lexicon_and_the_taught_colours() -> None:
    taught = np.array([ALL_COLOURS[n] for n in ("red", "yellow", "white", "grey")], float)
    orange = 255 * np.asarray(LEXICON_RGB["orange"])
    # as the world renders orange (245, 125, 25): nearer CSS orange (255, 165, 0) than any taught colour
    assert colour_probability(np.array([245.0, 125.0, 25.0]), orange, taught) > 0.5
    # a yellow object is refused at the landing bar (CSS orange lies 49 RGB units from the world's yellow)
    assert colour_probability(np.array(ALL_COLOURS["yellow"], float), orange, taught) < THRESHOLD
    assert colour_probability(np.array(ALL_COLOURS["red"], float), orange, taught) < 0.01


def test_an_unlearnt_kind_is_read_against_the_size_lexicon_and_the_taught_kinds() -> None:
    boat = SIZES_M["boat"]  # 6.0 x 2.3 m
    taught = np.array([SIZES_M[w] for w in ("truck", "car", "van", "bus", "tent", "container")])
    assert size_probability(np.log(boat), boat, taught) > THRESHOLD
    assert size_probability(np.log([6.0, 2.3, 9.0]), boat, taught) > THRESHOLD  # height: not judged
    # what a taught kind's footprint reads as is that kind, not a boat
    for kind in ("car", "van", "truck", "bus"):
        assert size_probability(np.log(SIZES_M[kind]), boat, taught) < THRESHOLD
    assert size_probability(np.log([1.8, 0.6, 1.1]), SIZES_M["bicycle"], taught) > 0.99


def _reading(config: VerifierConfig, category: str, colour: str, rgb: tuple[float, float, float],
             size_m: tuple[float, float, float]) -> Reading:
    """A confident read of one object (what the classifier and the head would say of it)."""
    p_cat = np.full(len(config.categories), 0.02)
    p_cat[config.categories.index(category)] = 1.0
    p_col = np.full(len(config.colours), 0.02)
    p_col[config.colours.index(colour)] = 1.0
    return Reading(p_cat / p_cat.sum(), p_col / p_col.sum(), np.r_[np.asarray(rgb) / 255.0, np.log(size_m)])


def test_several_views_are_judged_by_their_reads_averaged() -> None:
    taught = ("white", "grey", "beige", "red")
    cfg = VerifierConfig(taught_colours=tuple((n, *ALL_COLOURS[n]) for n in taught))
    silver = 255 * np.asarray(LEXICON_RGB["silver"])  # (192, 192, 192)
    # two views of one silver truck whose colour reads come out 45 RGB units too bright and too dark: each
    # alone is nearer white or grey than CSS silver, their average is silver itself
    views = [_reading(cfg, "truck", "other", tuple(silver + d), SIZES_M["truck"]) for d in (45.0, -45.0)]
    alone = [judge(cfg, r, "silver", "truck").colour for r in views]
    assert all(p is not None and p < THRESHOLD for p in alone)
    both = judge(cfg, mean_reading(views), "silver", "truck")
    assert both.colour is not None and both.colour > 0.5 and both.matches(THRESHOLD)
    # learnt words: the averaged read's probabilities are the views' averaged probabilities, as before
    learnt = [_reading(cfg, c, "red", (200, 30, 35), SIZES_M["truck"]) for c in ("truck", "car")]
    mean = judge(cfg, mean_reading(learnt), "red", "truck")
    singles = [judge(cfg, r, "red", "truck") for r in learnt]
    assert mean.category == pytest.approx(np.mean([v.category for v in singles]), abs=1e-12)
    assert mean.colour == pytest.approx(np.mean([v.colour for v in singles]), abs=1e-12)
    assert mean.something == pytest.approx(np.mean([v.something for v in singles]), abs=1e-12)


def test_views_of_bare_ground_do_not_colour_the_objects_read() -> None:
    taught = ("white", "grey", "beige", "red")
    cfg = VerifierConfig(taught_colours=tuple((n, *ALL_COLOURS[n]) for n in taught))
    silver = tuple(255 * np.asarray(LEXICON_RGB["silver"]))
    boat = _reading(cfg, "other", "other", silver, SIZES_M["boat"])
    # the head's read of a snowfield: white, and the size of a car
    snow = _reading(cfg, NONE, "other", ALL_COLOURS["white"], SIZES_M["car"])
    mean = mean_reading([boat, snow, snow])
    assert mean.attributes == pytest.approx(boat.attributes)
    verdict = judge(cfg, mean, "silver", "boat")
    assert verdict.colour is not None and verdict.colour > 0.5
    assert verdict.category is not None and verdict.category > THRESHOLD
    # the one view that shows the boat speaks for the place, though most views show bare ground (a small
    # object is under only a few of the views within a stop's radius)
    assert verdict.something > 0.5 and verdict.matches(THRESHOLD)
    # with no view showing an object the attributes are all the views' (nothing else to read)
    assert mean_reading([snow, snow]).attributes == pytest.approx(snow.attributes)
    assert not judge(cfg, mean_reading([snow, snow]), "silver", "boat").matches(THRESHOLD)
    # learnt words (the head did not run): every view is averaged, so most must show the named object
    truck = replace(_reading(cfg, "truck", "red", ALL_COLOURS["red"], SIZES_M["truck"]), attributes=None)
    ground = replace(snow, attributes=None)
    assert judge(cfg, mean_reading([truck, truck, ground]), "red", "truck").matches(THRESHOLD)
    assert not judge(cfg, mean_reading([truck, ground, ground]), "red", "truck").matches(THRESHOLD)


def test_with_an_attribute_head_lexicon_words_are_judged_and_others_still_not() -> None:
    plain = VerifierConfig()
    with_head = VerifierConfig(taught_colours=(("red", 200, 30, 35),))
    assert not judges_words(plain, "silver", "truck") and not judges_words(plain, "red", "boat")
    assert judges_words(with_head, "silver", "truck") and judges_words(with_head, "orange", "bicycle")
    assert judges_words(with_head, "red", "truck")
    assert not judges_words(with_head, "zorblax", "truck") and not judges_words(with_head, "red", "gizmo")


def test_the_attribute_head_learns_to_read_colour_and_size_and_round_trips(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    train = render_views(("seen", "broad"), 400_000, 40, rng, randomize=False)
    torch.manual_seed(0)
    base = Verifier(VerifierConfig()).eval()
    obj = train.colour >= 0
    x = torch.from_numpy(train.views[obj]).permute(0, 3, 1, 2).float()
    alt = torch.from_numpy(train.altitude_m[obj])
    y = train.attributes[obj]

    def rms(model: Verifier) -> tuple[float, float]:
        with torch.inference_mode():
            a = model.read_metric(x, alt)[2].numpy()
        return (float(np.sqrt(((a[:, :3] - y[:, :3]) ** 2).mean())),
                float(np.sqrt(((a[:, 3:5] - y[:, 3:5]) ** 2).mean())))

    untrained = fit_attribute_head(base, train, steps=0, seed=0)
    # 200 steps at lr 2e-3 (the recipe's 3,000 take 20 min): errors here 0.48 and 0.30 of the untrained head's
    model = fit_attribute_head(base, train, steps=200, seed=0, lr=2e-3)
    assert model.config.has_attributes and "red" in [c[0] for c in model.config.taught_colours]
    (rgb0, size0), (rgb1, size1) = rms(untrained), rms(model)
    assert rgb1 < 0.5 * rgb0 and size1 < 0.5 * size0
    # the classifier is the frozen one: its answers do not move
    imgs = np.random.default_rng(1).integers(0, 255, (2, IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
    assert verdicts(model, imgs, np.array([10.0, 20.0]), "red", "truck") == \
        verdicts(base, imgs, np.array([10.0, 20.0]), "red", "truck")
    save_verifier(model, tmp_path / "v", {})
    back = load_verifier(tmp_path / "v")
    assert back.config == model.config
    for colour, category in (("orange", "boat"), ("silver", "truck"), ("red", "bicycle")):
        here, there = (verdicts(m, imgs, np.array([10.0, 20.0]), colour, category) for m in (model, back))
        assert here == there and all(v.category is not None and v.colour is not None for v in here)


def test_repainted_training_objects_never_come_near_a_held_out_colour() -> None:
    from flightapp.training.verifier_train import HELD_OUT_MARGIN, PAINTED, _paint
    from sim.world import COLOURS

    rng = np.random.default_rng(0)
    paints = np.array([_paint(rng) for _ in range(3000)], float)
    for colour in ("orange", "silver"):
        for look in (np.array(COLOURS[colour], float), 255 * np.asarray(LEXICON_RGB[colour])):
            assert np.linalg.norm(paints - look, axis=1).min() >= HELD_OUT_MARGIN
    views = render_views(("seen",), 400_000, 4, rng, randomize=False, paint_share=1.0)
    obj = views.colour >= 0
    assert (views.raw_colour[obj] == PAINTED).all()
    assert (views.colour[obj] == VerifierConfig().colours.index("other")).all()
    # the labels are each object's own paint, not a palette colour
    assert len({tuple(a) for a in np.round(255 * views.attributes[obj, :3])}) > 0.8 * obj.sum()
