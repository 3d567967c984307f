"""Flight envelope: every offboard setpoint is checked here before it is sent.

Pure: ``check(setpoint, ctx, limits)`` returns the setpoint actually sent and a verdict. Soft rules
clip the setpoint (speed limits, floor, ceiling, geofence); hard rules replace it with a hover and
tell the caller to yield to the operator. Frames: body is forward/right/down (FRD), positions are
NED metres relative to home, yaw is the NED heading in rad (0 = north, positive turns right).
"""

from __future__ import annotations

import enum
import math
import tomllib
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

from mission.action import DEFAULT_ACTION_SPEC, ActionSpec, Waypoint


class EnvelopeConfigError(ValueError):
    """Bad [envelope] configuration: unknown key, wrong type or inconsistent value."""


@dataclass(frozen=True)
class EnvelopeLimits:
    """Configurable limits. Defaults are conservative for a small multirotor near people.

    Altitudes are metres above home. ``lookahead_s`` turns distances into speed limits: the
    vehicle may approach the floor, ceiling or fence only as fast as it would reach it in
    ``lookahead_s`` (so a setpoint held for one replanning period cannot cross it).
    """

    max_horizontal_speed_m_s: float = 5.0
    max_climb_speed_m_s: float = 2.0
    max_descent_speed_m_s: float = 1.5
    max_yaw_rate_deg_s: float = 45.0
    altitude_floor_m: float = 5.0  # no descent below this unless the phase waives it
    ceiling_m: float = 60.0  # no climb above this (soft)
    ceiling_hard_margin_m: float = 5.0  # above ceiling + margin: hard violation
    geofence_radius_m: float = 600.0  # horizontal distance from home; no outward motion past it
    geofence_hard_margin_m: float = 20.0  # beyond radius + margin: hard violation
    lookahead_s: float = 1.0
    max_time_aloft_s: float = 900.0  # beyond: hard (the caller yields / lands)
    battery_reserve: float = 0.20  # fraction 0..1; below: hard
    max_position_innovation_m: float = 8.0  # a position estimate jumping further: hard
    # Sinking faster than the descent limit by this much was never commanded: a lost motor or loss
    # of control. Nothing the app can send will fix it, so it hands over at once.
    uncommanded_descent_margin_m_s: float = 2.5

    def __post_init__(self) -> None:
        for f in fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not math.isfinite(v):
                raise EnvelopeConfigError(f"envelope.{f.name} must be a finite number, got {v!r}")
        positive = (
            "max_horizontal_speed_m_s",
            "max_climb_speed_m_s",
            "max_descent_speed_m_s",
            "max_yaw_rate_deg_s",
            "ceiling_m",
            "geofence_radius_m",
            "lookahead_s",
            "max_time_aloft_s",
            "max_position_innovation_m",
            "uncommanded_descent_margin_m_s",
        )
        for name in positive:
            if getattr(self, name) <= 0:
                raise EnvelopeConfigError(f"envelope.{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("altitude_floor_m", "ceiling_hard_margin_m", "geofence_hard_margin_m"):
            if getattr(self, name) < 0:
                raise EnvelopeConfigError(f"envelope.{name} must be >= 0, got {getattr(self, name)!r}")
        if not 0.0 <= self.battery_reserve < 1.0:
            raise EnvelopeConfigError(
                f"envelope.battery_reserve must be in [0, 1), got {self.battery_reserve!r}"
            )
        if self.altitude_floor_m >= self.ceiling_m:
            raise EnvelopeConfigError(
                f"envelope.altitude_floor_m ({self.altitude_floor_m}) "
                f"must be below ceiling_m ({self.ceiling_m})"
            )

    @property
    def max_yaw_rate_rad_s(self) -> float:
        return math.radians(self.max_yaw_rate_deg_s)

    @classmethod
    def from_table(cls, table: dict[str, Any], section: str = "envelope") -> EnvelopeLimits:
        """Build from a TOML table; unknown keys and non-numbers are errors (ints are accepted)."""
        if not isinstance(table, dict):
            raise EnvelopeConfigError(f"[{section}] must be a table, got {type(table).__name__}")
        known = {f.name for f in fields(cls)}
        unknown = sorted(set(table) - known)
        if unknown:
            raise EnvelopeConfigError(f"[{section}] unknown key(s): {', '.join(unknown)}")
        values: dict[str, float] = {}
        for key, v in table.items():
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise EnvelopeConfigError(f"{section}.{key} must be a number, got {type(v).__name__} {v!r}")
            values[key] = float(v)
        return cls(**values)

    def to_table(self) -> dict[str, float]:
        return asdict(self)


def load_limits(path: str | Path) -> EnvelopeLimits:
    """Read the [envelope] table of a TOML file; a missing table gives the defaults."""
    try:
        with open(path, "rb") as fh:
            doc = tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise EnvelopeConfigError(f"{path}: invalid TOML: {exc}") from exc
    return EnvelopeLimits.from_table(doc.get("envelope", {}))


@dataclass(frozen=True)
class Setpoint:
    """Offboard velocity setpoint in the body frame (MAVSDK VelocityBodyYawspeed, but yaw rate in rad/s)."""

    forward_m_s: float
    right_m_s: float
    down_m_s: float  # positive descends
    yaw_rate_rad_s: float  # positive turns right

    @classmethod
    def hover(cls) -> Setpoint:
        return cls(0.0, 0.0, 0.0, 0.0)

    @classmethod
    def from_waypoint(cls, wp: Waypoint, spec: ActionSpec = DEFAULT_ACTION_SPEC) -> Setpoint:
        """Fly a waypoint as constant body velocity over one replanning period (see ActionSpec)."""
        return cls(wp.dx / spec.period_s, 0.0, wp.dz / spec.period_s, wp.dyaw / spec.period_s)

    def is_finite(self) -> bool:
        return all(
            math.isfinite(v) for v in (self.forward_m_s, self.right_m_s, self.down_m_s, self.yaw_rate_rad_s)
        )


@dataclass(frozen=True)
class EnvelopeContext:
    """Vehicle facts the envelope needs at the time of the setpoint."""

    position_ned_m: tuple[float, float, float]  # relative to home
    velocity_ned_m_s: tuple[float, float, float]  # for the verdict log and the loss-of-control rule
    yaw_rad: float
    altitude_m: float  # above home, positive up
    time_aloft_s: float
    battery_fraction: float | None  # 0..1, None when the vehicle does not report it
    phase_allows_low_altitude: bool = False  # LAND / takeoff / explicitly allowed: floor waived
    # Horizontal distance between this position estimate and where the previous one, carried on
    # at its velocity, put the vehicle: a GPS glitch or an estimator reset shows as a jump.
    position_innovation_m: float = 0.0


class EnvelopeStatus(enum.Enum):
    OK = "ok"
    CLIPPED = "clipped"
    HARD_VIOLATION = "hard_violation"


@dataclass(frozen=True)
class EnvelopeVerdict:
    setpoint_sent: Setpoint
    status: EnvelopeStatus
    reasons: tuple[str, ...] = field(default_factory=tuple)

    @property
    def hard(self) -> bool:
        return self.status is EnvelopeStatus.HARD_VIOLATION


def _hard_reasons(sp: Setpoint, ctx: EnvelopeContext, limits: EnvelopeLimits) -> list[str]:
    reasons: list[str] = []
    if not sp.is_finite():
        reasons.append("non-finite setpoint")
    ctx_numbers = (*ctx.position_ned_m, ctx.yaw_rad, ctx.altitude_m, ctx.time_aloft_s)
    if not all(math.isfinite(v) for v in ctx_numbers):
        # Without a valid state no rule below can be verified, so nothing but a hover is safe.
        reasons.append("non-finite vehicle state")
        return reasons
    sink = ctx.velocity_ned_m_s[2]
    if math.isfinite(sink) and sink > limits.max_descent_speed_m_s + limits.uncommanded_descent_margin_m_s:
        reasons.append(f"falling at {sink:.1f} m/s (loss of control)")
    if not ctx.position_innovation_m <= limits.max_position_innovation_m:
        reasons.append(f"position estimate jumped {ctx.position_innovation_m:.1f} m")
    if ctx.battery_fraction is not None and not ctx.battery_fraction >= limits.battery_reserve:
        # `not >=` also catches a NaN battery reading.
        reasons.append(f"battery {ctx.battery_fraction:.0%} below reserve {limits.battery_reserve:.0%}")
    if ctx.time_aloft_s > limits.max_time_aloft_s:
        reasons.append(f"time aloft {ctx.time_aloft_s:.0f} s > {limits.max_time_aloft_s:.0f} s")
    if ctx.altitude_m > limits.ceiling_m + limits.ceiling_hard_margin_m:
        reasons.append(f"altitude {ctx.altitude_m:.1f} m above ceiling {limits.ceiling_m:.0f} m + margin")
    dist = math.hypot(ctx.position_ned_m[0], ctx.position_ned_m[1])
    if dist > limits.geofence_radius_m + limits.geofence_hard_margin_m:
        reasons.append(f"{dist:.0f} m from home, outside geofence {limits.geofence_radius_m:.0f} m + margin")
    return reasons


def check(setpoint: Setpoint, ctx: EnvelopeContext, limits: EnvelopeLimits) -> EnvelopeVerdict:
    """Return the setpoint to send and why it differs from the one asked for."""
    hard = _hard_reasons(setpoint, ctx, limits)
    if hard:
        return EnvelopeVerdict(Setpoint.hover(), EnvelopeStatus.HARD_VIOLATION, tuple(hard))

    reasons: list[str] = []
    fwd, right, down, yaw_rate = (
        setpoint.forward_m_s,
        setpoint.right_m_s,
        setpoint.down_m_s,
        setpoint.yaw_rate_rad_s,
    )

    # Horizontal speed: scale, don't clip per axis, so the commanded direction is kept.
    h = math.hypot(fwd, right)
    if h > limits.max_horizontal_speed_m_s:
        scale = limits.max_horizontal_speed_m_s / h
        fwd, right = fwd * scale, right * scale
        reasons.append(f"horizontal speed {h:.2f} clipped to {limits.max_horizontal_speed_m_s:.2f} m/s")

    # Vertical: the tighter of the speed limit and the distance to the floor / ceiling per lookahead.
    max_down = limits.max_descent_speed_m_s
    if not ctx.phase_allows_low_altitude:
        max_down = min(max_down, max(0.0, (ctx.altitude_m - limits.altitude_floor_m) / limits.lookahead_s))
    max_up = min(
        limits.max_climb_speed_m_s, max(0.0, (limits.ceiling_m - ctx.altitude_m) / limits.lookahead_s)
    )
    if down > max_down:
        why = "descent speed" if max_down == limits.max_descent_speed_m_s else "floor"
        reasons.append(f"{why}: down {down:.2f} clipped to {max_down:.2f} m/s")
        down = max_down
    elif -down > max_up:
        why = "climb speed" if max_up == limits.max_climb_speed_m_s else "ceiling"
        reasons.append(f"{why}: up {-down:.2f} clipped to {max_up:.2f} m/s")
        down = -max_up

    if abs(yaw_rate) > limits.max_yaw_rate_rad_s:
        clipped = math.copysign(limits.max_yaw_rate_rad_s, yaw_rate)
        reasons.append(f"yaw rate {math.degrees(yaw_rate):.1f} clipped to {math.degrees(clipped):.1f} deg/s")
        yaw_rate = clipped

    # Geofence: limit the outward radial NED component; removing it never raises the speed.
    n, e = ctx.position_ned_m[0], ctx.position_ned_m[1]
    dist = math.hypot(n, e)
    if dist > 0.0:
        c, s = math.cos(ctx.yaw_rad), math.sin(ctx.yaw_rad)
        vn, ve = fwd * c - right * s, fwd * s + right * c
        rn, re = n / dist, e / dist
        outward = vn * rn + ve * re
        max_out = max(0.0, (limits.geofence_radius_m - dist) / limits.lookahead_s)
        if outward > max_out:
            excess = outward - max_out
            vn, ve = vn - excess * rn, ve - excess * re
            fwd, right = vn * c + ve * s, -vn * s + ve * c
            reasons.append(f"geofence: outward {outward:.2f} clipped to {max_out:.2f} m/s at {dist:.0f} m")

    sent = Setpoint(fwd, right, down, yaw_rate)
    status = EnvelopeStatus.CLIPPED if reasons else EnvelopeStatus.OK
    return EnvelopeVerdict(sent if reasons else setpoint, status, tuple(reasons))


__all__ = [
    "EnvelopeConfigError",
    "EnvelopeContext",
    "EnvelopeLimits",
    "EnvelopeStatus",
    "EnvelopeVerdict",
    "Setpoint",
    "check",
    "load_limits",
]
