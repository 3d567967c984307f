"""Search patterns: where to look when the operator gave no rough target (pure logic, no I/O).

FreqNav, like the TravelUAV agents it follows, is trained with a direction prior at every step
(h_t carries the bearing to a rough target area). An operator who only types "land on the red
truck" gives none, so the mission supplies one: the next corner of an expanding square around the
start (or of a sweep along a compass bearing, when the instruction names one), advanced as each is
reached. The learned policy still does all the seeing, approaching and stopping; the pattern only
says which way to look next, as a search-and-rescue pilot's pattern does.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass, field

from mission.spec import RoughTarget

# Spacing of the legs of the expanding square the prior follows (well inside the front camera's range);
# the colour baseline flies a square of its own (BaselineConfig.search_square_lane_m).
SQUARE_LANE_M = 80.0
SEARCH_AREA_RADIUS_M = 40.0  # radius given with each search point (the prior's area, as in training)
POINT_SPACING_M = 40.0  # search points along each leg: the vehicle is always about inside the current area
POINT_REACHED_M = 25.0
SQUARE_LEGS = 14

_COMPASS_DEG = {
    "north": 0.0, "north-east": 45.0, "east": 90.0, "south-east": 135.0,
    "south": 180.0, "south-west": -135.0, "west": -90.0, "north-west": -45.0,
}
_COMPASS_RE = re.compile(r"\b(north|south)[\s-]?(east|west)\b|\b(north|south|east|west)\b")


def parse_compass(instruction: str) -> float | None:
    """Compass bearing (rad, clockwise from north) of a direction word in the instruction, or None."""
    m = _COMPASS_RE.search(instruction.lower())
    if m is None:
        return None
    word = f"{m.group(1)}-{m.group(2)}" if m.group(1) else m.group(3)
    return math.radians(_COMPASS_DEG[word])


def expanding_square(centre: tuple[float, float], lane_m: float, legs: int,
                     first_bearing_rad: float = 0.0) -> list[tuple[float, float]]:
    """Corners (north, east) of an expanding square around centre: legs of 1, 1, 2, 2, 3, 3 ... lanes,
    turning right each time; the first leg along first_bearing_rad (clockwise from north)."""
    n, e = centre
    points = []
    for k in range(legs):
        bearing = first_bearing_rad + k * math.pi / 2
        step = lane_m * (k // 2 + 1)
        n, e = n + step * math.cos(bearing), e + step * math.sin(bearing)
        points.append((n, e))
    return points


def sector_sweep(origin: tuple[float, float], bearing_rad: float) -> list[tuple[float, float]]:
    """Points sweeping a ~45 degree sector along a compass bearing, 50-400 m out (where targets are):
    out along the bearing, then back along lanes to either side."""
    u = (math.cos(bearing_rad), math.sin(bearing_rad))
    v = (-math.sin(bearing_rad), math.cos(bearing_rad))
    legs = ((120.0, 0.0), (250.0, 0.0), (400.0, 0.0), (380.0, 120.0), (200.0, 70.0), (200.0, -70.0),
            (380.0, -120.0))
    return [(origin[0] + a * u[0] + s * v[0], origin[1] + a * u[1] + s * v[1]) for a, s in legs]


def densify(start: tuple[float, float], corners: list[tuple[float, float]],
            spacing_m: float) -> list[tuple[float, float]]:
    """The corners with points inserted along each leg (from start) at most spacing_m apart."""
    points = []
    prev = start
    for corner in corners:
        n = max(1, math.ceil(math.hypot(corner[0] - prev[0], corner[1] - prev[1]) / spacing_m))
        points += [(prev[0] + (corner[0] - prev[0]) * k / n, prev[1] + (corner[1] - prev[1]) * k / n)
                   for k in range(1, n + 1)]
        prev = corner
    return points


@dataclass
class SearchPlan:
    """The search points still to visit; `prior_target` gives the current one as a rough target."""

    points: list[tuple[float, float]]
    lane_m: float = SQUARE_LANE_M
    radius_m: float = SEARCH_AREA_RADIUS_M
    reached_m: float = POINT_REACHED_M
    visited: int = field(default=0)

    @classmethod
    def start(cls, north_m: float, east_m: float, yaw_rad: float,
              bearing_rad: float | None = None) -> SearchPlan:
        """A plan from where the vehicle is: a sector sweep along bearing_rad when one is known, else an
        expanding square whose first leg is along the vehicle's heading."""
        here = (north_m, east_m)
        corners = (sector_sweep(here, bearing_rad) if bearing_rad is not None
                   else expanding_square(here, SQUARE_LANE_M, SQUARE_LEGS, yaw_rad))
        return cls(densify(here, corners, POINT_SPACING_M))

    def prior_target(self, north_m: float, east_m: float) -> RoughTarget:
        """The current search point (advanced past every point already within reached_m); when all are
        visited, a new expanding square starts around the vehicle."""
        while self.points and math.hypot(self.points[0][0] - north_m, self.points[0][1] - east_m) < self.reached_m:
            self.points.pop(0)
            self.visited += 1
        if not self.points:
            here = (north_m, east_m)
            self.points = densify(here, expanding_square(here, self.lane_m, SQUARE_LEGS), POINT_SPACING_M)
        n, e = self.points[0]
        return RoughTarget(north_m=n, east_m=e, radius_m=self.radius_m)
