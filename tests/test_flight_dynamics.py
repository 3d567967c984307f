"""The simulated vehicle flies like a tuned PX4 multirotor (lockstep, in-process, no MAVLink)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sim.dynamics import Environment
from sim.state import CommandResult, FlightMode
from sim.vehicle import SimVehicle


def airborne(alt: float = 10.0, seed: int = 0) -> SimVehicle:
    v = SimVehicle(seed=seed)
    assert v.arm() == CommandResult.ACCEPTED
    assert v.takeoff(alt) == CommandResult.ACCEPTED
    v.run_for(4.0 + alt / 1.4)
    assert v.mode == FlightMode.HOLD and not v.landed
    return v


def sample(v: SimVehicle, seconds: float, every: float = 0.1, hook=None) -> np.ndarray:  # type: ignore[no-untyped-def]
    out = []
    steps = round(every / v.dt)
    for _ in range(round(seconds / every)):
        for _ in range(steps):
            if hook:
                hook(v)
            v.step()
        s = v.state()
        out.append([s.time_s, *s.position_ned, *s.velocity_ned, *s.euler_rad])
    return np.array(out)


def test_takeoff_reaches_altitude_and_holds_in_still_air() -> None:
    v = airborne(10.0)
    log = sample(v, 10.0)
    alt = -log[:, 3]
    assert np.all(np.abs(alt - 10.0) < 0.3), (alt.min(), alt.max())
    horiz = np.hypot(log[:, 1], log[:, 2])
    assert np.all(horiz < 0.5)


def test_velocity_step_rise_time_and_overshoot() -> None:
    v = airborne()
    v.set_velocity_body(0.0, 0.0, 0.0, 0.0)
    assert v.set_mode(FlightMode.OFFBOARD) == CommandResult.ACCEPTED
    log = sample(v, 4.0, every=0.02, hook=lambda veh: veh.set_velocity_body(2.0, 0.0, 0.0, 0.0))
    t = log[:, 0] - log[0, 0]
    vn = log[:, 4]  # heading is north, so forward body velocity is north
    t90 = t[np.argmax(vn >= 1.8)]
    assert vn.max() >= 1.8 and t90 <= 2.0, t90
    assert vn.max() < 2.0 * 1.2
    assert abs(vn[-1] - 2.0) < 0.1


def test_yaw_rate_setpoint_is_tracked() -> None:
    v = airborne()
    v.set_velocity_body(0.0, 0.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    log = sample(v, 3.0, every=0.02, hook=lambda veh: veh.set_velocity_body(0.0, 0.0, 0.0, 30.0))
    yaw = np.unwrap(log[:, 9])
    rate_late = np.degrees((yaw[-1] - yaw[len(yaw) // 2]) / (log[-1, 0] - log[len(yaw) // 2, 0]))
    assert abs(rate_late - 30.0) < 3.0
    assert 80.0 < math.degrees(yaw[-1] - yaw[0]) < 95.0


def test_holds_position_in_5ms_wind_at_realistic_tilt() -> None:
    v = airborne()
    v.set_environment(Environment(wind_ned=(0.0, 5.0, 0.0)))  # wind blowing toward east
    v.run_for(15.0)
    log = sample(v, 5.0)
    assert np.all(np.hypot(log[:, 1], log[:, 2]) < 0.5)
    roll = np.degrees(log[:, 7])
    # Leaning into a wind from the west means rolling left (negative roll).
    assert -15.0 < roll.mean() < -3.0


def test_horizontal_speed_is_limited_like_px4() -> None:
    v = airborne(20.0)
    v.set_velocity_body(0.0, 0.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    log = sample(v, 8.0, hook=lambda veh: veh.set_velocity_ned(40.0, 0.0, -10.0, 0.0))
    speed = np.hypot(log[:, 4], log[:, 5])
    assert speed.max() < v.params["MPC_XY_VEL_MAX"] * 1.1
    assert -log[:, 6].max() < v.params["MPC_Z_VEL_MAX_UP"] * 1.15


def test_offboard_denied_without_setpoint_stream_and_lost_stream_falls_back_to_hold() -> None:
    v = airborne()
    assert v.set_mode(FlightMode.OFFBOARD) == CommandResult.DENIED
    v.set_velocity_body(3.0, 0.0, 0.0, 0.0)
    assert v.set_mode(FlightMode.OFFBOARD) == CommandResult.ACCEPTED
    sample(v, 2.0, hook=lambda veh: veh.set_velocity_body(3.0, 0.0, 0.0, 0.0))
    v.run_for(1.2)  # no more setpoints: past COM_OF_LOSS_T
    assert v.mode == FlightMode.HOLD
    v.run_for(3.0)
    p1 = v.state().position_ned
    v.run_for(3.0)
    assert np.linalg.norm(v.state().position_ned - p1) < 0.5
    assert any("offboard" in s.text.lower() for s in v.drain_status_texts())


def test_land_descends_and_disarms_on_touchdown() -> None:
    v = airborne(6.0)
    assert v.land() == CommandResult.ACCEPTED
    v.run_for(15.0)
    s = v.state()
    assert s.landed and not s.armed
    assert abs(s.position_ned[2]) < 0.2


def test_pilot_switch_overrides_offboard() -> None:
    v = airborne()
    v.set_velocity_body(2.0, 0.0, 0.0, 0.0)
    v.set_mode(FlightMode.OFFBOARD)
    count = v.mode_change_count
    assert v.pilot_switch(FlightMode.POSCTL) == CommandResult.ACCEPTED
    assert v.mode == FlightMode.POSCTL and v.mode_change_count > count
    sample(v, 3.0, hook=lambda veh: veh.set_velocity_body(2.0, 0.0, 0.0, 0.0))
    assert v.mode == FlightMode.POSCTL  # setpoints still streaming do not take control back


@pytest.mark.parametrize("seed", [3])
def test_lockstep_is_deterministic_for_a_seed(seed: int) -> None:
    def run(s: int) -> np.ndarray:
        v = SimVehicle(seed=s)
        v.set_environment(Environment(wind_ned=(2.0, 1.0, 0.0), turbulence_severity=1.0))
        v.arm()
        v.takeoff(8.0)
        v.run_for(10.0)
        return v.state().position_ned

    a, b, c = run(seed), run(seed), run(seed + 1)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)


def test_motor_failure_degrades_flight() -> None:
    v = airborne()
    v.set_motor_health(0, 0.0)
    v.run_for(3.0)
    s = v.state()
    # A quad cannot hold attitude on three motors: it must not keep a level hover.
    assert abs(s.position_ned[2] + 10.0) > 1.0 or np.degrees(np.abs(s.euler_rad[:2])).max() > 20.0
