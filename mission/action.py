"""The policy's action space: one body-frame waypoint per replanning step, and its command range."""

from __future__ import annotations

import math
from dataclasses import dataclass

from mission.angles import wrap_pi_half_open


@dataclass(frozen=True)
class ActionSpec:
    """Command range of a waypoint <dx, dz, dyaw> and the replanning period it is flown over.

    dx is forward along the heading at capture time (m), dz is down (m, positive descends),
    dyaw is the heading change (rad, positive turns right, NED convention). A waypoint is
    flown as a constant body velocity dx/period, dz/period and yaw rate dyaw/period.
    """

    period_s: float = 1.0
    dx_min: float = -1.0
    dx_max: float = 6.0
    dz_min: float = -2.0
    dz_max: float = 2.0
    dyaw_max: float = math.radians(45.0)

    def clip(self, dx: float, dz: float, dyaw: float) -> tuple[float, float, float]:
        """Clip a waypoint to the command range (NaN is left for the envelope to reject)."""
        return (
            min(max(dx, self.dx_min), self.dx_max),
            min(max(dz, self.dz_min), self.dz_max),
            min(max(dyaw, -self.dyaw_max), self.dyaw_max),
        )


DEFAULT_ACTION_SPEC = ActionSpec()


@dataclass(frozen=True)
class Waypoint:
    """Next body-frame waypoint relative to the pose at which the observation was captured."""

    dx: float
    dz: float
    dyaw: float


def waypoint_endpoint(
    position_ned: tuple[float, float, float] | list[float], yaw_rad: float, waypoint: Waypoint
) -> tuple[tuple[float, float, float], float]:
    """Where flying a waypoint ideally ends: a horizontal arc at constant body velocity and yaw rate.

    Returns (NED position, heading). The arc's shape depends only on dx, dz and dyaw, so the runner
    anchors it at the capture pose and steers toward this end point.
    """
    n, e, z = (float(c) for c in position_ned)
    dx, dz, dyaw = waypoint.dx, waypoint.dz, waypoint.dyaw
    if abs(dyaw) < 1e-9:
        n += dx * math.cos(yaw_rad)
        e += dx * math.sin(yaw_rad)
    else:
        r = dx / dyaw
        n += r * (math.sin(yaw_rad + dyaw) - math.sin(yaw_rad))
        e -= r * (math.cos(yaw_rad + dyaw) - math.cos(yaw_rad))
    heading = wrap_pi_half_open(yaw_rad + dyaw)
    return (n, e, z + dz), heading


def chord_to_dx(chord_m: float, dyaw: float) -> float:
    """The waypoint dx whose arc (turning by dyaw) ends ``chord_m`` straight-line metres from its start.

    The chord of an arc of length dx turning by dyaw is dx * sinc(dyaw / 2)."""
    half = dyaw / 2
    return chord_m / (1.0 if abs(half) < 1e-9 else math.sin(half) / half)
