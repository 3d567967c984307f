"""The fault matrix's MAVLink cases: `flightapp sim` and `flightapp mission --connect` as separate
processes on loopback, faults injected over the sim's control port (or by killing the app)."""

from __future__ import annotations

import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from flightapp.common.net import free_port
from flightapp.evaluation.fault_cases import AFTER_S, FAULT_STEP, MAX_STEPS, FaultCase, FaultOutcome, judge
from flightapp.logs.reader import inspect, read_messages
from mission.spec import MissionSpec
from sim.control_port import ControlClient
from sim.scenario import SCENARIO_DIR

REPO = Path(__file__).resolve().parents[2]
SPEED = 4.0
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}


def _wait(ctl: Any, pred: Any, timeout_s: float) -> dict[str, Any]:
    deadline = time.monotonic() + timeout_s
    while True:
        st = ctl.call({"cmd": "state"})
        if pred(st):
            return st
        if time.monotonic() > deadline:
            raise TimeoutError(f"vehicle never reached the expected state (last mode {st.get('mode')})")
        time.sleep(0.05)


def run_mavlink_case(case: FaultCase, out_dir: Path, seed: int = 0) -> FaultOutcome:
    """Fly one MAVLink case in real time (x4) and judge it like the lockstep ones."""
    scenario = str(SCENARIO_DIR / "red_truck.json")
    mav, ctl_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_STREAM)
    sim = subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "sim", "--scenario", scenario, "--speed", str(SPEED),
                            "--port", str(mav), "--bind-port", "0", "--qgc-port", "0", "--control-port", str(ctl_port),
                            "--seed", str(seed)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                           cwd=REPO, env=ENV)
    log_dir = out_dir / case.name
    # The baseline, as in the lockstep cases: these cases test the link and the app, not a policy.
    args = [sys.executable, "-m", "flightapp.cli.main", "mission", "land on the red truck", "--policy", "baseline",
            "--connect", f"udpin://127.0.0.1:{mav}", "--scenario", scenario, "--sim-control", str(ctl_port), "--json",
            "--log-dir", str(log_dir), "--max-steps", str(MAX_STEPS)]
    apps: list[subprocess.Popen[str]] = []
    try:
        line = sim.stdout.readline() if sim.stdout else ""
        if "SITL up" not in line:
            raise RuntimeError(f"SITL did not start: {line}")
        ctl = ControlClient(ctl_port)
        apps.append(subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                                     env=ENV))
        st = _wait(ctl, lambda s: s["mode"] == "OFFBOARD", 120)
        t_offboard = st["time_s"]
        # FAULT_STEP navigation steps in, as in the lockstep cases: an app given --connect does not know
        # the sim's speed and steps on the wall clock, one step a wall second, SPEED sim seconds.
        _wait(ctl, lambda s: s["time_s"] >= t_offboard + FAULT_STEP * SPEED, 60)
        fault_ns = time.time_ns()
        if case.app_fault == "app_restart":
            return _app_restart(case, ctl, apps, args, log_dir, fault_ns)
        reply = ctl.call({"cmd": "fault", "fault": case.sim_fault})
        if not reply.get("ok"):
            raise RuntimeError(f"fault refused: {reply}")
        out_s, _ = apps[0].communicate(timeout=240)
        out = json.loads(out_s)
        modes = _modes_after(ctl, AFTER_S / SPEED)
        return judge(case, Path(out["log_path"]), out["phase"], out["reason"], fault_ns, modes,
                     ctl.call({"cmd": "state"})["landed"], MissionSpec(out["instruction"]))
    finally:
        for p in apps:
            p.kill()
        sim.send_signal(signal.SIGINT)
        try:
            sim.wait(10)
        except subprocess.TimeoutExpired:
            sim.kill()


def _modes_after(ctl: Any, wall_s: float) -> list[str]:
    modes = [ctl.call({"cmd": "state"})["mode"]]
    end = time.monotonic() + wall_s
    while time.monotonic() < end:
        st = ctl.call({"cmd": "state"})
        if st["mode"] != modes[-1]:
            modes.append(st["mode"])
        if st["landed"] and not st["armed"]:
            break
        time.sleep(0.1)
    return modes


def _app_restart(case: FaultCase, ctl: Any, apps: list[subprocess.Popen[str]], args: list[str], log_dir: Path,
                 fault_ns: int) -> FaultOutcome:
    """SIGKILL the app mid-flight, start it again, and check it leaves the vehicle alone."""
    apps[0].send_signal(signal.SIGKILL)
    apps[0].wait(10)
    t_kill = ctl.call({"cmd": "state"})["time_s"]
    held = _wait(ctl, lambda s: s["mode"] != "OFFBOARD", 30)  # the autopilot's offboard-loss failsafe
    react = (held["time_s"] - t_kill) / SPEED
    first_log = next(log_dir.glob("*.mcap"))
    before = {int(m.data["step"]) for m in read_messages(first_log, ["/policy/output"])}
    lost = (max(before) - min(before) + 1 - len(before)) if before else 0
    last_sp = ctl.call({"cmd": "state"})["last_offboard_setpoint_s"]
    apps.append(subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV))
    out_s, err = apps[1].communicate(timeout=120)
    out = json.loads(out_s)
    st = ctl.call({"cmd": "state"})
    notes = []
    took_control = st["mode"] == "OFFBOARD" or st["last_offboard_setpoint_s"] != last_sp
    if took_control:
        notes.append("the restarted app took control")
    refused = "already airborne" in out["reason"]
    observed = "yield" if refused and not took_control else "continue"
    readable = inspect(first_log).message_count > 0
    if not readable:
        notes.append("the killed app's log is unreadable")
    passed = observed == case.expected and react <= case.react_within_s and lost == 0 and readable
    return FaultOutcome(case.name, case.expected, observed, passed, round(react, 2), len(before), lost, True,
                        refused, out["phase"], out["reason"], notes)
