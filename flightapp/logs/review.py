"""`flightapp review FILE.mcap`: what happened in one flight, in the time a pilot has to read it.

Reads a mission log (finalised, or salvaged up to where a killed run left it) and reports the
outcome, distance/landing error, path, duration, altitude/speed/battery, the phase timeline with
its reasons, envelope interventions, operator takeovers, the landing check's refused stops (with
what it saw there), handovers and the leads followed after them, policy latency and deadline misses,
and per-topic rates with their largest gaps. ``--plot OUT.png`` draws a Flight-Review-style figure
(flightapp.logs.plot); ``--json`` prints the summary as one JSON object.

The outcome comes from ``/mission/outcome`` when the log has it; otherwise (a truncated log) it
is derived from the last vehicle state, the transitions and the scenario's ground truth.
"""

from __future__ import annotations

import itertools
import math
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.logs.reader import LoggedEvent, NotMcapError, inspect, read_messages
from flightapp.logs.schema import EventKind, Topics

if TYPE_CHECKING:
    from flightapp.logs.reader import LoggedEvent

__all__ = ["SUCCESS_RADIUS_M", "FlightData", "format_summary", "load", "summarise", "summarise_data"]

SUCCESS_RADIUS_M = 20.0  # as `flightapp mission` scores a landing
FIRST_N = 5  # how many envelope events / warnings are listed individually
_SKIP_DECODE = {"/camera/front", "/camera/down", "/tf", "/vehicle/pose", "/vehicle/gps"}


@dataclass
class FlightData:
    """Everything the review and the plot use from one log, times in seconds from ``t0_ns``."""

    path: Path
    finalised: bool
    truncated_note: str | None
    t0_ns: int
    end_ns: int
    config: dict[str, Any] | None = None
    spec: dict[str, Any] | None = None
    outcome: dict[str, Any] | None = None
    states: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    transitions: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    setpoints: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    policy: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    operator: list[tuple[float, dict[str, Any]]] = field(default_factory=list)
    events: list[tuple[float, str, str]] = field(default_factory=list)  # (t, level, text)
    typed_events: list[tuple[float, LoggedEvent]] = field(default_factory=list)  # none in older logs
    topic_times: dict[str, list[float]] = field(default_factory=dict)

    def t(self, t_ns: int) -> float:
        return (t_ns - self.t0_ns) / 1e9

    @property
    def scenario(self):  # type: ignore[no-untyped-def]
        """The sim scenario the mission flew (from /mission/config), or None (real vehicle / unreadable)."""
        d = (self.config or {}).get("scenario")
        if not d:
            return None
        try:
            from sim.scenario import scenario_from_dict  # deferred: only for simulated flights' logs

            return scenario_from_dict(d)
        except Exception:  # noqa: BLE001 - an older/newer scenario format must not stop a review
            return None

    @property
    def instruction(self) -> str | None:
        for src in (self.spec, self.outcome):
            if src and src.get("instruction"):
                return str(src["instruction"])
        return None


_LEVEL_NAMES = {0: "UNKNOWN", 1: "DEBUG", 2: "INFO", 3: "WARN", 4: "ERROR", 5: "FATAL"}


def load(path: str | Path) -> FlightData:
    """Read a log (finalised or truncated). Raises UserError for a missing or non-MCAP file."""
    path = Path(path)
    if not path.exists():
        raise UserError(f"log file not found: {path}")
    if not path.is_file():
        raise UserError(f"not a log file: {path}")
    try:
        info = inspect(path)
        msgs = list(_read(read_messages, path))
    except NotMcapError as e:
        raise UserError(str(e)) from None
    except OSError as e:
        raise UserError(f"cannot read {path}: {e.strerror or e}") from None
    if not msgs:
        raise UserError(
            f"{path} holds no messages" + (f" ({info.truncated_note})" if info.truncated_note else "")
        )
    t0 = min(t for _, t, _ in msgs)
    data = FlightData(path, info.finalised, info.truncated_note, t0, max(t for _, t, _ in msgs))
    for topic, t_ns, msg in msgs:
        t = data.t(t_ns)
        data.topic_times.setdefault(topic, []).append(t)
        if topic == "/mission/config" and data.config is None:
            data.config = msg
        elif topic == "/mission/spec" and data.spec is None:
            data.spec = msg
        elif topic == "/mission/outcome":
            data.outcome = msg
        elif topic == "/vehicle/state":
            data.states.append((t, msg))
        elif topic == "/mission/transition":
            data.transitions.append((t, msg))
        elif topic == "/setpoint":
            data.setpoints.append((t, msg))
        elif topic == "/policy/output":
            data.policy.append((t, msg))
        elif topic == "/operator/event":
            data.operator.append((t, msg))
        elif topic == "/events" and msg is not None:
            data.events.append(
                (t, _LEVEL_NAMES.get(int(getattr(msg, "level", 0)), "INFO"), str(getattr(msg, "message", "")))
            )
        elif topic == Topics.EVENT and isinstance(msg, dict):
            data.typed_events.append((t, LoggedEvent.from_message(t_ns, msg)))
    return data


def _read(read_messages, path: Path):  # type: ignore[no-untyped-def]
    """All messages as (topic, t_ns, data); image/pose payloads are not needed here (data None)."""
    for m in read_messages(path):
        yield m.topic, m.log_time_ns, (None if m.topic in _SKIP_DECODE else m.data)


# --------------------------------------------------------------------------------------------
def _finite(x: Any) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return v if math.isfinite(v) else None


def _altitude(state: dict[str, Any]) -> float | None:
    alt = _finite(state.get("relative_alt_m"))
    if alt is None:
        pos = state.get("position_ned") or []
        alt = _finite(-pos[2]) if len(pos) == 3 and pos[2] is not None else None
    return alt


def _hspeed(state: dict[str, Any]) -> float | None:
    v = state.get("velocity_ned") or []
    if len(v) < 2 or v[0] is None or v[1] is None:
        return None
    return _finite(math.hypot(v[0], v[1]))


def _target(data: FlightData) -> tuple[float, float, str] | None:
    """(north, east, description) of the target the instruction names, from the log or the scenario."""
    if data.outcome and data.outcome.get("target"):
        t = data.outcome["target"]
        return float(t["north_m"]), float(t["east_m"]), str(t.get("description", "target"))
    scenario = data.scenario
    if scenario is None:
        return None
    try:
        from sim.scenario import parse_target  # deferred: simulator code, only for simulated flights' logs

        world = scenario.world()
        colour, category = parse_target(data.instruction or scenario.instruction)
    except Exception:  # noqa: BLE001 - no target known is a valid review
        return None
    cands = [
        o
        for o in world.objects
        if (colour is None or o.colour == colour) and (category is None or o.category == category)
    ]
    best = (
        world.target if world.target is not None and world.target in cands else (cands[0] if cands else None)
    )
    return None if best is None else (best.north, best.east, best.description)


def _reason_kind(reason: str) -> str:
    """ "horizontal speed 6.41 clipped to 5.00 m/s" -> "horizontal speed # clipped to # m/s" (for counting)."""
    return re.sub(r"[-+]?\d+(?:\.\d+)?", "#", str(reason))


def _percentile(xs: list[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs), q)) if xs else None


def _round(x: float | None, nd: int = 2) -> float | None:
    return None if x is None else round(float(x), nd)


def summarise(path: str | Path) -> dict[str, Any]:
    """The review of one log as a plain (JSON-serialisable) dict. Raises UserError on a bad file."""
    return summarise_data(load(path))


def summarise_data(data: FlightData) -> dict[str, Any]:
    states = [s for _, s in data.states]
    positions = [
        s["position_ned"]
        for s in states
        if s.get("position_ned") and all(_finite(x) is not None for x in s["position_ned"])
    ]
    start_t = data.topic_times.get("/mission/spec", [0.0])[0]
    target = _target(data)

    # ---- outcome -------------------------------------------------------------------------
    path_len = float(sum(math.hypot(b[0] - a[0], b[1] - a[1]) for a, b in itertools.pairwise(positions)))
    final_pos = positions[-1] if positions else None
    dist = None
    if target is not None and final_pos is not None:
        dist = math.hypot(final_pos[0] - target[0], final_pos[1] - target[1])
    phases = [
        {
            "from": m.get("from"),
            "to": m.get("to"),
            "reason": m.get("reason"),
            "time_s": m.get("time_s"),
            "step": m.get("step"),
            "t_s": round(t - start_t, 2),
        }
        for t, m in data.transitions
    ]
    final_phase = phases[-1]["to"] if phases else (states[-1].get("phase") if states else None)
    last = states[-1] if states else {}
    if data.outcome is not None:
        o = data.outcome
        outcome = {
            "source": "logged",
            "success": bool(o.get("success")),
            "landed": bool(o.get("landed")),
            "reason": o.get("reason"),
            "final_phase": o.get("phase", final_phase),
            "distance_to_target_m": o.get("distance_to_target_m"),
            "path_length_m": o.get("path_length_m"),
            "duration_s": o.get("duration_s"),
            "steps": o.get("steps"),
            "policy_stopped": o.get("policy_stopped"),
        }
    else:
        landed = bool(states) and not last.get("in_air", True) and not last.get("armed", True)
        landed_phase = final_phase == "landed"
        success = (
            landed and landed_phase and (dist is not None and dist <= SUCCESS_RADIUS_M if target else True)
        )
        if data.finalised:
            reason = phases[-1]["reason"] if phases else "no transitions logged"
        else:
            reason = (
                f"log ends before the mission was decided (last phase {final_phase})"
                if final_phase not in ("landed", "abort", "takeover")
                else f"log ends after {final_phase}: {phases[-1]['reason'] if phases else '?'}"
            )
        duration = (data.topic_times.get("/vehicle/state", [start_t])[-1] - start_t) if states else None
        outcome = {
            "source": "derived",
            "success": bool(success),
            "landed": landed,
            "reason": reason,
            "final_phase": final_phase,
            "distance_to_target_m": _round(dist),
            "path_length_m": round(path_len, 1),
            "duration_s": _round(duration, 1),
            "steps": max((int(p.get("step") or 0) for _, p in data.policy), default=None),
            "policy_stopped": None,
        }

    # Landing error: horizontal distance from the target where the vehicle touched down.
    landing_error = None
    if target is not None and outcome["landed"] and final_pos is not None:
        landing_error = math.hypot(final_pos[0] - target[0], final_pos[1] - target[1])

    # ---- flight envelope of the vehicle --------------------------------------------------
    alts = [a for a in (_altitude(s) for s in states) if a is not None]
    speeds = [v for v in (_hspeed(s) for s in states) if v is not None]
    batt = [b for b in (_finite(s.get("battery_remaining")) for s in states) if b is not None]
    volts = [b for b in (_finite(s.get("battery_voltage_v")) for s in states) if b is not None]

    # ---- envelope interventions ------------------------------------------------------------
    env_counts = {"ok": 0, "clipped": 0, "hard_violation": 0}
    env_reasons: dict[str, int] = {}
    env_first: list[dict[str, Any]] = []
    for t, sp in data.setpoints:
        status = str(sp.get("status", "ok"))
        env_counts[status] = env_counts.get(status, 0) + 1
        if status != "ok":
            for r in sp.get("reasons") or []:
                kind = _reason_kind(r)
                env_reasons[kind] = env_reasons.get(kind, 0) + 1
            if len(env_first) < FIRST_N:
                env_first.append(
                    {
                        "t_s": round(t - start_t, 2),
                        "status": status,
                        "reasons": sp.get("reasons") or [],
                        "phase": sp.get("phase"),
                    }
                )

    # ---- the policy ------------------------------------------------------------------------
    lat = [float(p["latency_s"]) for _, p in data.policy if _finite(p.get("latency_s")) is not None]
    answered = [p for _, p in data.policy if p.get("answered")]
    misses = [
        {"t_s": round(t - start_t, 2), "step": p.get("step")} for t, p in data.policy if not p.get("answered")
    ]
    deadline = next((p.get("deadline_s") for _, p in data.policy if p.get("deadline_s") is not None), None)
    banks: dict[str, int] = {}
    for p in answered:
        if p.get("bank") is not None:
            banks[str(p["bank"])] = banks.get(str(p["bank"]), 0) + 1
    latency = {
        "n": len(lat),
        "p50": _round(_percentile(lat, 50), 6),
        "p95": _round(_percentile(lat, 95), 6),
        "max": _round(max(lat) if lat else None, 6),
        "mean": _round(float(np.mean(lat)) if lat else None, 6),
        "deadline_s": deadline,
        "deadline_misses": len(misses),
        "misses": misses[:FIRST_N],
    }

    # ---- operator --------------------------------------------------------------------------
    takeovers = [{"t_s": round(t - start_t, 2), **m} for t, m in data.operator]
    operator_transitions = [
        p for p in phases if p["to"] in ("hold", "takeover") or "operator" in str(p["reason"]).lower()
    ]

    # ---- topics ----------------------------------------------------------------------------
    topics: dict[str, dict[str, Any]] = {}
    for topic, ts in sorted(data.topic_times.items()):
        gaps = np.diff(ts) if len(ts) > 1 else np.array([])
        span = ts[-1] - ts[0] if len(ts) > 1 else 0.0
        i = int(np.argmax(gaps)) if gaps.size else None
        topics[topic] = {
            "count": len(ts),
            "rate_hz": round((len(ts) - 1) / span, 2) if span > 0 else None,
            "max_gap_s": None if i is None else round(float(gaps[i]), 3),
            "max_gap_at_s": None if i is None else round(ts[i] - start_t, 2),
        }

    warnings = [
        {"t_s": round(t - start_t, 2), "level": lvl, "text": txt}
        for t, lvl, txt in data.events
        if lvl in ("WARN", "ERROR", "FATAL")
    ]

    # the landing check's events (flightapp/flight/runner.py): refused stops, handovers, an instruction it
    # cannot judge, and the leads followed once stops have been refused
    check_kinds = (EventKind.STOP_REFUSED, EventKind.HANDOVER, EventKind.CHECK_INACTIVE)
    check_events: list[dict[str, Any]] = []
    event_counts: dict[str, int] = {}
    refused = False
    for t, e in data.typed_events:
        event_counts[str(e.kind)] = event_counts.get(str(e.kind), 0) + 1
        refused = refused or e.kind == EventKind.STOP_REFUSED
        if e.kind in check_kinds or (refused and e.kind == EventKind.LEAD_STARTED):
            check_events.append({"t_s": round(t - start_t, 2), "kind": str(e.kind), "text": e.text})

    note = None
    if not data.finalised:
        note = (
            f"log was not finalised ({data.truncated_note or 'no footer'}); reviewed up to where it ends "
            f"({data.t(data.end_ns):.1f} s after the first record)"
        )
    scenario = (data.config or {}).get("scenario") or {}
    return {
        "file": str(data.path),
        "finalised": data.finalised,
        "salvaged": not data.finalised,
        "note": note,
        "instruction": data.instruction,
        "policy": (data.config or {}).get("policy"),
        "scenario": scenario.get("name"),
        "lockstep": (data.config or {}).get("lockstep"),
        "outcome_source": outcome["source"],
        "success": outcome["success"],
        "landed": outcome["landed"],
        "reason": outcome["reason"],
        "final_phase": outcome["final_phase"],
        "steps": outcome["steps"],
        "policy_stopped": outcome["policy_stopped"],
        "distance_to_target_m": outcome["distance_to_target_m"],
        "landing_error_m": _round(landing_error),
        "target": None
        if target is None
        else {"north_m": round(target[0], 2), "east_m": round(target[1], 2), "description": target[2]},
        "final_position_ned": None if final_pos is None else [round(float(x), 2) for x in final_pos],
        "path_length_m": outcome["path_length_m"],
        "duration_s": outcome["duration_s"],
        "log_span_s": round(data.t(data.end_ns), 2),
        "max_altitude_m": _round(max(alts) if alts else None),
        "max_speed_m_s": _round(max(speeds) if speeds else None),
        "battery": {
            "start": _round(batt[0] if batt else None, 3),
            "end": _round(batt[-1] if batt else None, 3),
            "start_v": _round(volts[0] if volts else None),
            "end_v": _round(volts[-1] if volts else None),
        },
        "phases": phases,
        "envelope": {
            "setpoints": len(data.setpoints),
            "clipped": env_counts.get("clipped", 0),
            "hard_violation": env_counts.get("hard_violation", 0),
            "reasons": env_reasons,
            "first": env_first,
        },
        "takeovers": takeovers,
        "operator_transitions": operator_transitions,
        "latency": latency,
        "banks": banks,
        "warnings": {"count": len(warnings), "first": warnings[:FIRST_N]},
        "landing_check": {
            "refused": sum(e["kind"] == EventKind.STOP_REFUSED for e in check_events),
            "handovers": sum(e["kind"] == EventKind.HANDOVER for e in check_events),
            "leads": sum(e["kind"] == EventKind.LEAD_STARTED for e in check_events),
            "first": check_events[:FIRST_N],
        },
        "event_kinds": dict(sorted(event_counts.items())),
        "topics": topics,
    }


# --------------------------------------------------------------------------------------------
def _fmt(x: Any, unit: str = "", nd: int = 1) -> str:
    if x is None:
        return "n/a"
    if isinstance(x, float):
        return f"{x:.{nd}f}{unit}"
    return f"{x}{unit}"


def format_summary(s: dict[str, Any]) -> str:
    """The review as the terminal shows it (a pilot's ten-second read first, details after)."""
    lines: list[str] = []
    verdict = "SUCCESS" if s["success"] else "FAILED"
    landed = "landed" if s["landed"] else "not landed"
    derived = " (derived: no outcome record)" if s["outcome_source"] == "derived" else ""
    lines.append(f"{verdict}: {landed}, final phase {s['final_phase']}: {s['reason']}{derived}")
    if not s["finalised"]:
        lines.append(f"  NOTE: {s['note']}")
    lines.append(f'  mission   "{s["instruction"]}"  policy {s["policy"]}  scenario {s["scenario"]}')
    tgt = s["target"]["description"] if s["target"] else "target"
    lines.append(
        f"  distance  {_fmt(s['distance_to_target_m'], ' m')} from the {tgt}; "
        f"landing error {_fmt(s['landing_error_m'], ' m')}"
    )
    lines.append(
        f"  flight    {_fmt(s['duration_s'], ' s')}, path {_fmt(s['path_length_m'], ' m')}, "
        f"max alt {_fmt(s['max_altitude_m'], ' m')}, max speed {_fmt(s['max_speed_m_s'], ' m/s')}, "
        f"steps {_fmt(s['steps'])}"
    )
    b = s["battery"]
    pct = lambda v: "n/a" if v is None else f"{100 * v:.0f} %"
    lines.append(
        f"  battery   {pct(b['start'])} -> {pct(b['end'])}"
        + (f" ({b['start_v']:.2f} V -> {b['end_v']:.2f} V)" if b["start_v"] and b["end_v"] else "")
    )
    lat = s["latency"]
    ms = lambda v: "n/a" if v is None else (f"{1000 * v:.1f} ms" if v >= 0.001 else f"{1000 * v:.3f} ms")
    lines.append(
        f"  policy    latency p50 {ms(lat['p50'])}, p95 {ms(lat['p95'])}, max {ms(lat['max'])} "
        f"(deadline {ms(lat['deadline_s'])}); deadline misses {lat['deadline_misses']} of {lat['n']}"
    )
    if s["banks"]:
        lines.append("  banks     " + ", ".join(f"{k}: {v}" for k, v in sorted(s["banks"].items())))
    env = s["envelope"]
    lines.append(
        f"  envelope  {env['setpoints']} setpoints: {env['clipped']} clipped, "
        f"{env['hard_violation']} hard violations"
    )
    for e in env["first"]:
        lines.append(f"    {e['t_s']:7.1f} s  {e['status']:<14} {'; '.join(e['reasons'])}  [{e['phase']}]")
    if env["reasons"]:
        for r, n in sorted(env["reasons"].items(), key=lambda kv: -kv[1]):
            lines.append(f"    {n:>5} x  {r}")
    lines.append(f"  operator  {len(s['takeovers'])} takeover(s)")
    for e in s["takeovers"]:
        lines.append(f"    {e['t_s']:7.1f} s  {e.get('event')}: {e.get('reason')}")
    check = s["landing_check"]
    if check["first"]:
        lines.append(f"  landing   {check['refused']} stop(s) refused by the landing check, "
                     f"{check['handovers']} handover(s), {check['leads']} lead(s) followed after them")
        for e in check["first"]:
            lines.append(f"    {e['t_s']:7.1f} s  {e['text']}")
    lines.append("  phases")
    for p in s["phases"]:
        lines.append(f"    {_fmt(p['t_s'], ' s'):>9}  {p['from']:>9} -> {p['to']:<9} {p['reason']}")
    if s["warnings"]["count"]:
        lines.append(f"  warnings  {s['warnings']['count']}")
        for w in s["warnings"]["first"]:
            lines.append(f"    {w['t_s']:7.1f} s  {w['level']:<5} {w['text']}")
    lines.append("  topics    count    rate    largest gap")
    for topic, t in s["topics"].items():
        gap = "" if t["max_gap_s"] is None else f"{t['max_gap_s']:.2f} s at {t['max_gap_at_s']:.1f} s"
        lines.append(f"    {topic:<20} {t['count']:>6}  {_fmt(t['rate_hz'], ' Hz'):>9}  {gap}")
    lines.append(f"  log       {s['file']} ({'finalised' if s['finalised'] else 'salvaged, not finalised'})")
    return "\n".join(lines)
