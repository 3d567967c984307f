"""The per-step setpoint law (flightapp.flight.runner.StepTrack): pure logic, no simulator."""

from __future__ import annotations

import math

import numpy as np

from flightapp.flight.runner import StepTrack
from flightapp.flight.vehicles.protocol import Telemetry
from flightapp.policies.protocol import Observation
from mission.action import Waypoint

BLANK = np.zeros((4, 4, 3), np.uint8)


def obs_at(pos: tuple[float, float, float], yaw: float, t: float) -> Observation:
    return Observation(0, t, BLANK, BLANK, "land on the red truck", None, np.array(pos, float), np.zeros(3), yaw,
                       -pos[2])


def tel_at(pos: np.ndarray, yaw: float, t: float) -> Telemetry:
    return Telemetry(t, np.asarray(pos, float), np.zeros(3), np.array([1.0, 0, 0, 0]), yaw, 0.0, 0.0, 0.0,
                     float(-pos[2]), None, True, True, "OFFBOARD", 1.0, 16.0)


def test_on_the_reference_the_command_is_the_waypoint_speed_to_the_end_of_the_step() -> None:
    # Heading east (yaw 90 deg): 5 m forward in 1 s. A vehicle on the moving reference is told to keep
    # 5 m/s forward right up to the replan, never to brake for the endpoint.
    track = StepTrack.toward(obs_at((0.0, 0.0, -20.0), math.pi / 2, 100.0), Waypoint(5.0, 0.0, 0.0), 1.0)
    for t in (0.0, 0.5, 0.9, 1.0, 1.2):  # 1.2: the replanning gap after the period
        pos = np.array([0.0, 5.0 * min(t, 1.0), -20.0])
        sp = track.setpoint(100.0 + t, tel_at(pos, math.pi / 2, 100.0 + t))
        assert math.isclose(sp.forward_m_s, 5.0, abs_tol=1e-9) and abs(sp.right_m_s) < 1e-9, (t, sp)
        assert abs(sp.down_m_s) < 1e-9 and abs(sp.yaw_rate_rad_s) < 1e-9


def test_a_lagging_vehicle_is_pulled_toward_the_reference_and_a_climb_is_commanded() -> None:
    track = StepTrack.toward(obs_at((10.0, 0.0, -20.0), 0.0, 0.0), Waypoint(4.0, -2.0, 0.0), 1.0)
    behind = track.setpoint(0.5, tel_at(np.array([10.0, 0.0, -20.0]), 0.0, 0.5))  # should be 2 m along
    ahead = track.setpoint(0.5, tel_at(np.array([13.0, 0.0, -21.0]), 0.0, 0.5))
    assert behind.forward_m_s > 4.0 > ahead.forward_m_s
    assert behind.down_m_s < -2.0 + 1e-9  # dz -2 is up: negative down velocity, more when behind


def test_a_turn_is_spread_over_the_step_and_corrected_by_the_heading_error() -> None:
    track = StepTrack.toward(obs_at((0.0, 0.0, -20.0), 0.0, 0.0), Waypoint(0.0, 0.0, math.radians(40)), 1.0)
    on = track.setpoint(0.5, tel_at(np.array([0.0, 0.0, -20.0]), math.radians(20), 0.5))
    late = track.setpoint(0.5, tel_at(np.array([0.0, 0.0, -20.0]), 0.0, 0.5))
    assert math.isclose(on.yaw_rate_rad_s, math.radians(40), rel_tol=1e-9)
    assert late.yaw_rate_rad_s > on.yaw_rate_rad_s
    # hovering in place: no translation for a pure turn
    assert abs(on.forward_m_s) < 1e-9 and abs(on.right_m_s) < 1e-9


def test_the_lockstep_red_truck_flight_does_not_pitch_back_and_forth_every_step(tmp_path) -> None:  # type: ignore[no-untyped-def]
    # StepTrack keeps the forward setpoint smooth across replans: a law that brakes to each step's end
    # pitches the airframe 0-27 deg every second in cruise (tilt p95 22 deg on this flight, forward
    # setpoint 5 -> 0.5 -> 5 m/s around each replan); StepTrack's p95 is ~11 deg.
    import contextlib
    import io
    import json
    from pathlib import Path

    from flightapp.cli.mission import main
    from flightapp.logs.reader import read_messages

    with contextlib.redirect_stdout(io.StringIO()) as buf:
        rc = main(["land on the red truck", "--lockstep", "--policy", "baseline", "--log-dir", str(tmp_path), "--json"])
    out = json.loads(buf.getvalue().strip().splitlines()[-1])
    assert rc == 0 and out["success"], out
    phase, tilts, forward = None, [], []
    for m in read_messages(Path(out["log_path"]), ["/vehicle/state", "/vehicle/pose", "/setpoint"]):
        if m.topic == "/vehicle/state":
            phase = m.data["phase"]
        elif phase in ("search", "reach") and m.topic == "/setpoint":
            forward.append(m.data["sent"]["forward_m_s"])
        elif phase in ("search", "reach"):
            q = m.data.pose.orientation
            tilts.append(math.degrees(math.acos(min(1.0, 1 - 2 * (q.x * q.x + q.y * q.y)))))
    assert len(tilts) > 100 and len(forward) > 100
    assert float(np.percentile(tilts, 95)) < 15.0
    jumps = np.abs(np.diff(forward))
    # braking to each step's end gives 0.38 and 4.7 m/s
    assert float(jumps.mean()) < 0.15 and float(jumps.max()) < 3.0
