"""Colour baseline policy: detection on rendered images, search behaviour, one closed-loop mission."""

from __future__ import annotations

import contextlib
import io
import json
import math

import numpy as np
import pytest

from flightapp.lexicon.sizes import SIZES_M
from flightapp.policies.baseline.policy import (
    ColourBaselinePolicy,
    colour_masks,
    detect_down,
    detect_front,
    parse_compass,
)
from flightapp.policies.protocol import Observation
from mission.spec import DirectionPrior
from sim.camera import CameraRig, euler_to_quat
from sim.world import COLOURS, World, WorldObject, generate_world


def _world_with(*objects: WorldObject, style: str = "meadow") -> World:
    t = objects[0]
    return World(5, style, "truck", "red", t.north, t.east, any(o.is_target for o in objects), tuple(objects))


def _obs(rig: CameraRig, pos_ned, yaw: float, instruction: str = "land on the red truck",
         prior: DirectionPrior | None = None, step: int = 0) -> Observation:
    pos = np.asarray(pos_ned, dtype=float)
    front, down = rig.render(pos, euler_to_quat(0.0, 0.0, yaw))
    return Observation(step, float(step), front, down, instruction, prior, pos, np.zeros(3), yaw, float(-pos[2]))


@pytest.fixture(scope="module")
def truck_world() -> World:
    # A generated world: red truck target, red look-alikes of other categories, other-colour trucks.
    return generate_world(11, "urban", "truck", "red", 120.0, 0.7)


def test_detects_red_truck_below_with_metric_offset(truck_world: World) -> None:
    t = truck_world.target
    rig = CameraRig(truck_world)
    yaw = 0.4
    # Vehicle 3 m north and 2 m west of the truck, 25 m up: the truck is behind-right of it.
    pos = np.array([t.north + 3.0, t.east - 2.0, -25.0])
    _, down = rig.render(pos, euler_to_quat(0.0, 0.0, yaw))
    dets = [d for d in detect_down(down, "red", "truck", 25.0) if d.vote > 0]
    assert len(dets) == 1
    d = dets[0]
    assert abs(d.u - 111.5) < 25 and abs(d.v - 111.5) < 25  # near the image centre
    # Expected body-frame offset of the truck: rotate (-3 N, +2 E) into the heading frame.
    fwd = -3.0 * math.cos(yaw) + 2.0 * math.sin(yaw)
    right = 3.0 * math.sin(yaw) + 2.0 * math.cos(yaw)
    assert d.fwd_m == pytest.approx(fwd, abs=0.6)
    assert d.right_m == pytest.approx(right, abs=0.6)
    assert d.length_m == pytest.approx(t.length, rel=0.15)
    assert d.width_m == pytest.approx(t.width, rel=0.3)
    assert d.best_category == "truck"


def test_red_car_is_not_accepted_as_truck() -> None:
    car = WorldObject("car", "red", 100.0, 0.0, 0.3, 4.5, 1.8, 1.5, False)
    rig = CameraRig(_world_with(car))
    for alt in (25.0, 14.0):
        _, down = rig.render(np.array([100.0, 1.0, -alt]), euler_to_quat(0.0, 0.0, 0.0))
        dets = detect_down(down, "red", "truck", alt)
        assert dets, "the red blob itself is seen"
        assert all(d.vote < 0 for d in dets)
        # what fits best is some car-sized kind of the size lexicon (a taxi fits as well as a car)
        best = SIZES_M[dets[0].best_category]
        assert abs(math.log(best[0] / 4.5)) + abs(math.log(best[1] / 1.8)) < 0.15
        # ... while for "red car" the very same blob is accepted.
        assert any(d.vote > 0 for d in detect_down(down, "red", "car", alt))


def test_blue_truck_is_rejected_for_red_truck() -> None:
    blue = WorldObject("truck", "blue", 100.0, 0.0, 1.0, 8.5, 2.5, 3.4, False)
    rig = CameraRig(_world_with(blue))
    front, down = rig.render(np.array([100.0, 0.0, -25.0]), euler_to_quat(0.0, 0.0, 0.0))
    assert detect_down(down, "red", "truck", 25.0) == []
    assert not colour_masks(down, "red", sides=True).any()
    assert any(d.vote > 0 for d in detect_down(down, "blue", "truck", 25.0))


def test_front_view_bearing_and_range() -> None:
    truck = WorldObject("truck", "red", 80.0, 20.0, 0.0, 8.5, 2.5, 3.4, True)
    rig = CameraRig(_world_with(truck))
    front, _ = rig.render(np.array([0.0, 0.0, -25.0]), euler_to_quat(0.0, 0.0, 0.0))
    dets = detect_front(front, "red", "truck", 25.0)
    assert len(dets) == 1
    d = dets[0]
    assert math.degrees(math.atan2(d.right_m, d.fwd_m)) == pytest.approx(math.degrees(math.atan2(20, 80)), abs=3)
    assert d.range_m == pytest.approx(math.hypot(80, 20), rel=0.15)


def test_policy_centres_and_stops_over_confirmed_target(truck_world: World) -> None:
    t = truck_world.target
    rig = CameraRig(truck_world)
    policy = ColourBaselinePolicy()
    policy.reset("land on the red truck")
    res = [policy.predict(_obs(rig, [t.north + 1.0, t.east + 0.5, -12.0], 0.0, step=k)) for k in range(3)]
    assert all(r.grounded for r in res)
    assert res[-1].stop_prob > 0.5
    assert res[-1].info["goal_status"] == "accepted"
    assert res[-1].heatmap is not None and res[-1].heatmap.shape == (16, 8)
    # Far from the target (but seeing it below at 25 m) it approaches and does not stop yet.
    policy.reset("land on the red truck")
    r = policy.predict(_obs(rig, [t.north + 9.0, t.east, -25.0], 0.0))
    assert r.stop_prob < 0.5 and r.info["mode"] in ("inspect", "approach")
    assert r.waypoint.dyaw != 0.0 or r.waypoint.dx < 0  # turns back toward it (it is behind)


def test_no_stop_over_red_car() -> None:
    car = WorldObject("car", "red", 100.0, 0.0, 0.3, 4.5, 1.8, 1.5, False)
    rig = CameraRig(_world_with(car))
    policy = ColourBaselinePolicy()
    policy.reset("land on the red truck")
    for k in range(6):
        r = policy.predict(_obs(rig, [100.0, 0.5, -14.0], 0.0, step=k))
        assert r.stop_prob < 0.5
    assert r.info["n_rejected"] >= 1


@pytest.mark.parametrize("eta_deg", [90.0, -90.0, 20.0])
def test_search_follows_prior(eta_deg: float) -> None:
    empty = World(3, "meadow", "truck", "red", 200.0, 0.0, False, ())
    rig = CameraRig(empty)
    policy = ColourBaselinePolicy()
    policy.reset("land on the red truck")
    prior = DirectionPrior(math.radians(eta_deg), "x", 200.0, False)
    r = policy.predict(_obs(rig, [0.0, 0.0, -25.0], 0.0, prior=prior))
    assert not r.grounded and r.stop_prob == 0.0
    assert math.copysign(1.0, r.waypoint.dyaw) == math.copysign(1.0, eta_deg)
    assert abs(r.waypoint.dyaw) == pytest.approx(min(abs(math.radians(eta_deg)), math.radians(45)), abs=1e-6)
    assert r.info["mode"].startswith("search")


def test_compass_word_in_instruction() -> None:
    assert parse_compass("fly north-east and land on the red truck") == pytest.approx(math.radians(45))
    assert parse_compass("look south west of here for the van") == pytest.approx(math.radians(-135))
    assert parse_compass("land on the red truck") is None
    empty = World(3, "meadow", "truck", "red", 200.0, 0.0, False, ())
    rig = CameraRig(empty)
    policy = ColourBaselinePolicy()
    instruction = "fly east and land on the red truck"
    policy.reset(instruction)
    r = policy.predict(_obs(rig, [0.0, 0.0, -25.0], 0.0, instruction=instruction))
    assert r.waypoint.dyaw > 0.0  # east is to the right of a north heading
    policy.reset(instruction)
    assert policy._s.candidates == [] and policy._s.plan == []


def test_closed_loop_default_scenario_lands_on_red_truck(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from flightapp.cli.mission import main

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["land on the red truck", "--lockstep", "--policy", "baseline",
                   "--log-dir", str(tmp_path), "--json"])
    out = json.loads(buf.getvalue().strip().splitlines()[-1])
    assert rc == 0 and out["success"], out
    assert out["distance_to_target_m"] <= 20.0
    assert out["policy_stopped"]


def test_degenerate_blobs_do_not_crash() -> None:
    img = np.full((224, 224, 3), 128, np.uint8)
    img[50, 40:60] = COLOURS["red"]  # a one-pixel-wide line
    img[100, 100] = COLOURS["red"]
    img[0:3, 0:3] = COLOURS["red"]  # in the corner, on the border
    for det in detect_down(img, "red", "truck", 25.0):
        assert math.isfinite(det.fwd_m) and det.vote <= 0
    detect_front(img, "red", "truck", 25.0)
