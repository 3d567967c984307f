"""ORACLE policy for tests and evaluation upper bounds only: it reads the simulator's ground truth.

It never flies a real mission: it knows where the target is (from the scenario), so it measures
what the rest of the stack (state machine, envelope, runner, vehicle) does with perfect guidance.
"""

from __future__ import annotations

import math

from flightapp.policies.protocol import Observation, PolicyResult
from mission.action import Waypoint
from sim.expert import Expert
from sim.scenario import Scenario

# The oracle "grounds" the target once it is this close, as a good detector would from cruise altitude.
GROUNDING_RANGE_M = 80.0
# With no target in the world it flies a slow square-ish spiral, like a search would.
SEARCH_WAYPOINT = Waypoint(4.0, 0.0, math.radians(8.0))


class OraclePolicy:
    name = "oracle"

    def __init__(self, scenario: Scenario) -> None:
        self._expert = Expert.for_scenario(scenario)

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        step = self._expert.step(obs.position_ned, obs.yaw_rad)
        if self._expert.target_ne is None:
            return PolicyResult(SEARCH_WAYPOINT, 0.0, False, 0.0, info={"oracle": True})
        grounded = step.distance_m < GROUNDING_RANGE_M
        return PolicyResult(
            step.waypoint, 1.0 if step.stop else 0.0, grounded, 1.0 if grounded else 0.0,
            info={"oracle": True, "distance_m": step.distance_m},
        )
