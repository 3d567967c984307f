"""Fault injection (sim/faults.py) against the real simulator: each knob, its parser, its scenario form.

The vehicle steps in process (lockstep); link faults go through a real MavlinkEndpoint on 127.0.0.1
with pymavlink as the ground station; the control port is served from this thread.
"""

from __future__ import annotations

import json
import math
import socket
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from pymavlink.dialects.v20 import common as mavlink

from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.pose_client import SimPoseClient
from sim.control_port import ControlClient, ControlPort
from sim.dynamics import Environment
from sim.faults import (
    KINDS,
    PILOT_SWITCH_MODES,
    BatteryFault,
    CameraBlackFault,
    CameraFreezeFault,
    FaultError,
    FaultSchedule,
    LinkDegradeFault,
    LinkLossFault,
    MotorFault,
    WindFault,
    parse_fault,
    parse_faults,
)
from sim.mavlink_endpoint import MavlinkEndpoint
from sim.scenario import ScenarioError, default_scenario, load_scenario, save_scenario, scenario_from_dict
from sim.sitl import SitlConfig, SitlThread, build_vehicle
from sim.state import CommandResult, FlightMode
from sim.vehicle import PILOT_MODES, SimVehicle

ONE_OF_EACH = [
    {"kind": "wind", "at_s": 20, "north_mps": 6, "east_mps": -2.5, "turbulence": 3},
    {"kind": "gps_glitch", "at_s": 5, "duration_s": 2, "offset_ned": [10, -4, 0]},
    {"kind": "gps_loss", "at_s": 40, "duration_s": 10},
    {"kind": "position_drift", "at_s": 60, "rate_ned": [0.5, 0, 0]},
    {"kind": "motor", "at_s": 30, "index": 2, "health": 0.6},
    {"kind": "battery", "at_s": 90, "remaining": 0.12},
    {"kind": "link_loss", "at_s": 70, "duration_s": 3},
    {"kind": "link_degrade", "at_s": 75, "latency_s": 0.25, "loss": 0.1},
    {"kind": "camera_freeze", "at_s": 80, "duration_s": 1.5},
    {"kind": "camera_black", "at_s": 85, "duration_s": 0.5},
    {"kind": "pilot_switch", "at_s": 100, "mode": "posctl"},
]


def airborne(alt: float = 10.0, **kwargs: Any) -> SimVehicle:
    v = SimVehicle(seed=0, **kwargs)
    assert v.arm() == CommandResult.ACCEPTED
    assert v.takeoff(alt) == CommandResult.ACCEPTED
    v.run_for(4.0 + alt / 1.4)
    assert v.mode == FlightMode.HOLD and not v.landed
    return v


# ---------------------------------------------------------------- parsing and the scenario file


def test_parse_every_kind_and_round_trip_through_to_dict() -> None:
    faults = parse_faults(ONE_OF_EACH)
    assert [f.kind for f in faults] == [t["kind"] for t in ONE_OF_EACH]
    assert set(KINDS) == {t["kind"] for t in ONE_OF_EACH}
    wind = faults[0]
    assert isinstance(wind, WindFault)
    assert (wind.north_mps, wind.east_mps, wind.turbulence) == (6.0, -2.5, 3.0)
    assert wind.duration_s is None and wind.end_s == math.inf
    assert faults[1].offset_ned == (10.0, -4.0, 0.0) and faults[1].end_s == 7.0
    assert faults[-1].mode == "POSCTL"  # normalised
    assert parse_faults([f.to_dict() for f in faults]) == faults
    assert all("duration_s" not in f.to_dict() for f in faults if f.duration_s is None)  # TOML has no null
    # Backward compatible: the shipped scenarios' empty table, and no faults at all.
    assert parse_faults({}) == parse_faults(None) == parse_faults([]) == ()
    assert parse_fault({"kind": "gps_loss", "duration_s": None}).duration_s is None
    assert {m.name for m in PILOT_MODES} == set(PILOT_SWITCH_MODES)


@pytest.mark.parametrize(
    "data, needle",
    [
        ("wind", "faults must be a list of fault tables"),
        ({"wind": {"speed_mps": 5}}, "faults must be a list of fault tables"),
        ([["wind"]], "faults[0]: a fault must be a table"),
        ([{"at_s": 3}], "unknown fault kind None"),
        ([{"kind": "earthquake"}], "unknown fault kind 'earthquake'; expected one of wind,"),
        ([{"kind": "gps_loss"}, {"kind": "wind", "speed": 3}], "faults[1]: wind: unknown key 'speed'"),
        ([{"kind": "motor", "index": 1}], "motor: missing key 'health'"),
        ([{"kind": "motor", "index": 4, "health": 0.5}], "motor.index must be in [0, 3], got 4"),
        ([{"kind": "motor", "index": 1.0, "health": 0.5}], "motor.index must be an integer"),
        ([{"kind": "motor", "index": 1, "health": 1.5}], "motor.health must be in [0, 1]"),
        ([{"kind": "wind", "north_mps": "strong"}], "wind.north_mps must be a number, got 'strong'"),
        ([{"kind": "wind", "north_mps": True}], "wind.north_mps must be a number, got True"),
        ([{"kind": "wind", "north_mps": float("nan")}], "wind.north_mps must be finite"),
        ([{"kind": "wind", "east_mps": float("inf")}], "wind.east_mps must be finite"),
        ([{"kind": "wind", "east_mps": 10**400}], "wind.east_mps is out of range"),
        ([{"kind": "wind", "turbulence": 9}], "wind.turbulence must be in [0, 7]"),
        ([{"kind": "gps_loss", "at_s": -1}], "gps_loss.at_s must be in [0, 1e+07] s"),
        ([{"kind": "gps_loss", "duration_s": 0}], "gps_loss.duration_s must be in (0,"),
        ([{"kind": "gps_glitch", "offset_ned": [1, 2]}], "gps_glitch.offset_ned must be a list of 3 numbers"),
        ([{"kind": "gps_glitch", "offset_ned": [1, None, 2]}], "gps_glitch.offset_ned[1] must be a number"),
        ([{"kind": "link_degrade", "loss": 2}], "link_degrade.loss must be in [0, 1]"),
        ([{"kind": "battery", "remaining": 0.1, "duration_s": 5}], "battery.duration_s is not allowed"),
        ([{"kind": "pilot_switch", "mode": "OFFBOARD"}], "pilot_switch.mode must be one of POSCTL, HOLD"),
        ([{"kind": "wind", "north_mps": 10**5000}], "wind.north_mps is out of range"),
        ([{"kind": "motor", "index": 10**5000, "health": 1}], "motor.index must be in [0, 3], got <int>"),
    ],
)
def test_bad_fault_tables_raise_fault_error_with_one_line_message(data: Any, needle: str) -> None:
    with pytest.raises(FaultError) as exc:
        parse_faults(data)
    msg = str(exc.value)
    assert needle in msg and "\n" not in msg and len(msg) < 250, msg
    assert isinstance(exc.value, ValueError)


def test_scenario_round_trip_keeps_faults_and_reports_bad_ones(tmp_path: Path) -> None:
    base = default_scenario()
    assert base.faults == ()  # the shipped file says "faults": {}
    d = base.to_dict()
    d["faults"] = ONE_OF_EACH
    s = scenario_from_dict(d)
    assert s.faults == parse_faults(ONE_OF_EACH)  # tables become typed faults on construction
    for suffix in (".json", ".toml"):
        path = tmp_path / f"faulty{suffix}"
        save_scenario(s, path)
        assert load_scenario(path) == s
    bad = dict(d, faults=[{"kind": "motor", "index": 2, "health": 0.6}, {"kind": "wind", "north_mps": "x"}])
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(bad))
    with pytest.raises(ScenarioError) as exc:
        load_scenario(path)
    assert str(exc.value) == f"{path}: faults[1]: wind.north_mps must be a number, got 'x'"
    # `flightapp sim --scenario FILE` builds its vehicle with the file's faults.
    ok = tmp_path / "faulty.json"
    assert build_vehicle(SitlConfig(scenario=ok)).faults.faults == s.faults


# ---------------------------------------------------------------- the schedule itself


def test_schedule_events_link_and_camera_states() -> None:
    sched = FaultSchedule([
        LinkLossFault(at_s=1.0, duration_s=1.0),
        LinkDegradeFault(at_s=3.0, duration_s=2.0, latency_s=0.2, loss=0.5),
        LinkDegradeFault(at_s=4.0, latency_s=0.5, loss=0.5),
        CameraFreezeFault(at_s=1.0, duration_s=3.0),
        CameraBlackFault(at_s=2.0, duration_s=1.0),
        BatteryFault(at_s=1.5, remaining=0.1),
    ])
    assert sched.link_state(0.5) == (False, 0.0, 0.0)
    assert sched.link_state(1.0).down and not sched.link_state(2.0).down  # [at_s, at_s + duration)
    assert sched.link_state(3.5) == (False, 0.2, 0.5)
    down, latency, loss = sched.link_state(4.5)
    assert (down, latency, loss) == (False, 0.5, pytest.approx(0.75))  # longest latency; losses compound
    cams = [sched.camera_state(t) for t in (0.5, 1.5, 2.5, 3.5, 4.5)]
    assert cams == [None, "freeze", "black", "freeze", None]
    assert sched.update(0.0) == []
    events = sched.update(2.5)  # several starts and an end, in time order
    assert [(e.time_s, e.phase, e.fault.kind) for e in events] == [
        (1.0, "start", "link_loss"), (1.0, "start", "camera_freeze"), (1.5, "start", "battery"),
        (2.0, "end", "link_loss"), (2.0, "start", "camera_black"),
    ]
    assert sched.update(2.6) == []  # each edge once
    cleared = sched.clear(2.7)
    assert sorted(e.fault.kind for e in cleared) == ["camera_black", "camera_freeze"]  # battery was one-shot
    assert all(e.phase == "end" and "cleared" in e.text for e in cleared)
    assert len(sched) == 0 and sched.camera_state(2.7) is None


# ---------------------------------------------------------------- vehicle knobs


def test_wind_fault_makes_the_hover_lean_into_it_and_ends_back_at_the_old_weather() -> None:
    v = airborne()
    base = Environment(wind_ned=(1.0, 0.0, 0.0))
    v.set_environment(base)
    v.run_for(3.0)
    calm_roll = math.degrees(v.state().euler_rad[0])
    t0 = v.time_s
    v.inject_fault({"kind": "wind", "east_mps": 6.0, "duration_s": 14.0})
    assert v.environment.wind_ned == (0.0, 6.0, 0.0)
    v.run_for(10.0)
    rolls = []
    for _ in range(30):
        v.run_for(0.1)
        rolls.append(math.degrees(v.state().euler_rad[0]))
        assert np.hypot(*v.state().position_ned[:2]) < 1.0  # position hold still holds
    # Wind from the west: the quad rolls left (negative) to hold station, as a real one does.
    assert abs(calm_roll) < 2.0 and np.mean(rolls) < -4.0, (calm_roll, np.mean(rolls))
    v.run_for(t0 + 14.1 - v.time_s)
    assert v.environment == base  # the fault's end restores the weather it found
    assert [e.phase for e in v.fault_events] == ["start", "end"]
    assert any("Fault start: wind" in s.text for s in v.drain_status_texts())


def test_turbulence_shakes_the_vehicle() -> None:
    def velocity_spread(turbulence: float) -> float:
        v = airborne(faults=[WindFault(north_mps=8.0, turbulence=turbulence)])  # from t = 0, takeoff too
        v.run_for(2.0)
        vel = []
        for _ in range(100):
            v.run_for(0.05)
            vel.append(v.state().velocity_ned[:2].copy())
        return float(np.std(np.array(vel), axis=0).sum())

    # Gusts push the airframe around through drag; in a steady wind the controller holds it still.
    steady, rough = velocity_spread(0.0), velocity_spread(6.0)
    assert rough > 3.0 * steady and rough > 0.04, (steady, rough)


def test_weak_motor_still_hovers_with_a_different_command_pattern_and_a_lost_motor_falls() -> None:
    v = airborne()
    v.run_for(2.0)
    before = v.state().motors.copy()
    v.inject_fault(MotorFault(index=0, health=0.5))
    v.run_for(5.0)
    s = v.state()
    assert abs(s.position_ned[2] + 10.0) < 0.5 and np.hypot(*s.position_ned[:2]) < 1.0
    # The mixer drives the weak motor much harder than before and than the others.
    assert s.motors[0] > before[0] + 0.15 and s.motors[0] > s.motors[1:].max() + 0.15, (before, s.motors)

    lost = airborne()
    lost.inject_fault({"kind": "motor", "index": 1, "health": 0.0})
    lost.run_for(4.0)
    assert -lost.state().position_ned[2] < 5.0  # lost more than half its altitude


def test_gps_glitch_moves_the_estimate_not_the_vehicle_then_the_controller_follows_it() -> None:
    v = airborne()
    v.inject_fault({"kind": "gps_glitch", "offset_ned": [20.0, 0.0, 0.0], "duration_s": 12.0})
    v.run_for(0.1)
    est, true = v.estimated_position_ned(), v.true_position_ned()
    assert 19.5 < est[0] < 20.5 and abs(true[0]) < 0.3, (est, true)
    v.run_for(10.0)  # holding the (wrong) estimate drags the real vehicle 20 m south
    assert v.true_position_ned()[0] < -15.0 and abs(v.estimated_position_ned()[0]) < 3.0
    v.run_for(2.0)  # glitch over: estimate and truth agree again
    assert np.linalg.norm(v.estimated_position_ned() - v.true_position_ned()) < 0.3


def test_position_drift_grows_the_position_error_at_its_rate() -> None:
    v = airborne()
    v.inject_fault({"kind": "position_drift", "rate_ned": [0.0, 1.0, 0.0], "duration_s": 8.0})
    errors = []
    for _ in range(4):
        v.run_for(2.0)
        errors.append(float(v.estimated_position_ned()[1] - v.true_position_ned()[1]))
    assert errors == pytest.approx([2.0, 4.0, 6.0, 8.0], abs=0.3)
    v.run_for(0.1)
    assert abs(v.estimated_position_ned()[1] - v.true_position_ned()[1]) < 0.3


def test_gps_loss_refuses_arming_until_it_ends_and_reports_no_fix() -> None:
    v = SimVehicle(seed=0, faults=[parse_fault({"kind": "gps_loss", "at_s": 0.5, "duration_s": 2.0})])
    v.run_for(1.0)
    assert v.state().gps_fix is False
    assert v.arm() == CommandResult.DENIED
    assert any("no global position" in s.text for s in v.drain_status_texts())
    v.run_for(2.0)
    assert v.state().gps_fix is True and v.arm() == CommandResult.ACCEPTED


def test_battery_sag_to_low_warns_and_to_critical_lands() -> None:
    v = airborne()
    v.drain_status_texts()
    v.inject_fault({"kind": "battery", "remaining": 0.12})
    v.run_for(0.5)
    texts = [s.text for s in v.drain_status_texts()]
    assert v.battery_state().remaining == pytest.approx(0.12, abs=0.005)
    assert any(t.startswith("Battery low") for t in texts) and v.mode == FlightMode.HOLD, texts
    v.inject_fault({"kind": "battery", "remaining": 0.05, "at_s": 1.0})
    v.run_for(0.9)
    assert v.mode == FlightMode.HOLD  # not yet: at_s is counted from the injection
    v.run_for(0.3)
    assert v.mode == FlightMode.LAND and v.system_status() == 5
    assert any("Battery critical" in s.text for s in v.drain_status_texts())


def test_pilot_switch_at_a_chosen_time_takes_over_from_offboard() -> None:
    v = SimVehicle(seed=0, faults=parse_faults([{"kind": "pilot_switch", "at_s": 14.0, "mode": "POSCTL"}]))
    v.arm()
    v.takeoff(10.0)
    modes: dict[float, FlightMode] = {}
    while v.time_s < 15.0:
        v.set_velocity_body(1.0, 0.0, 0.0, 0.0)
        if v.mode == FlightMode.HOLD:  # takeoff done: fly offboard, as the app does
            assert v.set_mode(FlightMode.OFFBOARD) == CommandResult.ACCEPTED
        v.run_for(0.02)
        modes[round(v.time_s, 2)] = v.mode
    assert modes[13.98] == FlightMode.OFFBOARD and modes[14.04] == FlightMode.POSCTL
    assert v.mode == FlightMode.POSCTL  # the setpoints still streaming do not take it back
    assert [e.text for e in v.fault_events] == ["Fault: pilot_switch mode=POSCTL (accepted)"]


def test_clear_faults_restores_every_knob() -> None:
    v = airborne()
    for table in ({"kind": "motor", "index": 3, "health": 0.4}, {"kind": "gps_loss"},
                  {"kind": "gps_glitch", "offset_ned": [5, 5, 0]}, {"kind": "wind", "north_mps": 3},
                  {"kind": "camera_black", "at_s": 50}):
        v.inject_fault(table)
    assert v.gps_lost and v.dynamics.motor_health[3] == 0.4 and v.environment.wind_ned == (3.0, 0.0, 0.0)
    assert v.clear_faults() == 5
    v.run_for(0.1)
    assert not v.gps_lost and list(v.dynamics.motor_health) == [1.0] * 4
    assert v.environment == Environment()
    assert np.linalg.norm(v.estimated_position_ned() - v.true_position_ned()) < 0.3
    assert sorted(e.fault.kind for e in v.fault_events if e.phase == "end") == [
        "gps_glitch", "gps_loss", "motor", "wind"]  # the camera fault never started


# ---------------------------------------------------------------- cameras


def test_sim_camera_freezes_and_goes_black_on_schedule() -> None:
    v = SimVehicle(seed=0, faults=[CameraFreezeFault(at_s=3.0, duration_s=2.0),
                                   CameraBlackFault(at_s=6.0, duration_s=1.0)])
    world = default_scenario().world()
    cam = SimCameraSource(world, lambda: v.pose_snapshot[:2], v.camera_fault)
    plain = SimCameraSource(world, lambda: v.pose_snapshot[:2])  # no fault source: never faulted
    v.arm()
    v.takeoff(10.0)
    v.run_for(2.9)
    last = cam.capture()
    v.run_for(1.0)  # climbing: the picture changes, but the camera is frozen
    frozen = cam.capture()
    live = plain.capture()
    assert not np.array_equal(live.down, last.down)
    assert np.array_equal(frozen.down, last.down) and np.array_equal(frozen.front, last.front)
    v.run_for(1.5)
    assert not np.array_equal(cam.capture().down, last.down)  # thawed
    v.run_for(1.0)
    black = cam.capture()
    assert black.front.shape == black.down.shape == (224, 224, 3) and black.front.dtype == np.uint8
    assert not black.front.any() and not black.down.any()
    v.run_for(1.0)
    assert cam.capture().down.any()


# ---------------------------------------------------------------- MAVLink link faults


class Gcs:
    """A vehicle, its endpoint, and a pymavlink ground station on loopback; sim time stepped by hand.
    Every received message is stamped with the sim time at which it arrived."""

    def __init__(self, vehicle: SimVehicle, fault_seed: int = 0) -> None:
        self.vehicle = vehicle
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.endpoint = MavlinkEndpoint(vehicle, target=self.sock.getsockname(), bind=("127.0.0.1", 0),
                                        fault_seed=fault_seed)
        self.mav = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[tuple[float, Any]] = []

    def close(self) -> None:
        self.endpoint.close()
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), ("127.0.0.1", self.endpoint.local_port))

    def arm_command(self) -> Any:
        arm = mavlink.MAV_CMD_COMPONENT_ARM_DISARM
        return self.mav.command_long_encode(1, 1, arm, 0, 1, 0, 0, 0, 0, 0, 0)

    def _drain(self) -> None:
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                return
            for m in self.parser.parse_buffer(data) or []:
                if m.get_type() != "BAD_DATA":
                    self.received.append((self.vehicle.time_s, m))

    def run_until(self, t_end: float, every_s: float = 0.02,
                  at_tick: Callable[[float], None] | None = None) -> None:
        n = round(every_s / self.vehicle.dt)
        while self.vehicle.time_s < t_end - 1e-9:
            if at_tick is not None:
                at_tick(self.vehicle.time_s)
            self.vehicle.step(n)
            self.endpoint.poll(self.vehicle.time_s)
            time.sleep(0.0005)  # loopback delivery
            self._drain()

    def times(self, kind: str) -> list[float]:
        return [t for t, m in self.received if m.get_type() == kind]


GcsFactory = Callable[..., Gcs]


@pytest.fixture
def gcs_factory() -> Iterator[GcsFactory]:
    made: list[Gcs] = []

    def make(vehicle: SimVehicle, fault_seed: int = 0) -> Gcs:
        made.append(Gcs(vehicle, fault_seed))
        return made[-1]

    yield make
    for g in made:
        g.close()


def test_link_loss_silences_both_directions_and_the_link_comes_back(gcs_factory: GcsFactory) -> None:
    g = gcs_factory(SimVehicle(seed=1, faults=[LinkLossFault(at_s=2.0, duration_s=3.0)]))
    sent = {}

    def tick(t: float) -> None:
        for when in (3.0, 6.0):  # an arm command inside the outage, and one after it
            if when not in sent and t >= when:
                sent[when] = True
                g.send(g.arm_command())

    g.run_until(3.5, at_tick=tick)
    assert not g.vehicle.armed  # the command sent during the outage never arrived
    g.run_until(8.0, at_tick=tick)
    beats = g.times("HEARTBEAT")
    assert len([t for t in beats if t < 2.0]) >= 2 and len([t for t in beats if t > 5.0]) >= 2, beats
    assert not [t for t, m in g.received if 2.02 < t < 5.0], "something got through the outage"
    assert g.vehicle.armed  # the one after it did
    acks = [t for t, m in g.received if m.get_type() == "COMMAND_ACK"]
    assert len(acks) == 1 and acks[0] >= 6.0
    assert g.endpoint.link_dropped > 0
    # The outage is announced, and the announcement of its end gets through.
    texts = [m.text for _, m in g.received if m.get_type() == "STATUSTEXT"]
    assert "Fault end: link_loss for 3 s" in texts


def test_link_latency_delays_telemetry_and_commands(gcs_factory: GcsFactory) -> None:
    g = gcs_factory(SimVehicle(seed=1, faults=[LinkDegradeFault(at_s=1.0, duration_s=3.0, latency_s=0.3)]))
    armed_at: list[float] = []

    def tick(t: float) -> None:
        if not armed_at and t >= 2.0:
            armed_at.append(t)
            g.send(g.arm_command())

    def probe(t: float) -> None:
        tick(t)
        if g.vehicle.armed and len(armed_at) == 1:
            armed_at.append(t)

    g.run_until(5.0, at_tick=probe)
    # ATTITUDE carries the sim time it was made at: its age on arrival is the link's latency.
    ages = [(t, t - m.time_boot_ms / 1000.0) for t, m in g.received if m.get_type() == "ATTITUDE"]
    before = [a for t, a in ages if t < 1.0]
    during = [a for t, a in ages if 1.4 < t < 4.0]
    after = [a for t, a in ages if t > 4.4]
    assert before and max(before) < 0.05, before
    assert during and min(during) > 0.29 and max(during) < 0.36, during
    assert after and max(after) < 0.05
    beats = g.times("HEARTBEAT")
    assert not [t for t in beats if 1.0 < t < 1.3]  # the heartbeat due at 1.0 arrives 0.3 s late
    assert [t for t in beats if 1.3 <= t < 1.4]
    # Incoming too: the arm command takes effect 0.3 s after it was sent, its ACK arrives 0.3 s later.
    sent, took_effect = armed_at
    assert 0.3 <= took_effect - sent < 0.37, armed_at
    ack = [t for t, m in g.received if m.get_type() == "COMMAND_ACK"]
    assert len(ack) == 1 and 0.6 <= ack[0] - sent < 0.7, ack


def test_packet_loss_drops_about_that_share_repeatably_for_a_seed(gcs_factory: GcsFactory) -> None:
    def attitudes(seed: int) -> list[int]:
        g = gcs_factory(SimVehicle(seed=1, faults=[LinkDegradeFault(at_s=0.0, loss=0.5)]), fault_seed=seed)
        g.run_until(10.0)
        return [m.time_boot_ms for _, m in g.received if m.get_type() == "ATTITUDE"]

    a, b, c = attitudes(7), attitudes(7), attitudes(8)
    assert 0.35 < len(a) / 200 < 0.65, len(a)  # 20 Hz for 10 s
    assert a == b and a != c


# ---------------------------------------------------------------- runtime control


def _serve_while(port: ControlPort, fn: Callable[[], Any]) -> Any:
    """Run a blocking client call on a helper thread while this thread serves the port."""
    out: list[Any] = []
    errors: list[BaseException] = []

    def run() -> None:
        try:
            out.append(fn())
        except BaseException as exc:  # re-raised on the test thread
            errors.append(exc)

    t = threading.Thread(target=run)
    t.start()
    while t.is_alive():
        port.poll()
        t.join(0.001)
    if errors:
        raise errors[0]
    return out[0]


def test_control_port_fault_commands_and_the_external_camera_client() -> None:
    v = SimVehicle(seed=2)
    v.run_for(2.0)
    port = ControlPort(v, port=0)
    try:
        with ControlClient(port.port) as c:
            def call(req: dict[str, Any]) -> dict[str, Any]:
                return _serve_while(port, lambda: c.call(req))

            bad = call({"cmd": "fault", "fault": {"kind": "motor", "index": 7, "health": 0.5}})
            assert bad == {"ok": False, "error": "motor.index must be in [0, 3], got 7"}
            assert call({"cmd": "fault"})["ok"] is False
            assert call({"cmd": "fault", "fault": "gps_loss"})["ok"] is False
            r = call({"cmd": "fault", "fault": {"kind": "motor", "index": 1, "health": 0.5}})
            assert r["ok"] and r["fault"]["at_s"] == pytest.approx(2.0) and v.dynamics.motor_health[1] == 0.5
            r = call({"cmd": "fault", "fault": {"kind": "camera_black", "at_s": 1.0, "duration_s": 2.0}})
            assert r["ok"] and r["fault"]["at_s"] == pytest.approx(3.0)
            st = call({"cmd": "state"})
            assert st["camera_fault"] is None and [f["kind"] for f in st["faults_active"]] == ["motor"]
            v.run_for(1.5)
            st = call({"cmd": "state"})
            assert st["camera_fault"] == "black" and len(st["faults_active"]) == 2
            # The app's external-sim camera reads the fault from the same state reply as the pose.
            client = _serve_while(port, lambda: SimPoseClient(port.port))
            cam = SimCameraSource(default_scenario().world(), client.pose, client.camera_fault)
            assert not _serve_while(port, cam.capture).down.any()
            listing = call({"cmd": "faults"})
            assert [f["kind"] for f in listing["scheduled"]] == ["motor", "camera_black"]
            assert [e["phase"] for e in listing["events"]] == ["start", "start"]
            cleared = call({"cmd": "clear_faults"})
            assert cleared == {"ok": True, "cleared": 2, "time_s": pytest.approx(v.time_s)}
            assert v.dynamics.motor_health[1] == 1.0 and call({"cmd": "state"})["camera_fault"] is None
            assert _serve_while(port, cam.capture).down.any()
            assert "clear_faults" in call({"cmd": "nope"})["error"]
    finally:
        port.close()


def test_real_time_sitl_runs_the_scenario_faults_and_takes_new_ones(tmp_path: Path) -> None:
    d = default_scenario().to_dict()
    d["faults"] = [{"kind": "pilot_switch", "at_s": 0.5, "mode": "POSCTL"}, {"kind": "camera_black"}]
    path = tmp_path / "faulty.json"
    path.write_text(json.dumps(d))
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as gcs:  # somewhere for telemetry to go
        gcs.bind(("127.0.0.1", 0))
        config = SitlConfig(scenario=path, speed=4.0, mavlink_port=gcs.getsockname()[1], bind_port=0,
                            qgc_port=None, control_port=0)
        with SitlThread(config) as sitl, ControlClient(sitl.ports.control) as ctrl:
            st = ctrl.call({"cmd": "state"})
            assert st["camera_fault"] == "black"
            deadline = time.monotonic() + 10.0
            while st["time_s"] < 0.6 and time.monotonic() < deadline:
                time.sleep(0.02)
                st = ctrl.call({"cmd": "state"})
            assert st["time_s"] >= 0.6 and st["mode"] == "POSCTL"
            r = ctrl.call({"cmd": "fault", "fault": {"kind": "gps_loss", "duration_s": 30}})
            assert r["ok"] and r["fault"]["at_s"] >= 0.6
            assert ctrl.call({"cmd": "state"})["gps_fix"] is False
            texts = [e["text"] for e in ctrl.call({"cmd": "faults"})["events"]]
            assert texts[0] == "Fault start: camera_black" and "Fault start: gps_loss for 30 s" in texts
            assert "Fault: pilot_switch mode=POSCTL (accepted)" in texts
