"""Mission spec: instruction validation, TOML round trip and errors, direction prior."""

from __future__ import annotations

import math

import pytest
from hypothesis import given
from hypothesis import strategies as st

from mission.angles import wrap_pi, wrap_pi_half_open
from mission.envelope import EnvelopeLimits
from mission.spec import (
    MissionSpec,
    MissionSpecError,
    RoughTarget,
    Thresholds,
    Timeouts,
    direction_prior,
    sector_label,
    validate_instruction,
)
from mission.state_machine import AbortAction


@pytest.mark.parametrize(
    "text",
    [
        "land on the red truck",
        "Land on the RED",
        "  find the helipad  ",
        "land near the blue tent by the river",
        "Lande auf dem Dach",
    ],
)
def test_instructions_that_name_a_target(text):
    assert validate_instruction(text) == " ".join(text.split())


@pytest.mark.parametrize(
    "text", ["", "   \n\t", "land", "land on the", "go", "Land on it!", "fly to the target", "land 42"]
)
def test_instructions_without_a_target_are_rejected(text):
    with pytest.raises(MissionSpecError) as exc:
        MissionSpec(text)
    assert "\n" not in str(exc.value)


def test_defaults_and_state_machine_config():
    spec = MissionSpec("land on the red truck")
    assert spec.timeouts.policy_deadline_s == 0.8 and spec.timeouts.policy_yield_s == 5.0
    assert spec.timeouts.max_steps == 200 and spec.timeouts.max_duration_s == 600.0
    assert spec.thresholds.stop_threshold == 0.5
    cfg = spec.state_machine_config()
    assert cfg.policy_yield_s == 5.0 and cfg.max_steps == 200 and cfg.abort_action is AbortAction.RTL
    assert cfg.takeoff_altitude_m == spec.takeoff_altitude_m


def test_toml_round_trip(tmp_path):
    spec = MissionSpec(
        "land on the red truck",
        rough_target=RoughTarget(north_m=120.0, east_m=-40.0, radius_m=30.0),
        takeoff_altitude_m=15.0,
        abort_action=AbortAction.LAND,
        envelope=EnvelopeLimits(max_horizontal_speed_m_s=3.0, geofence_radius_m=300.0),
        timeouts=Timeouts(max_steps=120, policy_deadline_s=0.5),
        thresholds=Thresholds(stop_threshold=0.7, grounding_steps_to_reach=3),
    )
    path = tmp_path / "mission.toml"
    spec.save(path)
    assert MissionSpec.load(path) == spec
    bearing = MissionSpec("land on the barn", rough_target=RoughTarget(bearing_deg=45.0))
    assert MissionSpec.from_toml(bearing.to_toml()) == bearing


def test_minimal_toml_uses_defaults_and_accepts_ints():
    spec = MissionSpec.from_toml(
        'instruction = "land on the helipad"\ntakeoff_altitude_m = 12\n[timeouts]\nmax_duration_s = 300\n'
    )
    assert spec.takeoff_altitude_m == 12.0 and isinstance(spec.takeoff_altitude_m, float)
    assert spec.timeouts.max_duration_s == 300.0 and spec.timeouts.max_steps == 200


@pytest.mark.parametrize(
    "toml, match",
    [
        ('instruction = "land on the truck"\nspeed = 3\n', "unknown key.*speed"),
        (
            'instruction = "land on the truck"\n[timeouts]\nmax_step = 3\n',
            r"\[timeouts\] unknown key.*max_step",
        ),
        (
            'instruction = "land on the truck"\n[timeouts]\nmax_steps = 2.5\n',
            "timeouts.max_steps must be an integer",
        ),
        (
            'instruction = "land on the truck"\n[thresholds]\nstop_threshold = "high"\n',
            "stop_threshold must be a number",
        ),
        (
            'instruction = "land on the truck"\n[thresholds]\nstop_threshold = true\n',
            "stop_threshold must be a number",
        ),
        ('instruction = "land on the truck"\n[envelope]\nfoo = 1\n', r"\[envelope\] unknown key.*foo"),
        (
            'instruction = "land on the truck"\nabort_action = "crash"\n',
            "abort_action must be one of rtl, land",
        ),
        ('instruction = "land on the truck"\nrough_target = 3\n', r"\[rough_target\] must be a table"),
        ('instruction = "land on the truck"\n[rough_target]\nnorth_m = 3\n', "both north_m and east_m"),
        (
            'instruction = "land on the truck"\n[rough_target]\nradius_m = 3\nbearing_deg = 10\n',
            "radius_m needs a position",
        ),
        (
            'instruction = "land on the truck"\n[thresholds]\nstop_threshold = 1.5\n',
            r"stop_threshold must be in \[0, 1\)",
        ),
        ('instruction = "land on the truck"\ntakeoff_altitude_m = 80\n', "within the envelope"),
        ("instruction = 3\n", "instruction must be a str"),
        ("takeoff_altitude_m = 10\n", "missing key: instruction"),
        ('instruction = "land"\n', "names no target"),
        ("instruction = ", "invalid TOML"),
    ],
)
def test_bad_toml_gives_one_line_errors(toml, match):
    with pytest.raises(MissionSpecError, match=match) as exc:
        MissionSpec.from_toml(toml)
    assert "\n" not in str(exc.value)


def test_load_names_the_file(tmp_path):
    p = tmp_path / "bad.toml"
    p.write_text('instruction = "go"\n')
    with pytest.raises(MissionSpecError, match="bad.toml: instruction 'go' names no target"):
        MissionSpec.load(p)
    with pytest.raises(MissionSpecError, match="cannot read"):
        MissionSpec.load(tmp_path / "missing.toml")


# -- direction prior ---------------------------------------------------------------------------------


def test_no_prior_without_rough_target():
    assert direction_prior(0.0, 0.0, 0.0, None) is None
    assert direction_prior(math.nan, 0.0, 0.0, RoughTarget(bearing_deg=0.0)) is None


@pytest.mark.parametrize(
    "north, east, yaw_deg, label, eta_deg",
    [
        (100, 0, 0, "front", 0),
        (100, 100, 0, "front-right", 45),
        (0, 100, 0, "right", 90),
        (-100, 0, 0, "behind", 180),
        (0, -100, 0, "left", -90),
        (100, -100, 0, "front-left", -45),
        (-100, -100, 0, "behind-left", -135),
        (0, 100, 90, "front", 0),  # heading east, target east
        (100, 0, 90, "left", -90),  # heading east, target north
        (100, 0, -170, "behind", 170),  # wrap: bearing 0 - yaw -170 = 170
    ],
)
def test_direction_prior_sectors(north, east, yaw_deg, label, eta_deg):
    p = direction_prior(0.0, 0.0, math.radians(yaw_deg), RoughTarget(north_m=north, east_m=east))
    assert p is not None and p.label == label
    assert math.degrees(p.eta_rad) == pytest.approx(eta_deg)
    assert p.distance_m == pytest.approx(math.hypot(north, east)) and p.inside_radius is None


def test_direction_prior_relative_to_vehicle_and_radius():
    target = RoughTarget(north_m=50.0, east_m=50.0, radius_m=20.0)
    far = direction_prior(10.0, 50.0, 0.0, target)
    assert far.label == "front" and far.distance_m == pytest.approx(40.0) and far.inside_radius is False
    near = direction_prior(50.0, 35.0, math.pi / 2, target)
    assert near.label == "front" and near.inside_radius is True
    here = direction_prior(50.0, 50.0, 1.0, target)
    assert here.label == "here" and here.distance_m == 0.0


def test_bearing_only_prior():
    p = direction_prior(500.0, -20.0, math.radians(90), RoughTarget(bearing_deg=0.0))
    assert p.label == "left" and p.distance_m is None and math.degrees(p.eta_rad) == pytest.approx(-90)


@given(st.floats(-1e4, 1e4))
def test_wrap_pi_range_and_equivalence(a):
    w = wrap_pi(a)
    assert -math.pi <= w <= math.pi
    h = wrap_pi_half_open(a)
    assert -math.pi <= h < math.pi
    assert math.isclose(h, w, abs_tol=1e-9) or math.isclose(abs(h - w), math.tau)  # the same angle
    assert math.isclose(math.cos(w), math.cos(a), abs_tol=1e-9) and math.isclose(
        math.sin(w), math.sin(a), abs_tol=1e-9
    )
    assert sector_label(a) in {
        "front",
        "front-right",
        "right",
        "behind-right",
        "behind",
        "behind-left",
        "left",
        "front-left",
    }
