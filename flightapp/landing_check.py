"""A classical landing check: a policy's stop lands only on what a colour-and-size detector has confirmed.

FreqNav's remaining failures are landings on a same-colour object of another category (a red car
taken for the red truck): its features do not bind size to the category word. The colour baseline
(flightapp/baseline_policy.py) measures each blob in the nadir view in metres and rejects the wrong
footprint. The check runs that perception on every observation the policy sees and keeps its
candidate map; when the policy asks to stop, the runner lands only if the check has confirmed the
named object within CONFIRM_RADIUS_M of the vehicle, and otherwise flies on (the policy is asked
again, and during a search the lead it was following is dropped once it has hovered there long
enough). The check only vetoes: where to fly and when to stop stay the policy's.

It reads only the observation (images, instruction, own state), never the world.
"""

from __future__ import annotations

import math
from dataclasses import replace
from typing import Protocol

from flightapp.baseline_policy import ColourBaselinePolicy, accepted_goal
from flightapp.policy import Observation

LANDING_CHECKS = ("colour", "none")
CONFIRM_RADIUS_M = 8.0  # a stop this far from the confirmed object is refused (success is within 20 m)


class LandingCheck(Protocol):
    name: str

    def reset(self, instruction: str) -> None: ...

    def observe(self, obs: Observation) -> None:
        """Take one observation (every one the policy is shown, so the evidence builds up on the approach)."""
        ...

    def confirms(self, north_m: float, east_m: float) -> bool:
        """Whether the named object is confirmed at this ground point (local north/east, m)."""
        ...


class ColourLandingCheck:
    """The colour baseline's detector and candidate map (not its flying) as a landing check."""

    name = "colour"

    def __init__(self) -> None:
        self._baseline = ColourBaselinePolicy()
        self._confirmed: tuple[float, float] | None = None

    def reset(self, instruction: str) -> None:
        self._baseline.reset(instruction)
        self._confirmed = None

    def observe(self, obs: Observation) -> None:
        # The baseline would pull its choice of candidate toward the prior's area; during a search that
        # area is only the pattern's next point, so it is shown no prior (a compass word in the
        # instruction it reads itself).
        self._confirmed = accepted_goal(self._baseline.predict(replace(obs, prior=None)).info)

    def confirms(self, north_m: float, east_m: float) -> bool:
        return is_confirmed_at(self._confirmed, north_m, east_m)


def is_confirmed_at(confirmed: tuple[float, float] | None, north_m: float, east_m: float) -> bool:
    """Whether a confirmed object (north, east; None: none yet) lies within CONFIRM_RADIUS_M of this point."""
    if confirmed is None:
        return False
    return math.hypot(confirmed[0] - north_m, confirmed[1] - east_m) <= CONFIRM_RADIUS_M


def make_landing_check(name: str) -> LandingCheck | None:
    """A landing check by name ("none": the policy's stop lands as it is)."""
    if name == "colour":
        return ColourLandingCheck()
    if name == "none":
        return None
    raise ValueError(f"unknown landing check {name!r} (choose from {', '.join(LANDING_CHECKS)})")
