"""The fault matrix's cases, what each must end in, and the judge that reads a case's MCAP and the
vehicle's fate into a verdict (shared by the lockstep and the MAVLink cases)."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from flightapp.logs.reader import LoggedEvent, read_messages
from flightapp.logs.schema import EventKind, Topics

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


def judge(case: FaultCase, log_path: Path, phase: str, reason: str, fault_ns: int | None,
          modes_after: list[str], landed_after: bool, spec: Any, fault_seen_by_vehicle: bool = False) -> FaultOutcome:
    """Classify what happened from the MCAP and the vehicle's fate, and check the invariants.

    ``fault_ns`` is the fault's time on the log's clock (sim time in lockstep, epoch time otherwise)."""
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
        elif m.topic == Topics.EVENT:
            events.append(LoggedEvent.from_message(t, m.data))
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
    # (for a lost link only its end gets through, once the link is back). A STATUSTEXT is the autopilot's
    # own words: the simulator's say "Fault start: <kind> ..." (sim/faults.py).
    kind = case.sim_fault["kind"] if case.sim_fault is not None else None
    announced = [str(e.fields.get("status_text", "")) for e in events if e.kind == EventKind.VEHICLE_STATUS]
    said = kind is not None and any(f"{w} {kind}" in text for w in ("Fault start:", "Fault end:", "Fault:")
                                    for text in announced)
    fault_logged = (bool(faults) or fault_seen_by_vehicle or said
                    or any(e.kind == EventKind.FAULT_START for e in events))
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
