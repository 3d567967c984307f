"""Oracle expert: waypoints, stop flag and kinematic rollouts."""

import math
import time

import numpy as np
import pytest

from mission.action import DEFAULT_ACTION_SPEC, ActionSpec, Waypoint
from sim.expert import (
    CRUISE_ALT_M,
    FINAL_ALT_M,
    STOP_RADIUS_M,
    Expert,
    expert_path,
    expert_rollout,
    gt_path_length,
    integrate_waypoint,
)
from sim.scenario import SCENARIO_DIR, default_scenario, load_scenario, random_scenario


def test_integrate_waypoint_straight_and_arc():
    p, yaw = integrate_waypoint(np.array([0.0, 0.0, -25.0]), math.pi / 2, Waypoint(5.0, 1.0, 0.0))
    np.testing.assert_allclose(p, [0.0, 5.0, -24.0], atol=1e-12)
    assert yaw == pytest.approx(math.pi / 2)
    # A quarter circle of arc length pi/2 * r ends r ahead and r to the right.
    r = 4.0
    p, yaw = integrate_waypoint(np.zeros(3), 0.0, Waypoint(math.pi / 2 * r, 0.0, math.pi / 2))
    np.testing.assert_allclose(p, [r, r, 0.0], atol=1e-12)
    assert yaw == pytest.approx(math.pi / 2)


def test_expert_turns_toward_target_behind_without_moving():
    ex = Expert((-100.0, 0.0))
    s = ex.step(np.array([0.0, 0.0, -CRUISE_ALT_M]), 0.0)
    assert not s.stop
    assert abs(s.waypoint.dyaw) == pytest.approx(DEFAULT_ACTION_SPEC.dyaw_max)
    assert s.waypoint.dx == 0.0


def test_expert_cruises_at_full_speed_far_away_and_climbs_when_low():
    ex = Expert((0.0, 300.0))
    s = ex.step(np.array([0.0, 0.0, -CRUISE_ALT_M]), math.pi / 2)
    assert s.waypoint == Waypoint(DEFAULT_ACTION_SPEC.dx_max, 0.0, 0.0)
    low = ex.step(np.array([0.0, 0.0, -2.0]), math.pi / 2)
    assert low.waypoint.dz == DEFAULT_ACTION_SPEC.dz_min  # climb as fast as allowed
    assert low.waypoint.dx <= 1.0  # creep until clear of clutter


def test_expert_waypoints_respect_a_tight_spec():
    spec = ActionSpec(dx_max=2.0, dz_min=-0.5, dz_max=0.5, dyaw_max=math.radians(10.0))
    ex = Expert((80.0, -60.0), spec)
    pos, yaw = np.array([0.0, 0.0, 0.0]), 0.0
    for _ in range(30):
        s = ex.step(pos, yaw)
        w = s.waypoint
        assert spec.dx_min <= w.dx <= spec.dx_max and spec.dz_min <= w.dz <= spec.dz_max
        assert abs(w.dyaw) <= spec.dyaw_max + 1e-12
        pos, yaw = integrate_waypoint(pos, yaw, w)


def test_stop_only_within_stop_radius():
    ex = Expert((50.0, 50.0))
    assert ex.step(np.array([50.0, 47.5, -10.0]), 0.0).stop
    assert not ex.step(np.array([50.0, 46.0, -10.0]), 0.0).stop


def test_default_scenario_rollout_reaches_and_stops():
    s = default_scenario()
    roll = expert_rollout(s)
    last = roll[-1]
    tn, te = s.target_ne
    assert last.step.stop
    assert math.hypot(last.position_ned[0] - tn, last.position_ned[1] - te) <= STOP_RADIUS_M
    assert -last.position_ned[2] == pytest.approx(FINAL_ALT_M, abs=0.5)  # descended before stopping
    assert not any(r.step.stop for r in roll[:-1])
    assert all(-r.position_ned[2] <= CRUISE_ALT_M + 1e-9 for r in roll)


@pytest.mark.parametrize("split", ["seen", "unseen-object", "unseen-map"])
def test_random_rollouts_reach_target(split):
    t0 = time.perf_counter()
    for i in range(25):
        s = random_scenario(1000 + i, split)
        path = expert_path(s)
        tn, te = s.target_ne
        straight = math.hypot(tn - s.start.north_m, te - s.start.east_m)
        end = path[-1]
        assert math.hypot(end[0] - tn, end[1] - te) <= STOP_RADIUS_M
        length = gt_path_length(s)
        # Never shorter than the straight line (minus the stop radius), and not much longer.
        assert straight - STOP_RADIUS_M <= length <= 1.1 * straight + 20.0
        assert len(path) < s.max_steps
    assert time.perf_counter() - t0 < 5.0


def test_rollout_is_deterministic_and_start_alt_matters():
    s = random_scenario(77, "seen")
    a, b = expert_path(s), expert_path(s)
    assert len(a) == len(b) and all(np.array_equal(p, q) for p, q in zip(a, b))
    assert gt_path_length(s, start_alt_m=0.0) > gt_path_length(s) + 5.0  # the climb counts


def test_absent_target_has_no_demonstration():
    s = load_scenario(SCENARIO_DIR / "absent_target.json")
    assert gt_path_length(s) == 0.0
    step = Expert.for_scenario(s).step(np.array([0.0, 0.0, -25.0]), 0.0)
    assert not step.stop and step.waypoint == Waypoint(0.0, 0.0, 0.0)
