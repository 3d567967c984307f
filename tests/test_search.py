"""The search pattern that stands in for a rough target when the operator gave none (pure logic)."""

from __future__ import annotations

import math

import pytest

from mission.search import (
    POINT_REACHED_M,
    SEARCH_LANE_M,
    SearchPlan,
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
        assert abs((off + math.pi) % (2 * math.pi) - math.pi) < math.radians(25.0)
        assert 50.0 <= math.hypot(n, e) <= 420.0


def test_plan_advances_only_when_a_point_is_reached() -> None:
    plan = SearchPlan.start(0.0, 0.0, 0.0)
    first = plan.prior_target(0.0, 0.0)
    assert (first.north_m, first.east_m) == pytest.approx((SEARCH_LANE_M, 0.0))
    assert plan.prior_target(SEARCH_LANE_M - POINT_REACHED_M - 1.0, 0.0).north_m == first.north_m
    nxt = plan.prior_target(SEARCH_LANE_M - 1.0, 0.0)
    assert (nxt.north_m, nxt.east_m) == pytest.approx((SEARCH_LANE_M, SEARCH_LANE_M))
    assert plan.visited == 1 and nxt.radius_m is not None


def test_plan_restarts_around_the_vehicle_when_exhausted() -> None:
    plan = SearchPlan([(10.0, 0.0)])
    target = plan.prior_target(10.0, 0.0)
    assert plan.visited == 1
    assert (target.north_m, target.east_m) == pytest.approx((10.0 + SEARCH_LANE_M, 0.0))


def test_bearing_gives_a_sector_sweep() -> None:
    plan = SearchPlan.start(0.0, 0.0, 0.0, bearing_rad=math.radians(-90.0))
    t = plan.prior_target(0.0, 0.0)
    assert t.east_m < -50.0 and abs(t.north_m) < 1.0


def test_parse_compass() -> None:
    assert parse_compass("fly north-east and land on the red truck") == pytest.approx(math.radians(45))
    assert parse_compass("look south west of here for the van") == pytest.approx(math.radians(-135))
    assert parse_compass("land on the red truck") is None
