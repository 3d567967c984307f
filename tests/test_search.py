"""The search pattern that stands in for a rough target when the operator gave none (pure logic)."""

from __future__ import annotations

import math

import pytest

from mission.angles import wrap_pi_half_open
from mission.search import (
    POINT_REACHED_M,
    POINT_SPACING_M,
    SQUARE_LANE_M,
    SearchPlan,
    densify,
    expanding_square,
    parse_compass,
    sector_sweep,
)


def test_expanding_square_legs_grow_and_turn_right() -> None:
    pts = expanding_square((0.0, 0.0), 10.0, 6)
    flat = [x for p in pts for x in p]
    assert flat == pytest.approx([10, 0, 10, 10, -10, 10, -10, -10, 20, -10, 20, 20], abs=1e-9)


def test_expanding_square_first_leg_along_heading() -> None:
    first = expanding_square((5.0, 5.0), 10.0, 2, first_bearing_rad=math.pi / 2)  # facing east
    assert first[0] == pytest.approx((5.0, 15.0), abs=1e-9)
    assert first[1] == pytest.approx((-5.0, 15.0), abs=1e-9)  # then right: south


def test_sector_sweep_stays_within_its_sector() -> None:
    bearing = math.radians(135.0)
    for n, e in sector_sweep((0.0, 0.0), bearing):
        off = math.atan2(e, n) - bearing
        assert abs(wrap_pi_half_open(off)) < math.radians(25.0)
        assert 50.0 <= math.hypot(n, e) <= 420.0


def test_densify_puts_points_along_each_leg() -> None:
    pts = densify((0.0, 0.0), [(100.0, 0.0), (100.0, 30.0)], 40.0)
    flat = [x for p in pts for x in p]
    assert flat == pytest.approx([100 / 3, 0, 200 / 3, 0, 100, 0, 100, 30], abs=1e-9)


def test_plan_advances_only_when_a_point_is_reached() -> None:
    plan = SearchPlan.start(0.0, 0.0, 0.0)
    first = plan.prior_target(0.0, 0.0)
    # The first leg (one lane north) is cut into points at most POINT_SPACING_M apart.
    assert first.east_m == pytest.approx(0.0) and 0.0 < first.north_m <= POINT_SPACING_M
    assert plan.prior_target(first.north_m - POINT_REACHED_M - 1.0, 0.0).north_m == first.north_m
    nxt = plan.prior_target(first.north_m - 1.0, 0.0)
    assert plan.visited == 1 and nxt.north_m > first.north_m and nxt.radius_m is not None
    corners = 0
    n, e = 0.0, 0.0
    while plan.visited < 20:  # walk the pattern: it turns right at one lane, then at two lanes east
        t = plan.prior_target(n, e)
        n, e = t.north_m, t.east_m
        corners += abs(n - SQUARE_LANE_M) < 1e-6 and abs(e - SQUARE_LANE_M) < 1e-6
    assert corners == 1


def test_plan_restarts_around_the_vehicle_when_exhausted() -> None:
    plan = SearchPlan([(10.0, 0.0)])
    target = plan.prior_target(10.0, 0.0)
    assert plan.visited == 1
    assert target.east_m == pytest.approx(0.0) and 10.0 < target.north_m <= 10.0 + SQUARE_LANE_M


def test_bearing_gives_a_sector_sweep() -> None:
    plan = SearchPlan.start(0.0, 0.0, 0.0, bearing_rad=math.radians(-90.0))
    t = plan.prior_target(0.0, 0.0)
    assert t.east_m < -20.0 and abs(t.north_m) < 1.0


def test_parse_compass() -> None:
    assert parse_compass("fly north-east and land on the red truck") == pytest.approx(math.radians(45))
    assert parse_compass("look south west of here for the van") == pytest.approx(math.radians(-135))
    assert parse_compass("land on the red truck") is None
