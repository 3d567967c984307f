"""Oracle expert: flies to the TRUE target position in the policy's action space.

Each replanning step it returns a body-frame Waypoint (mission/action.py), clipped to the
ActionSpec, and a stop flag. The approach: turn toward the target (dyaw limited by the spec),
cruise at CRUISE_ALT_M, slow down inside SLOW_RADIUS_M, descend toward FINAL_ALT_M inside
DESCENT_START_M, and set stop when within STOP_RADIUS_M horizontally (the app then lands).

Kinematics used for rollouts (the ideal integrator of mission/action.py's definition): over
one period the vehicle flies constant body velocity dx/period forward and dz/period down
while yawing at dyaw/period, i.e. a horizontal circular arc with a constant climb rate.
Altitudes are above the flat ground z = 0, so AGL = -z (NED, relative to home).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission.action import DEFAULT_ACTION_SPEC, ActionSpec, Waypoint, chord_to_dx, waypoint_endpoint
from mission.angles import wrap_pi_half_open
from sim.scenario import Scenario
from sim.world import World

CRUISE_ALT_M = 25.0  # search / cruise altitude AGL: above all clutter (<= 18 m), target still resolvable
FINAL_ALT_M = 10.0  # altitude the expert descends to over the target before stopping
DESCENT_START_M = 60.0  # horizontal distance at which the descent from cruise starts
DESCENT_END_M = 15.0  # horizontal distance by which FINAL_ALT_M is commanded
SLOW_RADIUS_M = 20.0  # inside this the forward speed ramps down linearly
MIN_SPEED_FRACTION = 0.2  # of the spec's dx_max, the slowest cruise speed inside SLOW_RADIUS_M
STOP_RADIUS_M = 3.0  # stop (hand over to landing) when this close horizontally
MAX_TURN_WHILE_MOVING_RAD = math.radians(60.0)  # turn in place if the heading error is larger
LOW_ALT_MARGIN_M = 8.0  # below (desired altitude - margin) climb first, creeping forward
LOW_ALT_MAX_DX_M = 1.0


@dataclass(frozen=True)
class ExpertStep:
    """The expert's decision at one replanning step."""

    waypoint: Waypoint
    stop: bool
    distance_m: float  # horizontal distance to the target when deciding


class Expert:
    """Oracle that knows where the target is. None target (absent) -> hover, never stop."""

    def __init__(
        self,
        target_ne: tuple[float, float] | None,
        spec: ActionSpec = DEFAULT_ACTION_SPEC,
        cruise_alt_m: float = CRUISE_ALT_M,
    ) -> None:
        self.target_ne = None if target_ne is None else (float(target_ne[0]), float(target_ne[1]))
        self.spec = spec
        self.cruise_alt_m = cruise_alt_m

    @classmethod
    def for_world(cls, world: World, spec: ActionSpec = DEFAULT_ACTION_SPEC) -> Expert:
        target = world.target
        return cls(None if target is None else (target.north, target.east), spec)

    @classmethod
    def for_scenario(cls, scenario: Scenario, spec: ActionSpec = DEFAULT_ACTION_SPEC) -> Expert:
        return cls.for_world(scenario.world(), spec)

    def desired_altitude(self, distance_m: float) -> float:
        """Commanded AGL as a function of horizontal distance to the target."""
        if distance_m >= DESCENT_START_M:
            return self.cruise_alt_m
        if distance_m <= DESCENT_END_M:
            return FINAL_ALT_M
        f = (distance_m - DESCENT_END_M) / (DESCENT_START_M - DESCENT_END_M)
        return FINAL_ALT_M + f * (self.cruise_alt_m - FINAL_ALT_M)

    def step(self, position_ned: np.ndarray, yaw_rad: float) -> ExpertStep:
        """Next waypoint (clipped to the spec) and the stop flag for the current true state."""
        if self.target_ne is None:
            return ExpertStep(Waypoint(0.0, 0.0, 0.0), False, math.inf)
        dist = math.hypot(self.target_ne[0] - float(position_ned[0]), self.target_ne[1] - float(position_ned[1]))
        if dist <= STOP_RADIUS_M:
            return ExpertStep(Waypoint(0.0, 0.0, 0.0), True, dist)
        return ExpertStep(self._steer(position_ned, yaw_rad, self.target_ne, self.desired_altitude(dist)),
                          False, dist)

    def cruise_to(self, position_ned: np.ndarray, yaw_rad: float, point_ne: tuple[float, float]) -> ExpertStep:
        """Toward a search point at cruise altitude (no descent, never a stop): the searching expert's
        step before it has seen the target. distance_m stays the distance to the target."""
        dist = math.inf if self.target_ne is None else math.hypot(self.target_ne[0] - float(position_ned[0]),
                                                                  self.target_ne[1] - float(position_ned[1]))
        return ExpertStep(self._steer(position_ned, yaw_rad, point_ne, self.cruise_alt_m), False, dist)

    def _steer(self, position_ned: np.ndarray, yaw_rad: float, goal_ne: tuple[float, float],
               alt_des: float) -> Waypoint:
        spec = self.spec
        n, e, z = (float(c) for c in position_ned)
        alt = -z
        dn, de = goal_ne[0] - n, goal_ne[1] - e
        dist = math.hypot(dn, de)
        err = wrap_pi_half_open(math.atan2(de, dn) - yaw_rad)
        dyaw = min(max(err, -spec.dyaw_max), spec.dyaw_max)
        # Over the step the chord of the flown arc points at the mean heading yaw + dyaw / 2.
        residual = err - dyaw / 2
        if abs(residual) > MAX_TURN_WHILE_MOVING_RAD:
            chord = 0.0
        else:
            speed_frac = max(MIN_SPEED_FRACTION, min(1.0, dist / SLOW_RADIUS_M))
            # Aim at the goal's projection on the chord so the step never overshoots.
            chord = min(spec.dx_max * speed_frac, dist * math.cos(residual))
            if alt < alt_des - LOW_ALT_MARGIN_M:
                chord = min(chord, LOW_ALT_MAX_DX_M)
        dx = chord_to_dx(chord, dyaw)
        dz = alt - alt_des  # positive descends
        return Waypoint(*spec.clip(dx, dz, dyaw))


def integrate_waypoint(
    position_ned: np.ndarray, yaw_rad: float, waypoint: Waypoint
) -> tuple[np.ndarray, float]:
    """Ideal kinematic flight of one waypoint (arc at constant body velocity and yaw rate).

    Returns (new NED position, new yaw); the same arc the runner steers along
    (mission.action.waypoint_endpoint).
    """
    end, heading = waypoint_endpoint(tuple(float(c) for c in position_ned), yaw_rad, waypoint)
    return np.array(end), heading


@dataclass(frozen=True)
class RolloutStep:
    position_ned: np.ndarray
    yaw_rad: float
    step: ExpertStep


def expert_rollout(
    scenario: Scenario,
    start_alt_m: float = CRUISE_ALT_M,
    spec: ActionSpec = DEFAULT_ACTION_SPEC,
    max_steps: int | None = None,
) -> list[RolloutStep]:
    """Kinematic rollout of the expert from the scenario's start pose at start_alt_m AGL.

    The list holds the state before each decision; the last entry is the stopping one (or the
    last state when max_steps, default scenario.max_steps, runs out or the target is absent).
    """
    expert = Expert.for_scenario(scenario, spec)
    pos = np.array([scenario.start.north_m, scenario.start.east_m, -start_alt_m])
    yaw = scenario.start.yaw_rad
    limit = scenario.max_steps if max_steps is None else max_steps
    out: list[RolloutStep] = []
    for _ in range(limit):
        s = expert.step(pos, yaw)
        out.append(RolloutStep(pos, yaw, s))
        if s.stop or expert.target_ne is None:
            break
        pos, yaw = integrate_waypoint(pos, yaw, s.waypoint)
    return out


def expert_path(scenario: Scenario, start_alt_m: float = CRUISE_ALT_M) -> list[np.ndarray]:
    """NED points the expert passes, from the start (at start_alt_m) to its stop point.

    The default assumes the app takes off to CRUISE_ALT_M over the start before the policy
    runs. For an absent target the path is just the start point.
    """
    return [r.position_ned for r in expert_rollout(scenario, start_alt_m)]


def gt_path_length(scenario: Scenario, start_alt_m: float = CRUISE_ALT_M) -> float:
    """Length (m, 3-D polyline) of the expert path: the reference for SPL and Easy/Hard (250 m)."""
    pts = np.asarray(expert_path(scenario, start_alt_m))
    if len(pts) < 2:
        return 0.0
    return float(np.sum(np.linalg.norm(np.diff(pts, axis=0), axis=1)))
