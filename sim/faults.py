"""Fault injection for the SITL: typed fault descriptions, their strict parser, and a time schedule.

A fault is a table with a `kind`, the sim time it starts (`at_s`, default 0) and an optional
`duration_s` (absent: until the end of the run), plus the kind's own keys:

    wind            north_mps, east_mps, down_mps (m/s, default 0), turbulence (0 off .. 7, JSBSim's
                    MIL-F-8785C severity; ~3 light). A gust is a wind fault with a short duration.
    gps_glitch      offset_ned [n, e, d] m: the position estimate jumps by it
    gps_loss        no GPS: the estimate dead-reckons on velocity, arming is refused
    position_drift  rate_ned [n, e, d] m/s: the position error grows by rate * (t - at_s)
    motor           index 0..3 (PX4 quad-X order), health 0..1 (thrust multiplier; 0 = motor lost)
    battery         remaining 0..1: the pack sags to this charge at at_s (once; no duration_s)
    link_loss       no MAVLink packets either way
    link_degrade    latency_s (0..10 s, both ways), loss 0..1 (drop probability, both ways)
    camera_freeze   the camera stub repeats its last frames
    camera_black    the camera stub returns black frames
    pilot_switch    mode (POSCTL, HOLD, ALTCTL, LAND or RTL): the RC pilot flips the switch at at_s (once)

`parse_faults` turns a list of such tables (a scenario's `faults`) into frozen dataclasses and raises
`FaultError` with a one-line message for anything else. `FaultSchedule` answers, for a sim time,
which faults are active and what they do, and applies that to a `SimVehicle` (sim/vehicle.py).
"""

from __future__ import annotations

import math
import reprlib
from collections.abc import Callable, Iterable, Mapping
from dataclasses import MISSING, asdict, dataclass, field, fields, replace
from typing import Any, ClassVar, NamedTuple

from sim.dynamics import Environment
from sim.state import FlightMode

# Modes the simulated RC pilot's switch has (sim/vehicle.py PILOT_MODES).
PILOT_SWITCH_MODES = ("POSCTL", "HOLD", "ALTCTL", "LAND", "RTL")
MAX_TIME_S = 1e7  # ~4 months of sim time: anything later is a typo, not a plan
NOMINAL_MOTOR_HEALTH = (1.0, 1.0, 1.0, 1.0)


class FaultError(ValueError):
    """A fault table or value is invalid; the message is one line saying what and where."""


# ---------------------------------------------------------------------------------------------
# Value checks: each takes (name, value) and returns the normalised value or raises FaultError.

_repr = reprlib.Repr()
_repr.maxlevel = 1
_repr.maxdict = _repr.maxlist = _repr.maxtuple = 3
_repr.maxstring = _repr.maxother = 30
_repr.maxlong = 20


def _short(value: Any) -> str:
    """A bounded, one-line repr for error messages (inputs may be huge or deeply nested)."""
    try:
        return _repr.repr(value)
    except (ValueError, RecursionError):  # e.g. ints too long for str() in Python 3.11+
        return f"<{type(value).__name__}>"


def _as_float(name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise FaultError(f"{name} must be a number, got {_short(value)}")
    try:
        x = float(value)
    except OverflowError:  # an int beyond float range
        raise FaultError(f"{name} is out of range") from None
    if not math.isfinite(x):
        raise FaultError(f"{name} must be finite, got {x}")
    return x


def _number(lo: float, hi: float, unit: str = "") -> Callable[[str, Any], float]:
    def check(name: str, value: Any) -> float:
        x = _as_float(name, value)
        if not lo <= x <= hi:
            raise FaultError(f"{name} must be in [{lo:g}, {hi:g}]{unit}, got {x:g}")
        return x

    return check


def _integer(lo: int, hi: int) -> Callable[[str, Any], int]:
    def check(name: str, value: Any) -> int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise FaultError(f"{name} must be an integer, got {_short(value)}")
        if not lo <= value <= hi:
            raise FaultError(f"{name} must be in [{lo}, {hi}], got {_short(value)}")
        return value

    return check


def _vector3(limit: float, unit: str) -> Callable[[str, Any], tuple[float, float, float]]:
    def check(name: str, value: Any) -> tuple[float, float, float]:
        if not isinstance(value, (list, tuple)) or len(value) != 3:
            raise FaultError(f"{name} must be a list of 3 numbers [north, east, down], got {_short(value)}")
        xs = tuple(_as_float(f"{name}[{i}]", v) for i, v in enumerate(value))
        for i, x in enumerate(xs):
            if abs(x) > limit:
                raise FaultError(f"{name}[{i}] must be within +-{limit:g}{unit}, got {x:g}")
        return xs[0], xs[1], xs[2]

    return check


def _mode(name: str, value: Any) -> str:
    if not isinstance(value, str) or value.upper() not in PILOT_SWITCH_MODES:
        raise FaultError(f"{name} must be one of {', '.join(PILOT_SWITCH_MODES)}, got {_short(value)}")
    return value.upper()


def _checked(default: Any, check: Callable[[str, Any], Any]) -> Any:
    """A dataclass field whose value `Fault.__post_init__` runs through `check`."""
    return field(default=default, metadata={"check": check})


# ---------------------------------------------------------------------------------------------
# The faults


@dataclass(frozen=True, kw_only=True)
class Fault:
    """What every fault has: when it starts (sim seconds) and how long it lasts (None: to the end)."""

    kind: ClassVar[str] = ""
    one_shot: ClassVar[bool] = False  # happens once at at_s (an event, not a condition)

    at_s: float = _checked(0.0, _number(0.0, MAX_TIME_S, " s"))
    duration_s: float | None = None

    def __post_init__(self) -> None:
        for f in fields(self):
            check = f.metadata.get("check")
            if check is not None:
                # Frozen: normalise (int -> float, list -> tuple) through object.__setattr__.
                object.__setattr__(self, f.name, check(f"{self.kind}.{f.name}", getattr(self, f.name)))
        if self.duration_s is not None:
            if self.one_shot:
                raise FaultError(f"{self.kind}.duration_s is not allowed: it happens once, at at_s")
            d = _as_float(f"{self.kind}.duration_s", self.duration_s)
            if not 0.0 < d <= MAX_TIME_S:
                raise FaultError(f"{self.kind}.duration_s must be in (0, {MAX_TIME_S:g}] s, got {d:g}")
            object.__setattr__(self, "duration_s", d)

    @property
    def end_s(self) -> float:
        """When the fault stops (inf: never)."""
        return math.inf if self.duration_s is None else self.at_s + self.duration_s

    def active(self, t: float) -> bool:
        """Whether this (lasting) fault is in effect at sim time t; one-shot faults never are."""
        return not self.one_shot and self.at_s <= t < self.end_s

    def to_dict(self) -> dict[str, Any]:
        """The fault in file form (duration_s omitted when None, so TOML can hold it)."""
        d: dict[str, Any] = {"kind": self.kind}
        for k, v in asdict(self).items():
            if v is None:
                continue
            d[k] = list(v) if isinstance(v, tuple) else v
        return d

    def describe(self) -> str:
        """One line for STATUSTEXT and logs, e.g. 'motor index=2 health=0.6 for 5 s'."""
        parts = [self.kind]
        for f in fields(self):
            if f.name in ("at_s", "duration_s"):
                continue
            v = getattr(self, f.name)
            if isinstance(v, tuple):
                v = "[" + ",".join(f"{x:g}" for x in v) + "]"
            elif isinstance(v, float):
                v = f"{v:g}"
            parts.append(f"{f.name}={v}")
        if self.duration_s is not None:
            parts.append(f"for {self.duration_s:g} s")
        return " ".join(parts)


@dataclass(frozen=True, kw_only=True)
class WindFault(Fault):
    kind: ClassVar[str] = "wind"
    north_mps: float = _checked(0.0, _number(-50.0, 50.0, " m/s"))
    east_mps: float = _checked(0.0, _number(-50.0, 50.0, " m/s"))
    down_mps: float = _checked(0.0, _number(-20.0, 20.0, " m/s"))
    turbulence: float = _checked(0.0, _number(0.0, 7.0))


@dataclass(frozen=True, kw_only=True)
class GpsGlitchFault(Fault):
    kind: ClassVar[str] = "gps_glitch"
    offset_ned: tuple[float, float, float] = _checked(MISSING, _vector3(10_000.0, " m"))


@dataclass(frozen=True, kw_only=True)
class GpsLossFault(Fault):
    kind: ClassVar[str] = "gps_loss"


@dataclass(frozen=True, kw_only=True)
class PositionDriftFault(Fault):
    kind: ClassVar[str] = "position_drift"
    rate_ned: tuple[float, float, float] = _checked(MISSING, _vector3(50.0, " m/s"))


@dataclass(frozen=True, kw_only=True)
class MotorFault(Fault):
    kind: ClassVar[str] = "motor"
    index: int = _checked(MISSING, _integer(0, 3))
    health: float = _checked(MISSING, _number(0.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class BatteryFault(Fault):
    kind: ClassVar[str] = "battery"
    one_shot: ClassVar[bool] = True
    remaining: float = _checked(MISSING, _number(0.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class LinkLossFault(Fault):
    kind: ClassVar[str] = "link_loss"


@dataclass(frozen=True, kw_only=True)
class LinkDegradeFault(Fault):
    kind: ClassVar[str] = "link_degrade"
    latency_s: float = _checked(0.0, _number(0.0, 10.0, " s"))
    loss: float = _checked(0.0, _number(0.0, 1.0))


@dataclass(frozen=True, kw_only=True)
class CameraFreezeFault(Fault):
    kind: ClassVar[str] = "camera_freeze"


@dataclass(frozen=True, kw_only=True)
class CameraBlackFault(Fault):
    kind: ClassVar[str] = "camera_black"


@dataclass(frozen=True, kw_only=True)
class PilotSwitchFault(Fault):
    kind: ClassVar[str] = "pilot_switch"
    one_shot: ClassVar[bool] = True
    mode: str = _checked(MISSING, _mode)


KINDS: dict[str, type[Fault]] = {
    cls.kind: cls
    for cls in (
        WindFault, GpsGlitchFault, GpsLossFault, PositionDriftFault, MotorFault, BatteryFault,
        LinkLossFault, LinkDegradeFault, CameraFreezeFault, CameraBlackFault, PilotSwitchFault,
    )
}


# ---------------------------------------------------------------------------------------------
# Parsing


def parse_fault(table: Any) -> Fault:
    """One fault from its table form; raises FaultError (and nothing else) for any bad input."""
    if isinstance(table, Fault):
        return table
    if not isinstance(table, Mapping):
        raise FaultError(f"a fault must be a table with a 'kind', got {_short(table)}")
    kind = table.get("kind")
    if not isinstance(kind, str) or kind not in KINDS:
        raise FaultError(f"unknown fault kind {_short(kind)}; expected one of {', '.join(KINDS)}")
    cls = KINDS[kind]
    names = [f.name for f in fields(cls)]
    for key in table:
        if key != "kind" and key not in names:
            raise FaultError(f"{kind}: unknown key {_short(key)}; expected {', '.join(names)}")
    for f in fields(cls):
        if f.default is MISSING and f.name not in table:
            raise FaultError(f"{kind}: missing key {f.name!r}")
    kw = {k: v for k, v in table.items() if k != "kind"}
    if kw.get("duration_s", 0.0) is None:
        del kw["duration_s"]  # JSON null: no end, same as leaving it out
    return cls(**kw)


def parse_faults(data: Any) -> tuple[Fault, ...]:
    """A scenario's `faults`: a list of fault tables (an empty table or None mean none).

    Raises FaultError with a one-line message naming the entry for any invalid input.
    """
    if data is None or (isinstance(data, Mapping) and len(data) == 0):
        return ()
    if not isinstance(data, (list, tuple)):
        raise FaultError(f"faults must be a list of fault tables, got {_short(data)}")
    out = []
    for i, table in enumerate(data):
        try:
            out.append(parse_fault(table))
        except FaultError as exc:
            raise FaultError(f"faults[{i}]: {exc}") from None
    return tuple(out)


# ---------------------------------------------------------------------------------------------
# Schedule


class LinkState(NamedTuple):
    """What the MAVLink link suffers at one instant."""

    down: bool
    latency_s: float
    loss: float


@dataclass(frozen=True)
class FaultEffects:
    """The vehicle-side knobs at one instant; `wind` None means no wind fault is active."""

    wind: Environment | None = None
    gps_offset_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    gps_lost: bool = False
    motor_health: tuple[float, float, float, float] = NOMINAL_MOTOR_HEALTH


@dataclass(frozen=True)
class FaultEvent:
    """A fault starting or ending (or a one-shot fault happening), for STATUSTEXT and logs."""

    time_s: float
    phase: str  # "start" or "end"
    fault: Fault
    text: str


@dataclass
class _Entry:
    fault: Fault
    started: bool = False
    ended: bool = False


class FaultSchedule:
    """Faults on a sim-time line. Call `apply(vehicle, t)` every control tick; the link and camera
    layers ask `link_state(t)` / `camera_state(t)`. Overlapping faults combine: winds add (the
    strongest turbulence wins), GPS offsets add, motor healths multiply, link losses compound."""

    def __init__(self, faults: Iterable[Fault] = ()) -> None:
        self._entries: list[_Entry] = [_Entry(parse_fault(f)) for f in faults]
        self._applied = FaultEffects()
        self._base_environment: Environment | None = None

    def __len__(self) -> int:
        return len(self._entries)

    @property
    def faults(self) -> tuple[Fault, ...]:
        return tuple(e.fault for e in self._entries)

    def add(self, fault: Fault) -> None:
        """Schedule one more fault (its at_s is absolute sim time)."""
        self._entries.append(_Entry(parse_fault(fault)))

    def clear(self, t: float) -> list[FaultEvent]:
        """Drop every fault; returns an end event for each one that was in effect."""
        events = [
            FaultEvent(t, "end", e.fault, f"Fault cleared: {e.fault.describe()}")
            for e in self._entries
            if e.started and not e.ended and not e.fault.one_shot
        ]
        self._entries = []
        return events

    def active(self, t: float) -> tuple[Fault, ...]:
        """The lasting faults in effect at sim time t."""
        return tuple(e.fault for e in self._entries if e.fault.active(t))

    def update(self, t: float) -> list[FaultEvent]:
        """Start and end events since the previous call, in time order."""
        events = []
        for e in self._entries:
            f = e.fault
            if not e.started and t >= f.at_s:
                e.started = True
                text = f"Fault: {f.describe()}" if f.one_shot else f"Fault start: {f.describe()}"
                events.append(FaultEvent(f.at_s, "start", f, text))
                e.ended = f.one_shot
            if e.started and not e.ended and t >= f.end_s:
                e.ended = True
                events.append(FaultEvent(f.end_s, "end", f, f"Fault end: {f.describe()}"))
        events.sort(key=lambda ev: ev.time_s)
        return events

    def effects(self, t: float) -> FaultEffects:
        """What the lasting faults do to the vehicle at sim time t."""
        wind: list[float] | None = None
        turbulence = 0.0
        offset = [0.0, 0.0, 0.0]
        gps_lost = False
        health = list(NOMINAL_MOTOR_HEALTH)
        for f in self.active(t):
            if isinstance(f, WindFault):
                wind = wind or [0.0, 0.0, 0.0]
                wind = [wind[0] + f.north_mps, wind[1] + f.east_mps, wind[2] + f.down_mps]
                turbulence = max(turbulence, f.turbulence)
            elif isinstance(f, GpsGlitchFault):
                offset = [a + b for a, b in zip(offset, f.offset_ned)]
            elif isinstance(f, PositionDriftFault):
                offset = [a + r * (t - f.at_s) for a, r in zip(offset, f.rate_ned)]
            elif isinstance(f, GpsLossFault):
                gps_lost = True
            elif isinstance(f, MotorFault):
                health[f.index] *= f.health
        env = None if wind is None else Environment((wind[0], wind[1], wind[2]), turbulence)
        return FaultEffects(env, (offset[0], offset[1], offset[2]), gps_lost,
                            (health[0], health[1], health[2], health[3]))

    def link_state(self, t: float) -> LinkState:
        """The MAVLink link at sim time t: down, one-way latency (longest wins), drop probability."""
        down = False
        latency = 0.0
        keep = 1.0
        for f in self.active(t):
            if isinstance(f, LinkLossFault):
                down = True
            elif isinstance(f, LinkDegradeFault):
                latency = max(latency, f.latency_s)
                keep *= 1.0 - f.loss
        return LinkState(down, latency, 1.0 - keep)

    def camera_state(self, t: float) -> str | None:
        """None, "freeze" or "black" (black wins when both are active)."""
        kinds = {f.kind for f in self.active(t)}
        if "camera_black" in kinds:
            return "black"
        if "camera_freeze" in kinds:
            return "freeze"
        return None

    def apply(self, vehicle: Any, t: float) -> list[FaultEvent]:
        """Bring `vehicle` (a SimVehicle) in line with the faults at sim time t; returns the events.

        Knobs are written only when the faults' value changes, so a schedule without, say, wind
        faults never touches the wind set by `vehicle.set_environment`.
        """
        events = self.update(t)
        self.apply_effects(vehicle, self.effects(t))
        for i, ev in enumerate(events):
            if ev.phase != "start":
                continue
            if isinstance(ev.fault, BatteryFault):
                vehicle.set_battery_remaining(ev.fault.remaining)
            elif isinstance(ev.fault, PilotSwitchFault):
                result = vehicle.pilot_switch(FlightMode[ev.fault.mode])
                events[i] = replace(ev, text=f"{ev.text} ({result.name.lower()})")
        return events

    def apply_effects(self, vehicle: Any, new: FaultEffects) -> None:
        """Write the knobs that differ from what this schedule wrote last."""
        old = self._applied
        if new.wind != old.wind:
            if old.wind is None:  # first wind fault: remember the weather to go back to
                self._base_environment = vehicle.environment
            restore = self._base_environment or Environment()
            vehicle.set_environment(new.wind if new.wind is not None else restore)
        for i, (h_new, h_old) in enumerate(zip(new.motor_health, old.motor_health)):
            if h_new != h_old:
                vehicle.set_motor_health(i, h_new)
        if new.gps_offset_ned != old.gps_offset_ned:
            vehicle.set_gps_glitch(new.gps_offset_ned)
        if new.gps_lost != old.gps_lost:
            vehicle.gps_lost = new.gps_lost
        self._applied = new
