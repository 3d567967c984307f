"""Flight envelope: worked examples per rule, then properties over any setpoint and context."""

from __future__ import annotations

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.action import Waypoint
from mission.envelope import (
    EnvelopeConfigError,
    EnvelopeContext,
    EnvelopeLimits,
    EnvelopeStatus,
    Setpoint,
    check,
    load_limits,
)

LIM = EnvelopeLimits()
TOL = 1e-6


def ctx(
    n: float = 0.0,
    e: float = 0.0,
    alt: float = 20.0,
    yaw: float = 0.0,
    aloft: float = 10.0,
    battery: float | None = 0.9,
    low_ok: bool = False,
) -> EnvelopeContext:
    return EnvelopeContext((n, e, -alt), (0.0, 0.0, 0.0), yaw, alt, aloft, battery, low_ok)


def to_ned(sp: Setpoint, yaw: float) -> tuple[float, float]:
    c, s = math.cos(yaw), math.sin(yaw)
    return sp.forward_m_s * c - sp.right_m_s * s, sp.forward_m_s * s + sp.right_m_s * c


def test_within_limits_passes_unchanged():
    sp = Setpoint(3.0, -1.0, 0.5, math.radians(20))
    v = check(sp, ctx(), LIM)
    assert v.status is EnvelopeStatus.OK and v.setpoint_sent == sp and v.reasons == ()


def test_horizontal_speed_clipped_keeping_direction():
    v = check(Setpoint(8.0, 6.0, 0.0, 0.0), ctx(), LIM)  # 10 m/s at atan2(6, 8)
    assert v.status is EnvelopeStatus.CLIPPED
    assert v.setpoint_sent.forward_m_s == pytest.approx(4.0)
    assert v.setpoint_sent.right_m_s == pytest.approx(3.0)
    assert "horizontal speed" in v.reasons[0]


def test_vertical_and_yaw_rate_limits():
    up = check(Setpoint(0, 0, -10.0, 0), ctx(), LIM).setpoint_sent
    down = check(Setpoint(0, 0, 10.0, 0), ctx(), LIM).setpoint_sent
    yaw = check(Setpoint(0, 0, 0, -math.radians(90)), ctx(), LIM).setpoint_sent
    assert up.down_m_s == pytest.approx(-2.0)
    assert down.down_m_s == pytest.approx(1.5)
    assert yaw.yaw_rate_rad_s == pytest.approx(-math.radians(45))


def test_huge_values_are_clipped_not_rejected():
    v = check(Setpoint(1e300, -1e300, 1e300, 1e300), ctx(), LIM)
    assert v.status is EnvelopeStatus.CLIPPED
    assert math.hypot(v.setpoint_sent.forward_m_s, v.setpoint_sent.right_m_s) <= 5.0 + TOL


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_non_finite_setpoint_is_hard_and_hovers(bad):
    v = check(Setpoint(1.0, 0.0, bad, 0.0), ctx(), LIM)
    assert v.status is EnvelopeStatus.HARD_VIOLATION and v.hard
    assert v.setpoint_sent == Setpoint.hover()
    assert v.reasons == ("non-finite setpoint",)


def test_floor_blocks_descent_unless_waived():
    at_floor = check(Setpoint(0, 0, 1.0, 0), ctx(alt=5.0), LIM)
    assert at_floor.setpoint_sent.down_m_s == 0.0 and "floor" in at_floor.reasons[0]
    above = check(Setpoint(0, 0, 1.5, 0), ctx(alt=5.5), LIM)  # 0.5 m left over a 1 s lookahead
    assert above.setpoint_sent.down_m_s == pytest.approx(0.5)
    climb = check(Setpoint(0, 0, -1.0, 0), ctx(alt=2.0), LIM)
    assert climb.status is EnvelopeStatus.OK  # climbing back up is always fine
    waived = check(Setpoint(0, 0, 1.0, 0), ctx(alt=2.0, low_ok=True), LIM)
    assert waived.status is EnvelopeStatus.OK and waived.setpoint_sent.down_m_s == 1.0


def test_ceiling_soft_then_hard():
    near = check(Setpoint(0, 0, -2.0, 0), ctx(alt=59.0), LIM)
    assert near.setpoint_sent.down_m_s == pytest.approx(-1.0) and "ceiling" in near.reasons[0]
    over = check(Setpoint(0, 0, -2.0, 0), ctx(alt=62.0), LIM)
    assert over.status is EnvelopeStatus.CLIPPED and over.setpoint_sent.down_m_s == 0.0
    hard = check(Setpoint(0, 0, 1.0, 0), ctx(alt=65.5), LIM)
    assert hard.status is EnvelopeStatus.HARD_VIOLATION and "ceiling" in hard.reasons[0]


def test_geofence_removes_outward_component_in_ned():
    # 600 m north of home (on the fence), heading east; commanded forward (east) + left (north).
    v = check(Setpoint(3.0, -4.0, 0.0, 0.0), ctx(n=600.0, yaw=math.pi / 2), LIM)
    vn, ve = to_ned(v.setpoint_sent, math.pi / 2)
    assert vn == pytest.approx(0.0, abs=TOL)  # outward (north) removed
    assert ve == pytest.approx(3.0)  # tangential kept
    assert "geofence" in v.reasons[0]
    inward = check(Setpoint(-3.0, 0.0, 0.0, 0.0), ctx(n=600.0, yaw=0.0), LIM)
    assert inward.status is EnvelopeStatus.OK
    near = check(Setpoint(5.0, 0.0, 0.0, 0.0), ctx(n=598.0), LIM)
    assert near.setpoint_sent.forward_m_s == pytest.approx(2.0)


def test_outside_fence_plus_margin_is_hard():
    v = check(Setpoint(-1.0, 0.0, 0.0, 0.0), ctx(e=-621.0), LIM)
    assert v.status is EnvelopeStatus.HARD_VIOLATION and "geofence" in v.reasons[0]
    assert check(Setpoint(-1.0, 0, 0, 0), ctx(n=619.0), LIM).status is not EnvelopeStatus.HARD_VIOLATION


@pytest.mark.parametrize(
    "context, word",
    [
        (ctx(battery=0.19), "battery"),
        (ctx(battery=math.nan), "battery"),
        (ctx(aloft=901.0), "time aloft"),
        (ctx(n=math.nan), "non-finite vehicle state"),
        (ctx(yaw=math.inf), "non-finite vehicle state"),
    ],
)
def test_hard_context_rules(context, word):
    v = check(Setpoint(1.0, 0.0, 0.0, 0.0), context, LIM)
    assert v.status is EnvelopeStatus.HARD_VIOLATION
    assert v.setpoint_sent == Setpoint.hover()
    assert any(word in r for r in v.reasons)


def test_unknown_battery_is_not_a_violation():
    assert check(Setpoint(1.0, 0, 0, 0), ctx(battery=None), LIM).status is EnvelopeStatus.OK


def test_setpoint_from_waypoint():
    sp = Setpoint.from_waypoint(Waypoint(dx=4.0, dz=-1.0, dyaw=0.2))
    assert sp == Setpoint(4.0, 0.0, -1.0, 0.2)


def test_limits_toml(tmp_path):
    p = tmp_path / "m.toml"
    p.write_text("[envelope]\nmax_horizontal_speed_m_s = 3\ngeofence_radius_m = 250.5\n")
    lim = load_limits(p)
    assert lim.max_horizontal_speed_m_s == 3.0 and lim.geofence_radius_m == 250.5
    assert lim.ceiling_m == 60.0
    p.write_text("[envelope]\nmax_speed = 3\n")
    with pytest.raises(EnvelopeConfigError, match="unknown key.*max_speed"):
        load_limits(p)
    p.write_text('[envelope]\nceiling_m = "high"\n')
    with pytest.raises(EnvelopeConfigError, match="ceiling_m must be a number"):
        load_limits(p)
    p.write_text("[envelope]\nceiling_m = true\n")
    with pytest.raises(EnvelopeConfigError, match="ceiling_m must be a number"):
        load_limits(p)
    p.write_text("[envelope]\naltitude_floor_m = 70\n")
    with pytest.raises(EnvelopeConfigError, match="below ceiling"):
        load_limits(p)
    p.write_text("")
    assert load_limits(p) == EnvelopeLimits()
    assert EnvelopeLimits.from_table(LIM.to_table()) == LIM


# -- properties ------------------------------------------------------------------------------------

any_float = st.floats(allow_nan=True, allow_infinity=True)
speeds = st.one_of(st.floats(-20, 20), any_float)
setpoints = st.builds(Setpoint, speeds, speeds, speeds, speeds)
limits = st.builds(
    EnvelopeLimits,
    max_horizontal_speed_m_s=st.floats(0.5, 15),
    max_climb_speed_m_s=st.floats(0.5, 5),
    max_descent_speed_m_s=st.floats(0.5, 5),
    max_yaw_rate_deg_s=st.floats(5, 180),
    altitude_floor_m=st.floats(0, 20),
    ceiling_m=st.floats(25, 150),
    geofence_radius_m=st.floats(50, 1000),
    lookahead_s=st.floats(0.2, 3),
)
contexts = st.builds(
    EnvelopeContext,
    position_ned_m=st.tuples(st.floats(-1200, 1200), st.floats(-1200, 1200), st.floats(-200, 10)),
    velocity_ned_m_s=st.tuples(st.floats(-10, 10), st.floats(-10, 10), st.floats(-10, 10)),
    yaw_rad=st.floats(-10, 10),
    altitude_m=st.floats(-5, 200),
    time_aloft_s=st.floats(0, 1200),
    battery_fraction=st.one_of(st.none(), st.floats(0, 1)),
    phase_allows_low_altitude=st.booleans(),
)


@settings(max_examples=400, deadline=None)
@given(setpoints, contexts, limits)
def test_sent_setpoint_always_within_limits(sp, c, lim):
    v = check(sp, c, lim)
    out = v.setpoint_sent
    vals = (out.forward_m_s, out.right_m_s, out.down_m_s, out.yaw_rate_rad_s)
    assert all(math.isfinite(x) for x in vals)
    assert math.hypot(out.forward_m_s, out.right_m_s) <= lim.max_horizontal_speed_m_s + TOL
    assert -lim.max_climb_speed_m_s - TOL <= out.down_m_s <= lim.max_descent_speed_m_s + TOL
    assert abs(out.yaw_rate_rad_s) <= lim.max_yaw_rate_rad_s + TOL
    if v.status is EnvelopeStatus.HARD_VIOLATION:
        assert out == Setpoint.hover() and v.reasons
        return
    if v.status is EnvelopeStatus.OK:
        assert out == sp and not v.reasons
    else:
        assert v.reasons
    # Floor: never descend through it, and never descend at all once at or below it.
    if not c.phase_allows_low_altitude:
        if c.altitude_m <= lim.altitude_floor_m:
            assert out.down_m_s <= TOL
        else:
            assert c.altitude_m - out.down_m_s * lim.lookahead_s >= lim.altitude_floor_m - TOL
    # Ceiling: never climb through it.
    if c.altitude_m >= lim.ceiling_m:
        assert out.down_m_s >= -TOL
    # Geofence: never outward once on or past the fence, never across it within the lookahead.
    n, e = c.position_ned_m[0], c.position_ned_m[1]
    dist = math.hypot(n, e)
    if dist > 0:
        vn, ve = to_ned(out, c.yaw_rad)
        outward = (vn * n + ve * e) / dist
        if dist >= lim.geofence_radius_m:
            assert outward <= TOL
        else:
            assert dist + outward * lim.lookahead_s <= lim.geofence_radius_m + TOL


@settings(max_examples=200, deadline=None)
@given(
    st.tuples(any_float, any_float, any_float, any_float).filter(lambda t: not all(map(math.isfinite, t))),
    contexts,
)
def test_any_non_finite_component_is_hard(vals, c):
    v = check(Setpoint(*vals), c, LIM)
    assert v.status is EnvelopeStatus.HARD_VIOLATION and v.setpoint_sent == Setpoint.hover()


def test_a_jumping_position_estimate_is_a_hard_violation() -> None:
    from dataclasses import replace as _replace

    from mission.envelope import EnvelopeContext, EnvelopeLimits, Setpoint, check

    ctx = EnvelopeContext((10.0, 0.0, -20.0), (0.0, 0.0, 0.0), 0.0, 20.0, 30.0, 0.9)
    limits = EnvelopeLimits()
    assert not check(Setpoint(2.0, 0.0, 0.0, 0.0), _replace(ctx, position_innovation_m=1.0), limits).hard
    v = check(Setpoint(2.0, 0.0, 0.0, 0.0), _replace(ctx, position_innovation_m=25.0), limits)
    assert v.hard and v.setpoint_sent == Setpoint.hover() and "jumped 25.0 m" in v.reasons[0]
    assert check(Setpoint(2.0, 0.0, 0.0, 0.0), _replace(ctx, position_innovation_m=float("nan")), limits).hard


def test_falling_faster_than_any_command_is_a_loss_of_control() -> None:
    from mission.envelope import EnvelopeContext, EnvelopeLimits, Setpoint, check

    limits = EnvelopeLimits()
    ok = EnvelopeContext((0.0, 0.0, -20.0), (0.0, 0.0, 1.5), 0.0, 20.0, 30.0, 0.9)
    assert not check(Setpoint(0.0, 0.0, 1.5, 0.0), ok, limits).hard  # the fastest commanded descent
    falling = EnvelopeContext((0.0, 0.0, -20.0), (0.0, 0.0, 6.0), 0.0, 20.0, 30.0, 0.9)
    v = check(Setpoint(0.0, 0.0, 0.0, 0.0), falling, limits)
    assert v.hard and "loss of control" in v.reasons[0]
