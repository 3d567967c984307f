"""Procedural world generation."""

import math

import numpy as np
import pytest

from sim.world import (
    ALL_COLOURS,
    BROAD_CATEGORY_SIZES,
    CATEGORIES,
    CATEGORY_SIZES,
    COLOUR_NAMES,
    COLOURS,
    GROUND_STYLES,
    TARGET_MAX_DISTANCE_M,
    TARGET_MIN_DISTANCE_M,
    WIDE_CATEGORY_SIZES,
    WIDE_COLOURS,
    generate_world,
)


def test_same_seed_same_world_other_seed_differs():
    a = generate_world(11, "urban", "truck", "red")
    b = generate_world(11, "urban", "truck", "red")
    c = generate_world(12, "urban", "truck", "red")
    assert a == b
    assert (a.target_north, a.target_east) != (c.target_north, c.target_east)
    assert a.buildings != c.buildings


@pytest.mark.parametrize("style", GROUND_STYLES)
def test_target_distance_and_single_target(style):
    for seed in range(15):
        w = generate_world(seed, style, "car", "blue")
        targets = [o for o in w.objects if o.is_target]
        assert len(targets) == 1
        t = targets[0]
        assert (t.category, t.colour) == ("car", "blue")
        assert TARGET_MIN_DISTANCE_M <= math.hypot(t.north, t.east) <= TARGET_MAX_DISTANCE_M
        assert (w.target_north, w.target_east) == (t.north, t.east)


def test_explicit_distance_and_bearing():
    w = generate_world(3, "meadow", "bus", "yellow", 200.0, math.radians(90.0))
    assert w.target.north == pytest.approx(0.0, abs=1e-9)
    assert w.target.east == pytest.approx(200.0)
    with pytest.raises(ValueError, match="outside"):
        generate_world(3, "meadow", "bus", "yellow", 20.0)


def test_distractors_share_colour_or_category():
    w = generate_world(5, "snowy", "van", "white")
    d = w.distractors
    same_colour = [o for o in d if o.colour == "white"]
    same_cat = [o for o in d if o.category == "van"]
    assert len(same_colour) >= 3 and len(same_cat) >= 3
    for o in d:
        assert (o.colour == "white") != (o.category == "van"), o  # exactly one shared attribute
    assert all(o.length == pytest.approx(CATEGORY_SIZES[o.category][0], rel=0.06) for o in w.objects)


def test_distractor_vocabulary_can_exclude_held_out_attributes():
    w = generate_world(
        8, "urban", "truck", "red",
        distractor_categories=("truck", "car", "van"), distractor_colours=("red", "blue"),
    )
    assert {o.category for o in w.objects} <= {"truck", "car", "van"}
    assert {o.colour for o in w.objects} <= {"red", "blue"}


def _footprint_clear(a, b, margin=0.0):
    ra = 0.5 * math.hypot(a.length, a.width)
    rb = 0.5 * math.hypot(b.length, b.width)
    return math.hypot(a.north - b.north, a.east - b.east) > ra + rb + margin


@pytest.mark.parametrize("style", ["urban", "forest"])
def test_clutter_does_not_overlap_objects_and_is_bounded(style):
    w = generate_world(21, style, "tent", "green")
    clutter = [*w.buildings, *w.trees]
    assert len(clutter) > 20
    for obj in w.objects:
        for box in clutter:
            assert _footprint_clear(obj, box), (obj, box)
    for box in clutter:
        assert math.hypot(box.north, box.east) <= 600.0
    # Clutter stays out of each other's way too, and away from the start.
    for i, a in enumerate(clutter):
        assert math.hypot(a.north, a.east) > 20.0
        for b in clutter[i + 1 :]:
            assert _footprint_clear(a, b)


def test_absent_target_world():
    w = generate_world(4, "urban", "truck", "red", 150.0, 0.0, target_present=False)
    assert w.target is None and not w.target_present
    assert not any(o.category == "truck" and o.colour == "red" for o in w.objects)
    assert any(o.colour == "red" for o in w.objects) and any(o.category == "truck" for o in w.objects)
    present = generate_world(4, "urban", "truck", "red", 150.0, 0.0)
    assert (w.target_north, w.target_east) == (present.target_north, present.target_east)


def test_unknown_attributes_raise():
    with pytest.raises(ValueError, match="category"):
        generate_world(0, "urban", "spaceship", "red")
    with pytest.raises(ValueError, match="colour"):
        generate_world(0, "urban", "truck", "plaid")
    with pytest.raises(ValueError, match="ground style"):
        generate_world(0, "lunar", "truck", "red")


def test_vocabulary_sizes():
    assert {"truck", "car", "van", "bus", "tent", "container", "boat", "bicycle"} <= set(CATEGORIES)
    assert {"red", "blue", "white", "yellow", "green", "black", "orange", "silver"} <= set(COLOUR_NAMES)
    rgb = np.array([COLOURS[name] for name in COLOUR_NAMES])
    assert rgb.min() >= 0 and rgb.max() <= 255
    # Colours must be distinguishable from each other (min pairwise RGB distance).
    d = np.linalg.norm(rgb[:, None, :] - rgb[None, :, :], axis=-1)
    assert d[~np.eye(len(rgb), dtype=bool)].min() > 40


def test_wide_and_broad_training_words_keep_the_held_out_words_honest():
    from sim.scenario import _SYNONYMS, HELD_OUT_CATEGORIES, HELD_OUT_COLOURS

    held = (*HELD_OUT_COLOURS, *HELD_OUT_CATEGORIES, *(k for k, v in _SYNONYMS.items() if v in HELD_OUT_CATEGORIES))
    for word in (*WIDE_COLOURS, *WIDE_CATEGORY_SIZES, *BROAD_CATEGORY_SIZES):
        assert not any(h in word for h in held), word
        assert word not in COLOUR_NAMES and word not in CATEGORIES and word not in _SYNONYMS, word
    for name, rgb in WIDE_COLOURS.items():
        for h in HELD_OUT_COLOURS:
            assert np.linalg.norm(np.subtract(rgb, COLOURS[h])) >= 60, (name, h)
    rgb = np.array(list(ALL_COLOURS.values()))
    d = np.linalg.norm(rgb[:, None, :] - rgb[None, :, :], axis=-1)
    assert d[~np.eye(len(rgb), dtype=bool)].min() > 40  # every colour tells apart from every other
    for name, (length, width, height) in (WIDE_CATEGORY_SIZES | BROAD_CATEGORY_SIZES).items():
        assert length >= width >= 0.5 and height <= 4.0, name  # seen from above, landable, below cruise
        for h in HELD_OUT_CATEGORIES:
            hl, hw, _ = CATEGORY_SIZES[h]
            assert abs(length / hl - 1) > 0.15 or abs(width / hw - 1) > 0.15, (name, h)


def test_a_world_renders_wide_training_words():
    w = generate_world(3, "meadow", "tractor", "purple")
    assert w.target.description == "purple tractor" and w.target.rgb == WIDE_COLOURS["purple"]
    assert w.target.length / w.target.width == pytest.approx(4.0 / 2.3)
