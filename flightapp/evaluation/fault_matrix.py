"""`flightapp faults`: the fault-injection matrix. One short seeded mission per fault, and a verdict.

Each case flies the default red-truck mission with the classical baseline, injects one fault at a
fixed navigation step, and judges what happened against what a safe app must do:

  continue  the mission goes on (the fault is within what the vehicle and app absorb)
  hover     the app holds position while the fault lasts, then goes on
  yield     the app hovers, then stops commanding and leaves the vehicle to the operator
  land      the vehicle lands (its own failsafe), and the app does not fight it
  return    the vehicle returns to launch (its own failsafe), and the app does not fight it

For every case it also checks that no setpoint left the envelope's limits, that the vehicle stayed
inside the ceiling and geofence, and that the MCAP holds every navigation step up to the fault and
the fault itself. Most cases run the in-process simulator in lockstep (faster than real time,
deterministic); the ones about the MAVLink link itself (link loss, a degraded link, the app killed and
restarted) fly the SITL through MAVSDK in real time.
"""

from __future__ import annotations

import asyncio
import errno
import json
import math
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any

from flightapp.common.net import free_port
from flightapp.evaluation.fault_cases import (
    AFTER_S,
    CASES,
    FAULT_STEP,
    MAX_STEPS,
    FaultCase,
    FaultOutcome,
    judge,
)
from flightapp.evaluation.fault_matrix_sitl import run_mavlink_case
from flightapp.flight.runner import MissionRunner, RunnerConfig
from flightapp.logs.schema import EventKind
from flightapp.logs.writer import FlightLog
from flightapp.policies.protocol import Observation, PolicyResult, PolicyUnavailable
from flightapp.policies.registry import make_policy
from flightapp.serving.client import RemotePolicy
from flightapp.serving.server import PerSessionServed, PolicyServer, ServerConfig
from flightapp.sitl.episodes import lockstep_world
from mission.action import Waypoint
from mission.spec import MissionSpec
from sim.scenario import default_scenario


# -- app-side faults ----------------------------------------------------------------------------
class FaultyPolicy:
    """Wraps the policy; at FAULT_STEP injects the case's fault (sim or app side) and logs it."""

    def __init__(self, inner: Any, case: FaultCase, on_fault: Callable[[], None]) -> None:
        self.inner = inner
        self.name = getattr(inner, "name", "policy")
        self.case = case
        self._on_fault = on_fault
        self._first_step: int | None = None
        self.fault_step: int | None = None
        self.restart_server: Callable[[], None] | None = None  # server_restart: brings the server back

    def reset(self, instruction: str) -> None:
        self.inner.reset(instruction)

    def predict(self, obs: Observation) -> PolicyResult:
        if self._first_step is None:
            self._first_step = obs.step
        nav = obs.step - self._first_step
        if self.fault_step is None and nav >= FAULT_STEP:
            self.fault_step = obs.step
            self._on_fault()
        active = self.fault_step is not None and (
            self.case.app_fault_steps == 0 or obs.step < self.fault_step + self.case.app_fault_steps)
        kind = self.case.app_fault
        if kind == "server_restart" and self.restart_server is not None and self.fault_step is not None:
            if obs.step == self.fault_step + self.case.app_fault_steps:
                self.restart_server()
        if active and kind == "policy_stall":
            raise PolicyUnavailable("injected: policy stalled past its deadline")
        if active and kind == "policy_exception":
            raise RuntimeError("injected policy failure")
        res = self.inner.predict(obs)
        if active and kind == "policy_nan":
            return PolicyResult(Waypoint(math.nan, math.nan, math.inf), math.nan, False)
        if active and kind == "policy_huge":
            return PolicyResult(Waypoint(1e6, -1e6, 1e6), 0.0, False)
        return res


class FillingDisk:
    """A file object that fails with ENOSPC once ``full`` is set (a disk filling up mid-flight)."""

    def __init__(self, path: Path) -> None:
        self._f = path.open("wb")
        self.full = False

    def write(self, data: bytes) -> int:
        if self.full:
            raise OSError(errno.ENOSPC, "No space left on device")
        return self._f.write(data)

    def __getattr__(self, name: str) -> Any:
        return getattr(self._f, name)


# -- one lockstep case --------------------------------------------------------------------------
def run_case(case: FaultCase, out_dir: Path, seed: int = 0) -> FaultOutcome:
    """Fly one case (lockstep, in process) and judge it."""
    if case.mavlink:
        return run_mavlink_case(case, out_dir, seed)

    scenario = default_scenario()
    sitl = lockstep_world(scenario, seed)
    sim = sitl.sim
    rt = scenario.rough_target
    spec = MissionSpec.from_dict({"instruction": scenario.instruction, "timeouts": {"max_steps": MAX_STEPS},
                                  **({"rough_target": {"north_m": rt.north_m, "east_m": rt.east_m,
                                                       "radius_m": rt.radius_m}} if rt else {})})
    path = out_dir / f"{case.name}.mcap"
    disk = FillingDisk(path)
    log = FlightLog(path, disk)  # type: ignore[arg-type]
    fault_time: list[float] = []
    server = None

    def inject() -> None:
        fault_time.append(sim.time_s)
        log.json("/fault", {"case": case.name, "description": case.description, "time_s": sim.time_s,
                            "sim_fault": case.sim_fault, "app_fault": case.app_fault})
        log.event(EventKind.FAULT_START, f"fault injected: {case.name}: {case.description}", "WARN",
                  case=case.name, description=case.description)
        log.flush()
        if case.sim_fault is not None:
            sim.inject_fault(case.sim_fault)
        if case.app_fault == "disk_full":
            disk.full = True
        if case.app_fault == "server_restart" and server is not None:
            server.stop()

    if case.app_fault == "server_restart":
        server = _ThreadServer()
        # Lockstep runs many sim seconds per wall second: retry every step, not on a wall-clock backoff.
        inner: Any = RemotePolicy(server.url, timeout_s=2.0, backoff_s=(0.0, 0.0))
        inner.connect()
    else:
        inner = make_policy("baseline")
    policy = FaultyPolicy(inner, case, inject)
    if server is not None:
        policy.restart_server = server.start
    runner = MissionRunner(sitl.vehicle, sitl.camera, policy, spec, log, config=RunnerConfig(fly_abort=False))
    try:
        result = asyncio.run(runner.run())
    finally:
        if server is not None:
            server.stop()
        if hasattr(inner, "close"):
            inner.close()
    # The app has ended (or yielded); the vehicle flies on under its own autopilot.
    modes_after = _watch_after(sim, AFTER_S)
    log.close()
    return judge(case, path, result.outcome.phase.value, result.reason, None, modes_after, sim.state().landed, spec)


def _watch_after(sim: Any, seconds: float) -> list[str]:
    modes = [sim.state().mode.name]
    end = sim.time_s + seconds
    while sim.time_s < end and not (sim.state().landed and not sim.state().armed):
        sim.run_for(0.5)
        if sim.state().mode.name != modes[-1]:
            modes.append(sim.state().mode.name)
    return modes


class _ThreadServer:
    """`flightapp serve` (baseline) on loopback in a thread, stoppable and restartable on its port."""

    def __init__(self) -> None:
        self.port = free_port()
        self.url = f"ws://127.0.0.1:{self.port}"
        self._thread: Any = None
        self._loop: Any = None
        self._server: Any = None
        self.start()

    def start(self) -> None:
        if self._thread is not None:
            return
        ready = threading.Event()
        loop = asyncio.new_event_loop()
        server = PolicyServer(PerSessionServed("baseline"), ServerConfig(port=self.port))

        def run() -> None:
            asyncio.set_event_loop(loop)
            loop.run_until_complete(server.start())
            ready.set()
            loop.run_forever()

        self._loop, self._server = loop, server
        self._thread = threading.Thread(target=run, daemon=True)
        self._thread.start()
        ready.wait(10)

    def stop(self) -> None:
        if self._thread is None:
            return
        asyncio.run_coroutine_threadsafe(self._server.close(), self._loop).result(10)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(10)
        self._thread = None


# -- judging ------------------------------------------------------------------------------------
def run_matrix(cases: list[FaultCase], out_dir: Path, progress: bool = True) -> list[FaultOutcome]:
    outcomes = []
    for case in cases:
        t0 = time.perf_counter()
        try:
            outcome = run_case(case, out_dir)
        except Exception as e:  # one broken case must not hide the others' results
            outcome = FaultOutcome(case.name, case.expected, "error", False, None, 0, 0, False, False, "-",
                                   f"{type(e).__name__}: {e}")
        outcomes.append(outcome)
        if progress:
            print(f"  {case.name:20s} {outcome.observed:9s} {'ok' if outcome.passed else 'FAIL'}  "
                  f"({time.perf_counter() - t0:.1f} s)", flush=True)
    return outcomes


def format_table(outcomes: list[FaultOutcome]) -> str:
    head = f"{'fault':20s} {'expected':9s} {'observed':9s} {'react s':>7s} {'lost':>4s} {'env':>4s}  result"
    lines = [head, "-" * len(head)]
    for o in outcomes:
        react = "-" if o.react_s is None else f"{o.react_s:.1f}"
        lines.append(f"{o.name:20s} {o.expected:9s} {o.observed:9s} {react:>7s} {o.steps_lost:>4d} "
                     f"{'ok' if o.envelope_ok else 'OUT':>4s}  {'pass' if o.passed else 'FAIL'}"
                     + (f"  ({'; '.join(o.notes)})" if o.notes else ""))
    passed = sum(o.passed for o in outcomes)
    lines.append(f"{passed}/{len(outcomes)} faults survived as expected")
    return "\n".join(lines)


def run(only: list[str] | None = None, no_mavlink: bool = False, log_dir: str | None = None,
        json_path: str | None = None) -> int:
    """Fly the cases (those named in ``only``; without the MAVLink ones if ``no_mavlink``), print the
    table and, given ``json_path``, write the outcomes there; 0 when every case passed, else 1."""
    cases = [c for c in CASES if (not only or c.name in only) and not (no_mavlink and c.mavlink)]
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(log_dir) if log_dir else Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        print(f"fault matrix: {len(cases)} cases")
        outcomes = run_matrix(cases, out_dir)
    print(format_table(outcomes))
    if json_path:
        Path(json_path).write_text(json.dumps([asdict(o) for o in outcomes], indent=1, default=float))
    return 0 if all(o.passed for o in outcomes) else 1
