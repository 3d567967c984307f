"""Scenario files, splits and instruction parsing."""

import json
import math

import numpy as np
import pytest

from sim.scenario import (
    DEFAULT_SCENARIO_PATH,
    HELD_OUT_CATEGORIES,
    HELD_OUT_COLOURS,
    SCENARIO_DIR,
    SPLITS,
    RoughTarget,
    Scenario,
    ScenarioError,
    StartPose,
    default_scenario,
    load_scenario,
    parse_target,
    random_scenario,
    save_scenario,
)


def test_default_scenario_is_a_red_truck_150m_away():
    s = default_scenario()
    assert DEFAULT_SCENARIO_PATH.exists()
    assert s.instruction == "land on the red truck" and s.ground_style == "urban"
    w = s.world()
    assert (w.target.category, w.target.colour) == ("truck", "red")
    assert math.hypot(w.target.north, w.target.east) == pytest.approx(150.0, abs=1.0)
    assert (s.home.lat_deg, s.home.lon_deg, s.home.alt_m) == (47.397742, 8.545594, 488.0)


def test_absent_target_scenario():
    s = load_scenario(SCENARIO_DIR / "absent_target.json")
    w = s.world()
    assert not s.target_present and w.target is None
    descs = [o.description for o in w.objects]
    assert "red truck" not in descs
    assert "red car" in descs and "blue truck" in descs


def _rich_scenario() -> Scenario:
    return Scenario(
        name="rt",
        seed=9,
        ground_style="snowy",
        target_category="van",
        target_colour="blue",
        instruction="find the blue van and land on it",
        target_distance_m=220.0,
        target_bearing_deg=-45.0,
        start=StartPose(1.5, -2.0, 90.0),
        rough_target=RoughTarget(150.0, -160.0, 80.0),
        extra_distractors=(("car", "blue"),),
        faults=[{"kind": "wind", "at_s": 20.0, "east_mps": 5.0, "turbulence": 1.0},
                {"kind": "motor", "at_s": 30.0, "duration_s": 5.0, "index": 2, "health": 0.6}],
        max_steps=222,
    )


@pytest.mark.parametrize("suffix", [".json", ".toml"])
def test_round_trip(tmp_path, suffix):
    s = _rich_scenario()
    path = tmp_path / f"s{suffix}"
    save_scenario(s, path)
    back = load_scenario(path)
    assert back == s
    assert back.world() == s.world()


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def _base_dict():
    return json.loads(DEFAULT_SCENARIO_PATH.read_text())


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda d: d.update(target_colour="plaid"), "unknown target_colour 'plaid'"),
        (lambda d: d.update(target_category="spaceship"), "unknown target_category 'spaceship'"),
        (lambda d: d.update(ground_style="lunar"), "unknown ground_style 'lunar'"),
        (lambda d: d.pop("seed"), "missing required field 'seed'"),
        (lambda d: d.update(seed="seven"), "seed must be an integer"),
        (lambda d: d.update(target_distance_m="far"), "target_distance_m must be a number"),
        (lambda d: d.update(target_distance_m=900.0), "outside"),
        (lambda d: d.update(target_present="yes"), "target_present must be true or false"),
        (lambda d: d.update(colour="red"), "unknown key 'colour'"),
        (lambda d: d["start"].update(yaw_deg="north"), "start.yaw_deg must be a number"),
        (lambda d: d.update(start=[0, 0]), "start must be a table"),
    ],
)
def test_bad_values_raise_clear_errors(tmp_path, mutate, needle):
    d = _base_dict()
    mutate(d)
    p = _write(tmp_path, "bad.json", json.dumps(d))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(p)
    msg = str(exc.value)
    assert needle in msg and "bad.json" in msg and "\n" not in msg


def test_bad_files_raise_clear_errors(tmp_path):
    with pytest.raises(ScenarioError, match="not found"):
        load_scenario(tmp_path / "nope.json")
    with pytest.raises(ScenarioError, match="bad JSON at line 1"):
        load_scenario(_write(tmp_path, "a.json", '{"name": '))
    with pytest.raises(ScenarioError, match="bad TOML"):
        load_scenario(_write(tmp_path, "a.toml", "name = = 3"))
    with pytest.raises(ScenarioError, match="unsupported scenario file type"):
        load_scenario(_write(tmp_path, "a.yaml", "name: x"))
    with pytest.raises(ScenarioError, match="must be a table"):
        load_scenario(_write(tmp_path, "b.json", "[1, 2]"))
    assert issubclass(ScenarioError, ValueError)


@pytest.mark.parametrize("split", list(SPLITS))
def test_random_scenarios_respect_splits(split):
    rng = np.random.default_rng(123)
    styles, seeds = set(), set()
    for _ in range(40):
        s = random_scenario(rng, split)
        styles.add(s.ground_style)
        seeds.add(s.seed)
        assert s.ground_style in SPLITS[split]["styles"]
        if split == "unseen-object":
            assert s.target_category in HELD_OUT_CATEGORIES or s.target_colour in HELD_OUT_COLOURS
        else:
            assert s.target_category not in HELD_OUT_CATEGORIES
            assert s.target_colour not in HELD_OUT_COLOURS
        if split == "unseen-map":
            assert s.seed >= 1_000_000
        else:
            assert s.seed < 1_000_000
        if split in ("wide", "broad"):
            assert s.target_colour in SPLITS[split]["colours"] and s.target_category in SPLITS[split]["categories"]
        else:
            assert parse_target(s.instruction) == (s.target_colour, s.target_category), s.instruction
    assert len(styles) >= 2 and len(seeds) == 40


def test_wide_training_worlds_use_many_words_and_none_held_out():
    colours, categories = set(), set()
    for i in range(30):
        w = random_scenario(i, "wide").world()
        colours |= {o.colour for o in w.objects}
        categories |= {o.category for o in w.objects}
    assert not colours & set(HELD_OUT_COLOURS) and not categories & set(HELD_OUT_CATEGORIES)
    assert len(colours) > 12 and len(categories) > 12


def test_broad_training_worlds_show_the_broad_categories_and_none_held_out():
    from sim.world import BROAD_CATEGORY_SIZES

    categories = set()
    for i in range(30):
        categories |= {o.category for o in random_scenario(i, "broad").world().objects}
    assert not categories & set(HELD_OUT_CATEGORIES)
    assert len(categories & set(BROAD_CATEGORY_SIZES)) > 40


def test_seen_worlds_show_no_held_out_attributes():
    for i in range(10):
        w = random_scenario(i, "seen").world()
        assert not {o.category for o in w.objects} & set(HELD_OUT_CATEGORIES)
        assert not {o.colour for o in w.objects} & set(HELD_OUT_COLOURS)


def test_random_scenario_is_deterministic():
    assert random_scenario(5, "seen") == random_scenario(5, "seen")
    assert random_scenario(5, "seen") != random_scenario(6, "seen")
    with pytest.raises(ScenarioError, match="unknown split"):
        random_scenario(0, "train")


def test_parse_target():
    assert parse_target("Land on the RED truck.") == ("red", "truck")
    assert parse_target("the yellow bus is somewhere north-east, land on it") == ("yellow", "bus")
    assert parse_target("find a silver bike") == ("silver", "bicycle")
    assert parse_target("land somewhere") == (None, None)
    assert parse_target("land on the caravan") == (None, None)  # no substring matches
