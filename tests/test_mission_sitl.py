"""The main job end to end through MAVSDK against the SITL (`flightapp sim`), faster than real time."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import pytest

from flightapp.logs.reader import inspect, read_messages, repair
from sim.control_port import ControlClient
from sim.scenario import SCENARIO_DIR

# Real UDP, real time x4 and two processes on a loaded 2-core box: a rare late packet may upset one
# run, so a failed SITL test is flown once more before it counts (pytest-rerunfailures).
pytestmark = [pytest.mark.sitl, pytest.mark.flaky(reruns=1)]

REPO = Path(__file__).resolve().parents[1]
SPEED = 4.0
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


@dataclass
class Sim:
    proc: subprocess.Popen[str]
    mavlink_port: int
    control_port: int

    def control(self) -> ControlClient:
        return ControlClient(self.control_port)


@pytest.fixture
def sim(free_port) -> Iterator[Sim]:  # type: ignore[no-untyped-def]
    mav, ctl = free_port("udp"), free_port("tcp")
    proc = subprocess.Popen(
        [sys.executable, "-m", "flightapp.cli.main", "sim", "--scenario", str(SCENARIO_DIR / "red_truck.json"),
         "--speed", str(SPEED), "--port", str(mav), "--bind-port", "0", "--qgc-port", "0",
         "--control-port", str(ctl)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    line = proc.stdout.readline() if proc.stdout else ""
    assert "SITL up" in line, line + (proc.stderr.read() if proc.stderr else "")
    yield Sim(proc, mav, ctl)
    proc.send_signal(signal.SIGINT)
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()


def mission(*args: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "mission", *args], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)


def connect_args(s: Sim, log_dir: Path) -> list[str]:
    return ["land on the red truck", "--connect", f"udpin://127.0.0.1:{s.mavlink_port}", "--scenario",
            str(SCENARIO_DIR / "red_truck.json"), "--sim-control", str(s.control_port), "--json",
            "--log-dir", str(log_dir)]


def wait_state(ctl: ControlClient, pred, timeout_s: float, what: str) -> dict:  # type: ignore[no-untyped-def]
    deadline = time.monotonic() + timeout_s
    st: dict = {}
    while time.monotonic() < deadline:
        st = ctl.call({"cmd": "state"})
        if pred(st):
            return st
        time.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last state {st}")


def test_default_mission_lands_on_the_red_truck_through_mavsdk(tmp_path: Path) -> None:
    proc = mission("land on the red truck", "--speed", "2", "--json", "--log-dir", str(tmp_path))
    out_s, err = proc.communicate(timeout=360)
    assert proc.returncode == 0, out_s[-1500:] + err[-1500:]  # the outcome JSON says why a flight failed
    out = json.loads(out_s)
    assert out["success"] and out["landed"] and out["distance_to_target_m"] <= 20.0, out
    assert inspect(Path(out["log_path"])).finalised


def test_absent_target_ends_at_the_horizon_at_home_through_mavsdk(tmp_path: Path) -> None:
    proc = mission("land on the red truck", "--scenario", str(SCENARIO_DIR / "absent_target.json"),
                   "--policy", "baseline", "--speed", str(SPEED), "--max-steps", "25", "--json", "--log-dir", str(tmp_path))
    out_s, err = proc.communicate(timeout=240)
    assert proc.returncode == 1, err[-2000:]
    out = json.loads(out_s)
    # The baseline searched, found no red truck among the red cars and blue trucks, and said so.
    assert out["reason"] == "horizon" and not out["policy_stopped"] and out["target"] is None, out
    x, y, _ = out["final_position_ned"]
    assert out["landed"] and (x * x + y * y) ** 0.5 < 5.0  # returned home and landed there
    assert out["path_length_m"] > 30.0


def test_pilot_takeover_from_the_sim_stops_commanding_at_once(sim: Sim, tmp_path: Path) -> None:
    proc = mission(*connect_args(sim, tmp_path), "--policy", "oracle")
    with sim.control() as ctl:
        wait_state(ctl, lambda s: s["mode"] == "OFFBOARD" and s["relative_alt_m"] > 8, 90, "offboard flight")
        time.sleep(2.0)
        switched = ctl.call({"cmd": "pilot_mode", "mode": "POSCTL"})
        assert switched["ok"], switched
        t_switch = ctl.call({"cmd": "state"})["time_s"]
        out_s, err = proc.communicate(timeout=60)
        st = wait_state(ctl, lambda s: s["time_s"] > t_switch + 3.0, 30, "3 s of sim time")
    out = json.loads(out_s)
    assert proc.returncode == 1 and out["phase"] == "takeover", (out, err[-1500:])
    assert "pilot mode switch to POSCTL" in out["reason"]
    # The app sent no setpoint after the tick in which it saw the switch (its own log says so) ...
    msgs = list(read_messages(Path(out["log_path"]), ["/vehicle/state", "/setpoint", "/operator/event"]))
    seen = min(m.log_time_ns for m in msgs if m.topic == "/vehicle/state" and m.data["flight_mode"] == "POSCTL")
    assert max(m.log_time_ns for m in msgs if m.topic == "/setpoint") < seen
    # ... so at the sim the stream ended within a setpoint period (0.1 s) plus MAVLink transport and
    # scheduling on this loaded 2-core machine (0.3 s wall in all), and OFFBOARD was never re-entered.
    assert st["last_offboard_setpoint_s"] <= t_switch + 0.3 * SPEED, (st["last_offboard_setpoint_s"], t_switch)
    assert st["mode"] == "POSCTL"
    assert [m.data["event"] for m in msgs if m.topic == "/operator/event"] == ["takeover"]


def test_ctrl_c_hovers_then_lands_and_finalises_the_log(sim: Sim, tmp_path: Path) -> None:
    proc = mission(*connect_args(sim, tmp_path), "--policy", "oracle")
    with sim.control() as ctl:
        wait_state(ctl, lambda s: s["mode"] == "OFFBOARD" and s["relative_alt_m"] > 8, 90, "offboard flight")
        time.sleep(1.0)
        proc.send_signal(signal.SIGINT)
        out_s, err = proc.communicate(timeout=120)
        st = ctl.call({"cmd": "state"})
    out = json.loads(out_s)
    assert out["reason"] == "touchdown (shutdown)" and out["landed"], (out, err[-1500:])
    assert st["landed"] and not st["armed"]
    assert inspect(Path(out["log_path"])).finalised


def test_sigkilled_mission_leaves_a_readable_repairable_log(sim: Sim, tmp_path: Path) -> None:
    proc = mission(*connect_args(sim, tmp_path), "--policy", "oracle")
    with sim.control() as ctl:
        wait_state(ctl, lambda s: s["mode"] == "OFFBOARD", 90, "offboard flight")
        time.sleep(3.0)
        proc.kill()
        proc.wait()
        # The vehicle is not left in the app's hands: the setpoint stream stops and PX4 semantics hold.
        st = wait_state(ctl, lambda s: s["mode"] == "HOLD", 10, "offboard-loss hold")
    assert st["armed"]
    log = next(tmp_path.glob("*.mcap"))
    info = inspect(log)
    assert not info.finalised and info.truncated_note
    steps = [m.data["step"] for m in read_messages(log, ["/policy/output"])]
    assert len(steps) >= 2 and steps == list(range(steps[0], steps[0] + len(steps)))
    fixed = repair(log, tmp_path / "fixed.mcap")
    assert fixed.finalised and fixed.message_count >= info.message_count


def test_short_mission_with_the_shipped_freqnav_checkpoint(tmp_path: Path) -> None:
    # x2: the mission keeps sim time, so at x4 its 0.8 s deadline would be 0.2 s of a busy CPU's wall time.
    # The horizon ends it, and landing where it is keeps the test from waiting out a return to home.
    spec = tmp_path / "short.toml"
    spec.write_text('instruction = "land on the red truck"\nabort_action = "land"\n')
    proc = mission("land on the red truck", "--mission", str(spec), "--policy", "freqnav", "--speed", "2",
                   "--max-steps", "12", "--json", "--log-dir", str(tmp_path))
    out_s, err = proc.communicate(timeout=240)
    assert proc.returncode in (0, 1), err[-2000:]
    out = json.loads(out_s)
    assert out["steps"] >= 12 and out["path_length_m"] > 5.0, out
    outputs = [m.data for m in read_messages(Path(out["log_path"]), ["/policy/output"])]
    answered = [o for o in outputs if o["answered"]]
    assert len(answered) >= 10 and all(o["policy"] == "freqnav" for o in outputs)
    # The routed model reports which of the six frequency banks it chose, and its grounding heatmap.
    assert all(0 <= o["bank"] < 6 and o["info"]["bank_name"] for o in answered)
    assert all(len(o["heatmap"]) == 16 and len(o["heatmap"][0]) == 8 for o in answered)
