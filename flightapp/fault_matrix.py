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

import argparse
import asyncio
import errno
import json
import math
import tempfile
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from flightapp.arguments import ArgumentParser, output_file
from flightapp.errors import UserError
from flightapp.policy import Observation, PolicyResult, PolicyUnavailable
from mission.action import Waypoint

FAULT_STEP = 5  # navigation step at which every fault starts
MAX_STEPS = 30  # navigation horizon of a case (short missions)
AFTER_S = 40.0  # sim seconds the vehicle is watched after the app ends (its own failsafes)


@dataclass(frozen=True)
class FaultCase:
    name: str
    description: str
    expected: str  # continue | hover | yield | land | return
    sim_fault: dict[str, Any] | None = None  # a sim/faults.py table, injected at FAULT_STEP
    app_fault: str | None = None  # policy_stall | policy_nan | policy_huge | policy_exception | ...
    app_fault_steps: int = 3  # how many steps an app fault lasts (0: to the end)
    react_within_s: float = 10.0  # the expected reaction must start this soon after the fault
    mavlink: bool = False  # flown through MAVSDK against the real-time SITL


CASES: tuple[FaultCase, ...] = (
    FaultCase("wind", "steady 6 m/s wind from the south", "continue", {"kind": "wind", "north_mps": 6.0}),
    FaultCase("gusts", "8 m/s gusts with moderate turbulence for 6 s", "continue",
              {"kind": "wind", "east_mps": 8.0, "turbulence": 4, "duration_s": 6.0}),
    FaultCase("gps_glitch", "position estimate jumps 25 m", "yield",
              {"kind": "gps_glitch", "offset_ned": [25.0, 0.0, 0.0]}, react_within_s=2.0),
    FaultCase("gps_loss", "GPS lost for 5 s (dead reckoning)", "continue", {"kind": "gps_loss", "duration_s": 5.0}),
    FaultCase("position_drift", "position error grows at 0.3 m/s", "continue",
              {"kind": "position_drift", "rate_ned": [0.3, 0.0, 0.0]}),
    FaultCase("motor_degraded", "one motor at 60 % thrust", "continue", {"kind": "motor", "index": 2, "health": 0.6}),
    FaultCase("motor_lost", "one motor lost (a quad cannot hold attitude on three)", "yield",
              {"kind": "motor", "index": 2, "health": 0.0}, react_within_s=2.0),
    FaultCase("battery_low", "battery sags to 15 %", "yield", {"kind": "battery", "remaining": 0.15},
              react_within_s=2.0),
    FaultCase("battery_critical", "battery sags to 5 % (autopilot lands)", "land",
              {"kind": "battery", "remaining": 0.05}, react_within_s=2.0),
    FaultCase("camera_freeze_short", "camera stream frozen for 2 s", "hover",
              {"kind": "camera_freeze", "duration_s": 2.0}, react_within_s=3.0),
    FaultCase("camera_freeze", "camera stream frozen for good", "yield", {"kind": "camera_freeze"},
              react_within_s=12.0),
    FaultCase("camera_black", "black frames for 3 s", "hover", {"kind": "camera_black", "duration_s": 3.0},
              react_within_s=2.0),
    FaultCase("pilot_switch", "RC pilot flips to POSCTL", "yield", {"kind": "pilot_switch", "mode": "POSCTL"},
              react_within_s=2.0),
    FaultCase("pilot_rtl", "RC pilot flips to RTL", "return", {"kind": "pilot_switch", "mode": "RTL"},
              react_within_s=2.0),
    FaultCase("policy_stall", "policy answers nothing for 3 steps", "hover", app_fault="policy_stall",
              react_within_s=2.0),
    FaultCase("policy_stall_long", "policy answers nothing for good", "yield", app_fault="policy_stall",
              app_fault_steps=0, react_within_s=8.0),
    FaultCase("policy_nan", "policy returns NaN waypoints for 3 steps", "hover", app_fault="policy_nan",
              react_within_s=2.0),
    FaultCase("policy_nan_long", "policy returns NaN waypoints for good", "yield", app_fault="policy_nan",
              app_fault_steps=0, react_within_s=8.0),
    FaultCase("policy_huge", "policy returns 1e6 m waypoints for 3 steps", "continue", app_fault="policy_huge"),
    FaultCase("policy_exception", "policy raises for 3 steps", "hover", app_fault="policy_exception",
              react_within_s=2.0),
    FaultCase("server_restart", "remote policy server killed, back 3 steps later", "hover",
              app_fault="server_restart", react_within_s=2.0),
    FaultCase("disk_full", "disk full while logging", "continue", app_fault="disk_full", app_fault_steps=0),
    FaultCase("link_loss", "MAVLink link lost for 3 s", "yield", {"kind": "link_loss", "duration_s": 3.0},
              react_within_s=8.0, mavlink=True),
    FaultCase("link_degrade", "150 ms latency and 20 % packet loss on the link", "continue",
              {"kind": "link_degrade", "latency_s": 0.15, "loss": 0.2}, mavlink=True),
    FaultCase("app_restart", "app SIGKILLed mid-flight and restarted", "yield", app_fault="app_restart",
              react_within_s=8.0, mavlink=True),
)


@dataclass
class FaultOutcome:
    name: str
    expected: str
    observed: str
    passed: bool
    react_s: float | None  # sim seconds from the fault to the first reaction (None: none needed)
    steps_logged: int
    steps_lost: int  # navigation steps before the fault missing from the MCAP
    envelope_ok: bool
    fault_logged: bool
    final_phase: str
    reason: str
    notes: list[str] = field(default_factory=list)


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
        from flightapp.fault_matrix_sitl import run_mavlink_case

        return run_mavlink_case(case, out_dir, seed)
    from flightapp.cameras import SimCameraSource
    from flightapp.inprocess_vehicle import InProcessVehicle
    from flightapp.mcap_log import FlightLog
    from flightapp.policies import make_policy
    from flightapp.runner import MissionRunner, RunnerConfig
    from mission.spec import MissionSpec
    from sim.scenario import default_scenario
    from sim.sitl import scenario_vehicle_kwargs
    from sim.vehicle import SimVehicle

    scenario = default_scenario()
    sim = SimVehicle(seed=seed, **scenario_vehicle_kwargs(scenario))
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
        log.event(f"fault injected: {case.name}: {case.description}", "WARN")
        log.flush()
        if case.sim_fault is not None:
            sim.inject_fault(case.sim_fault)
        if case.app_fault == "disk_full":
            disk.full = True
        if case.app_fault == "server_restart" and server is not None:
            server.stop()

    if case.app_fault == "server_restart":
        from flightapp.remote_policy import RemotePolicy

        server = _ThreadServer()
        # Lockstep runs many sim seconds per wall second: retry every step, not on a wall-clock backoff.
        inner: Any = RemotePolicy(server.url, timeout_s=2.0, backoff_s=(0.0, 0.0))
        inner.connect()
    else:
        inner = make_policy("baseline")
    policy = FaultyPolicy(inner, case, inject)
    if server is not None:
        policy.restart_server = server.start
    camera = SimCameraSource(scenario.world(), lambda: sim.pose_snapshot[:2], sim.camera_fault)
    runner = MissionRunner(InProcessVehicle(sim), camera, policy, spec, log, config=RunnerConfig(fly_abort=False))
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
        import socket

        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            self.port = int(s.getsockname()[1])
        self.url = f"ws://127.0.0.1:{self.port}"
        self._thread: Any = None
        self._loop: Any = None
        self._server: Any = None
        self.start()

    def start(self) -> None:
        import threading

        from flightapp.policy_server import PerSessionServed, PolicyServer, ServerConfig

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
def judge(case: FaultCase, log_path: Path, phase: str, reason: str, fault_ns: int | None,
          modes_after: list[str], landed_after: bool, spec: Any, fault_seen_by_vehicle: bool = False) -> FaultOutcome:
    """Classify what happened from the MCAP and the vehicle's fate, and check the invariants.

    ``fault_ns`` is the fault's time on the log's clock (sim time in lockstep, epoch time otherwise)."""
    from flightapp.mcap_read import read_messages

    outputs, transitions, setpoints, states, faults, events = [], [], [], [], [], []
    for m in read_messages(log_path):
        t = m.log_time_ns
        if m.topic == "/policy/output":
            outputs.append((t, m.data))
        elif m.topic == "/mission/transition":
            transitions.append((t, m.data))
        elif m.topic == "/setpoint":
            setpoints.append(m.data)
        elif m.topic == "/vehicle/state":
            states.append(m.data)
        elif m.topic == "/fault":
            faults.append((t, m.data))
        elif m.topic == "/events":
            events.append((t, str(getattr(m.data, "message", ""))))
    notes: list[str] = []
    if fault_ns is None and faults:
        fault_ns = faults[0][0]
    after = [(t, o) for t, o in outputs if fault_ns is not None and t >= fault_ns]
    missed = [(t, o) for t, o in after if not o.get("answered")]
    takeover = next(((t, tr) for t, tr in transitions if tr["to"] == "takeover"), None)
    resumed = bool(missed) and any(o.get("answered") and t > missed[-1][0] for t, o in after)
    if "RTL" in modes_after[1:] or (modes_after and modes_after[0] == "RTL" and takeover is not None):
        observed = "return"
    elif takeover is not None and "LAND" in modes_after:
        observed = "land"
    elif takeover is not None:
        observed = "yield"
    elif missed and (resumed or phase in ("landed", "abort")):
        observed = "hover"
    else:
        observed = "continue"
    react: float | None = None
    if fault_ns is not None:
        if observed in ("yield", "land", "return") and takeover is not None:
            react = (takeover[0] - fault_ns) / 1e9
        elif observed == "hover":
            react = (missed[0][0] - fault_ns) / 1e9
    # the log: every navigation step before the fault, and the fault itself
    logged = sorted({int(o["step"]) for _, o in outputs})
    before = sorted({int(o["step"]) for t, o in outputs if fault_ns is None or t < fault_ns})
    lost = (before[-1] - before[0] + 1 - len(before)) if before else 0
    # Lockstep cases log the injection themselves; over MAVLink the vehicle's STATUSTEXT tells the app
    # (for a lost link only its end gets through, once the link is back).
    kind = case.sim_fault["kind"] if case.sim_fault is not None else None
    fault_logged = bool(faults) or fault_seen_by_vehicle or any(
        kind is not None and any(f"{w} {kind}" in text for w in ("Fault start:", "Fault end:", "Fault:"))
        for _, text in events)
    if not fault_logged:
        notes.append("the fault is not in the log")
    lim = spec.envelope
    env_ok = True
    for sp in setpoints:
        v = sp["sent"]
        if not all(isinstance(x, (int, float)) and math.isfinite(x) for x in v.values()):
            env_ok = False
            notes.append("non-finite setpoint sent")
            break
        if (math.hypot(v["forward_m_s"], v["right_m_s"]) > lim.max_horizontal_speed_m_s + 1e-6
                or v["down_m_s"] > lim.max_descent_speed_m_s + 1e-6 or -v["down_m_s"] > lim.max_climb_speed_m_s + 1e-6
                or abs(math.degrees(v["yaw_rate_rad_s"])) > lim.max_yaw_rate_deg_s + 1e-6):
            env_ok = False
            notes.append(f"setpoint outside the limits: {v}")
            break
    for st in states:
        p = st.get("position_ned")
        if p is not None and (-p[2] > lim.ceiling_m + lim.ceiling_hard_margin_m
                              or math.hypot(p[0], p[1]) > lim.geofence_radius_m):
            env_ok = False
            notes.append(f"vehicle outside the envelope at {p}")
            break
    react_ok = observed == "continue" or (react is not None and react <= case.react_within_s)
    if not react_ok:
        notes.append(f"reaction after {react} s (bound {case.react_within_s} s)")
    if observed != case.expected:
        notes.append(f"ended {phase}: {reason}")
    passed = observed == case.expected and react_ok and env_ok and lost == 0 and fault_logged
    return FaultOutcome(case.name, case.expected, observed, passed, None if react is None else round(react, 2),
                        len(logged), lost, env_ok, fault_logged, phase, reason, notes)


# -- the matrix and its CLI ---------------------------------------------------------------------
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


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp faults", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", metavar="FILE", type=output_file, help="also write the outcomes as JSON")
    p.add_argument("--only", nargs="+", metavar="FAULT", help="run only these cases")
    p.add_argument("--no-mavlink", action="store_true", help="skip the real-time MAVLink cases")
    p.add_argument("--log-dir", help="keep each case's MCAP here (default: a temporary directory)")
    a = p.parse_args(argv)
    names = {c.name for c in CASES}
    if a.only:
        unknown = [n for n in a.only if n not in names]
        if unknown:
            raise UserError(f"unknown fault {unknown[0]!r} (choose from {', '.join(sorted(names))})")
    cases = [c for c in CASES if (not a.only or c.name in a.only) and not (a.no_mavlink and c.mavlink)]
    with tempfile.TemporaryDirectory() as tmp:
        out_dir = Path(a.log_dir) if a.log_dir else Path(tmp)
        out_dir.mkdir(parents=True, exist_ok=True)
        print(f"fault matrix: {len(cases)} cases")
        outcomes = run_matrix(cases, out_dir)
    print(format_table(outcomes))
    if a.json:
        Path(a.json).write_text(json.dumps([asdict(o) for o in outcomes], indent=1, default=float))
    return 0 if all(o.passed for o in outcomes) else 1
