"""Mission specification: what to find, where roughly, and the limits and timeouts to fly it under.

Loaded from / saved to TOML::

    instruction = "land on the red truck"
    takeoff_altitude_m = 10.0
    abort_action = "rtl"            # or "land"

    [rough_target]                  # optional: north_m + east_m (+ radius_m), or bearing_deg alone
    north_m = 120.0
    east_m = -40.0
    radius_m = 30.0

    [envelope]                      # mission.envelope.EnvelopeLimits fields
    [timeouts]                      # Timeouts fields
    [thresholds]                    # Thresholds fields

    [config.baseline]               # a component's tuning, e.g. the colour baseline's
    cruise_alt_m = 30.0

Every key is optional except ``instruction``; unknown keys and wrong types are errors. The
``[config.<component>]`` tables are kept as written (numbers, bools and strings): the flight app checks
them against the component's dataclass (flightapp/policies/overrides.py; this module imports nothing of
it).
"""

from __future__ import annotations

import math
import re
import reprlib
import tomllib
import typing
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import tomli_w

from mission.angles import wrap_pi
from mission.envelope import EnvelopeLimits
from mission.state_machine import AbortAction, StateMachineConfig


class MissionSpecError(ValueError):
    """An invalid mission spec; the message is one line, fit for the operator."""


ConfigValue = float | int | bool | str  # a value in a [config.<component>] table


# Words that can make up an instruction without naming anything to land on.
_STOP_WORDS = frozenset(
    ["a", "an", "the", "this", "that", "these", "those", "it", "its", "there", "here", "me", "us", "my", "our", "your", "please", "now", "then", "and", "or", "land", "landing", "lands", "go", "fly", "flying", "find", "search", "look", "seek", "locate", "reach", "approach", "head", "move", "navigate", "descend", "hover", "stop", "turn", "come", "get", "set", "touch", "down", "up", "over", "onto", "on", "to", "at", "in", "into", "near", "by", "next", "of", "off", "for", "from", "with", "toward", "towards", "top", "front", "behind", "left", "right", "forward", "back", "straight", "target", "object", "thing", "something", "somewhere", "anything", "place", "spot", "area", "location", "destination"]
)
_WORD = re.compile(r"[^\W\d_]+")


def instruction_targets(text: str) -> list[str]:
    """The words of ``text`` that could name a target (anything beyond the instruction stop words)."""
    return [w for w in _WORD.findall(text.lower()) if w not in _STOP_WORDS and len(w) > 1]


def validate_instruction(text: object) -> str:
    """Return the stripped instruction, or raise MissionSpecError if it names no target."""
    if not isinstance(text, str):
        raise MissionSpecError(f"instruction must be a string, got {type(text).__name__}")
    stripped = " ".join(text.split())
    if not stripped:
        raise MissionSpecError("instruction is empty")
    if not instruction_targets(stripped):
        raise MissionSpecError(f"instruction {stripped!r} names no target (e.g. 'land on the red truck')")
    return stripped


@dataclass(frozen=True)
class RoughTarget:
    """Rough prior on the target: a NED position relative to home (+ radius), or only a bearing."""

    north_m: float | None = None
    east_m: float | None = None
    radius_m: float | None = None
    bearing_deg: float | None = None  # from north, clockwise; used only when no position is given

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if v is not None and not math.isfinite(v):
                raise MissionSpecError(f"rough_target.{f.name} must be finite, got {v!r}")
        if (self.north_m is None) != (self.east_m is None):
            raise MissionSpecError("rough_target needs both north_m and east_m, or neither")
        if self.north_m is None and self.bearing_deg is None:
            raise MissionSpecError("rough_target needs north_m and east_m, or bearing_deg")
        if self.north_m is not None and self.bearing_deg is not None:
            raise MissionSpecError("rough_target: give a position or a bearing, not both")
        if self.radius_m is not None:
            if self.north_m is None:
                raise MissionSpecError("rough_target.radius_m needs a position")
            if self.radius_m < 0:
                raise MissionSpecError(f"rough_target.radius_m must be >= 0, got {self.radius_m!r}")

    @property
    def has_position(self) -> bool:
        return self.north_m is not None


@dataclass(frozen=True)
class Timeouts:
    policy_deadline_s: float = 0.8  # per replanning step (1 s period): a late answer is dropped
    policy_yield_s: float = 5.0  # no answer for this long: yield to the operator
    takeoff_timeout_s: float = 60.0
    land_hover_s: float = 1.0
    abort_hover_s: float = 3.0
    max_steps: int = 200  # horizon T_max in replanning steps ...
    max_duration_s: float = 600.0  # ... and in seconds, whichever comes first

    def __post_init__(self) -> None:
        for name in ("policy_deadline_s", "policy_yield_s", "takeoff_timeout_s", "max_duration_s"):
            if not getattr(self, name) > 0:
                raise MissionSpecError(f"timeouts.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("land_hover_s", "abort_hover_s"):
            if not getattr(self, name) >= 0:
                raise MissionSpecError(f"timeouts.{name} must be >= 0, got {getattr(self, name)!r}")
        if self.max_steps < 1:
            raise MissionSpecError(f"timeouts.max_steps must be >= 1, got {self.max_steps!r}")
        if self.policy_deadline_s >= self.policy_yield_s:
            raise MissionSpecError("timeouts.policy_deadline_s must be shorter than policy_yield_s")


@dataclass(frozen=True)
class Thresholds:
    stop_threshold: float = 0.5
    grounding_steps_to_reach: int = 2
    lost_steps_to_search: int = 3
    takeoff_altitude_tolerance_m: float = 1.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.stop_threshold < 1.0:
            raise MissionSpecError(
                f"thresholds.stop_threshold must be in [0, 1), got {self.stop_threshold!r}"
            )
        for name in ("grounding_steps_to_reach", "lost_steps_to_search"):
            if getattr(self, name) < 1:
                raise MissionSpecError(f"thresholds.{name} must be >= 1, got {getattr(self, name)!r}")
        if not self.takeoff_altitude_tolerance_m >= 0:
            raise MissionSpecError("thresholds.takeoff_altitude_tolerance_m must be >= 0")


@dataclass(frozen=True)
class MissionSpec:
    instruction: str
    rough_target: RoughTarget | None = None
    takeoff_altitude_m: float = 10.0
    abort_action: AbortAction = AbortAction.RTL
    envelope: EnvelopeLimits = field(default_factory=EnvelopeLimits)
    timeouts: Timeouts = field(default_factory=Timeouts)
    thresholds: Thresholds = field(default_factory=Thresholds)
    # [config.<component>] tables: component name -> field name -> value
    config: dict[str, dict[str, ConfigValue]] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "instruction", validate_instruction(self.instruction))
        if not isinstance(self.abort_action, AbortAction):
            raise MissionSpecError(f"abort_action must be an AbortAction, got {self.abort_action!r}")
        env = self.envelope
        if not env.altitude_floor_m <= self.takeoff_altitude_m < env.ceiling_m:
            raise MissionSpecError(
                f"takeoff_altitude_m {self.takeoff_altitude_m} must be within the envelope "
                f"[{env.altitude_floor_m}, {env.ceiling_m}) m"
            )

    def state_machine_config(self) -> StateMachineConfig:
        t, th = self.timeouts, self.thresholds
        return StateMachineConfig(
            stop_threshold=th.stop_threshold,
            grounding_steps_to_reach=th.grounding_steps_to_reach,
            lost_steps_to_search=th.lost_steps_to_search,
            policy_yield_s=t.policy_yield_s,
            max_steps=t.max_steps,
            max_duration_s=t.max_duration_s,
            takeoff_altitude_m=self.takeoff_altitude_m,
            takeoff_altitude_tolerance_m=th.takeoff_altitude_tolerance_m,
            takeoff_timeout_s=t.takeoff_timeout_s,
            land_hover_s=t.land_hover_s,
            abort_hover_s=t.abort_hover_s,
            abort_action=self.abort_action,
        )

    # -- TOML ---------------------------------------------------------------------------------

    def to_dict(self) -> dict[str, Any]:
        doc: dict[str, Any] = {
            "instruction": self.instruction,
            "takeoff_altitude_m": self.takeoff_altitude_m,
            "abort_action": self.abort_action.value,
        }
        if self.rough_target is not None:
            doc["rough_target"] = _to_table(self.rough_target)
        doc["envelope"] = self.envelope.to_table()
        doc["timeouts"] = _to_table(self.timeouts)
        doc["thresholds"] = _to_table(self.thresholds)
        if self.config:
            doc["config"] = {name: dict(table) for name, table in self.config.items()}
        return doc

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> MissionSpec:
        known = {
            "instruction",
            "takeoff_altitude_m",
            "abort_action",
            "rough_target",
            "envelope",
            "timeouts",
            "thresholds",
            "config",
        }
        unknown = sorted(set(doc) - known)
        if unknown:
            raise MissionSpecError(f"unknown key(s): {_short(unknown, 100)}")
        if "instruction" not in doc:
            raise MissionSpecError("missing key: instruction")
        kwargs: dict[str, Any] = {"instruction": _typed(doc["instruction"], str, "instruction")}
        if "takeoff_altitude_m" in doc:
            kwargs["takeoff_altitude_m"] = _typed(doc["takeoff_altitude_m"], float, "takeoff_altitude_m")
        if "abort_action" in doc:
            raw = _typed(doc["abort_action"], str, "abort_action")
            try:
                kwargs["abort_action"] = AbortAction(raw)
            except ValueError:
                choices = ", ".join(a.value for a in AbortAction)
                raise MissionSpecError(f"abort_action must be one of {choices}, got {raw!r}") from None
        if "rough_target" in doc:
            kwargs["rough_target"] = _from_table(RoughTarget, doc["rough_target"], "rough_target")
        if "envelope" in doc:
            try:
                kwargs["envelope"] = EnvelopeLimits.from_table(doc["envelope"])
            except ValueError as exc:
                raise MissionSpecError(str(exc)) from exc
        if "timeouts" in doc:
            kwargs["timeouts"] = _from_table(Timeouts, doc["timeouts"], "timeouts")
        if "thresholds" in doc:
            kwargs["thresholds"] = _from_table(Thresholds, doc["thresholds"], "thresholds")
        if "config" in doc:
            kwargs["config"] = _config_tables(doc["config"])
        return cls(**kwargs)

    def to_toml(self) -> str:
        return tomli_w.dumps(self.to_dict())

    @classmethod
    def from_toml(cls, text: str) -> MissionSpec:
        try:
            doc = tomllib.loads(text)
        except tomllib.TOMLDecodeError as exc:
            raise MissionSpecError(f"invalid TOML: {exc}") from exc
        return cls.from_dict(doc)

    def save(self, path: str | Path) -> None:
        Path(path).write_text(self.to_toml(), encoding="utf-8")

    @classmethod
    def load(cls, path: str | Path) -> MissionSpec:
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise MissionSpecError(f"cannot read mission spec {path}: {exc.strerror}") from exc
        try:
            return cls.from_toml(text)
        except MissionSpecError as exc:
            raise MissionSpecError(f"{path}: {exc}") from exc


def _short(value: Any, limit: int = 60) -> str:
    """A bounded one-line repr for error messages (outside input can be huge)."""
    text = reprlib.repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _typed(value: Any, kind: type, where: str) -> Any:
    """Check a TOML value against a field type; ints are accepted for floats, bools never for numbers."""
    if kind is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise MissionSpecError(f"{where} must be a number, got {type(value).__name__} {_short(value)}")
        return float(value)
    if kind is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise MissionSpecError(f"{where} must be an integer, got {type(value).__name__} {_short(value)}")
        return value
    if not isinstance(value, kind):
        raise MissionSpecError(f"{where} must be a {kind.__name__}, got {type(value).__name__} {_short(value)}")
    return value


def _from_table(cls: type, table: Any, section: str) -> Any:
    if not isinstance(table, dict):
        raise MissionSpecError(f"[{section}] must be a table, got {type(table).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(table) - names)
    if unknown:
        raise MissionSpecError(f"[{section}] unknown key(s): {_short(unknown, 100)}")
    kwargs = {}
    for key, value in table.items():
        # `float | None` fields: None cannot come from TOML, so check against the non-None member.
        kind = next(a for a in typing.get_args(hints[key]) or (hints[key],) if a is not type(None))
        kwargs[key] = _typed(value, kind, f"{section}.{key}")
    return cls(**kwargs)


def _config_tables(doc: Any) -> dict[str, dict[str, ConfigValue]]:
    """The [config.<component>] tables as written, checked only for their shape: tables of numbers,
    bools and strings."""
    if not isinstance(doc, dict):
        raise MissionSpecError(f"config must be [config.<component>] tables, got {type(doc).__name__}")
    tables: dict[str, dict[str, ConfigValue]] = {}
    for name, table in doc.items():
        if not isinstance(table, dict):
            raise MissionSpecError(f"config.{name} must be a table ([config.{name}]), got "
                                   f"{type(table).__name__} {_short(table)}")
        for key, value in table.items():
            if not isinstance(value, (bool, int, float, str)):
                raise MissionSpecError(f"config.{name}.{key} must be a number, bool or string, got "
                                       f"{type(value).__name__} {_short(value)}")
        tables[str(name)] = dict(table)
    return tables


def _to_table(obj: Any) -> dict[str, Any]:
    return {f.name: getattr(obj, f.name) for f in fields(obj) if getattr(obj, f.name) is not None}


# -- direction prior ------------------------------------------------------------------------------

_SECTORS = ("front", "front-right", "right", "behind-right", "behind", "behind-left", "left", "front-left")


@dataclass(frozen=True)
class DirectionPrior:
    eta_rad: float  # target bearing relative to the heading, [-pi, pi], positive = to the right
    label: str  # one of 8 sectors ("front", "front-right", ... "front-left"), or "here"
    distance_m: float | None  # horizontal, None for a bearing-only prior
    inside_radius: bool | None  # within rough_target.radius_m, None when no radius is known


def sector_label(eta_rad: float) -> str:
    """Coarse 8-sector label of a relative bearing (each sector 45 deg wide, centred on its name)."""
    return _SECTORS[round(wrap_pi(eta_rad) / (math.pi / 4)) % 8]


def direction_prior(
    vehicle_north_m: float, vehicle_east_m: float, vehicle_yaw_rad: float, rough_target: RoughTarget | None
) -> DirectionPrior | None:
    """The rough target's direction from the vehicle, refreshed every step; None without a prior.

    A non-finite vehicle pose also gives None: no prior is better than a wrong one.
    """
    if rough_target is None or not all(
        math.isfinite(x) for x in (vehicle_north_m, vehicle_east_m, vehicle_yaw_rad)
    ):
        return None
    if not rough_target.has_position:
        assert rough_target.bearing_deg is not None
        eta = wrap_pi(math.radians(rough_target.bearing_deg) - vehicle_yaw_rad)
        return DirectionPrior(eta, sector_label(eta), None, None)
    assert rough_target.north_m is not None and rough_target.east_m is not None
    dn, de = rough_target.north_m - vehicle_north_m, rough_target.east_m - vehicle_east_m
    dist = math.hypot(dn, de)
    inside = None if rough_target.radius_m is None else dist <= rough_target.radius_m
    if dist < 1e-6:
        return DirectionPrior(0.0, "here", 0.0, inside)
    eta = wrap_pi(math.atan2(de, dn) - vehicle_yaw_rad)
    return DirectionPrior(eta, sector_label(eta), dist, inside)


__all__ = [
    "DirectionPrior",
    "MissionSpec",
    "MissionSpecError",
    "RoughTarget",
    "Thresholds",
    "Timeouts",
    "direction_prior",
    "instruction_targets",
    "sector_label",
    "validate_instruction",
]
