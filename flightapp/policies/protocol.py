"""The policy protocol: an observation in, a waypoint and a stop probability out.

Kept tiny on purpose (like openpi's): anything that implements `predict` can fly, a local model
or a client of a remote server. The runner owns deadlines; a policy only answers.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mission.action import Waypoint
from mission.leads import Sighting
from mission.spec import DirectionPrior
from mission.state_machine import PolicyOutput

STATE_ALTITUDE_SCALE_M = 30.0  # state_vector()[0] is the altitude over this


@dataclass
class Observation:
    """What the vehicle saw and knew at one capture instant (the waypoint is anchored to this pose)."""

    step: int
    capture_time_s: float  # on the runner's clock
    front: np.ndarray  # HxWx3 uint8 RGB
    down: np.ndarray
    instruction: str
    prior: DirectionPrior | None
    position_ned: np.ndarray  # local frame, at capture
    velocity_ned: np.ndarray
    yaw_rad: float
    altitude_m: float  # above home

    def state_vector(self) -> np.ndarray:
        """The 6-D UAV state p_t the policy consumes: altitude, body-frame velocity, heading, prior."""
        c, s = np.cos(self.yaw_rad), np.sin(self.yaw_rad)
        v = self.velocity_ned
        fwd, right = c * v[0] + s * v[1], -s * v[0] + c * v[1]
        eta = self.prior.eta_rad if self.prior is not None else 0.0
        dist = self.prior.distance_m if self.prior is not None and self.prior.distance_m is not None else -1.0
        return np.array([self.altitude_m / STATE_ALTITUDE_SCALE_M, fwd / 5.0, right / 5.0, v[2] / 2.0,
                         eta / np.pi, dist / 400.0], dtype=np.float32)


@dataclass
class PolicyResult:
    """A policy's answer, with whatever internal signals it exposes for the log and the monitor."""

    waypoint: Waypoint
    stop_prob: float
    grounded: bool
    confidence: float | None = None
    bank: int | None = None  # FreqNav's chosen frequency bank
    heatmap: np.ndarray | None = None
    info: dict[str, Any] = field(default_factory=dict)
    sighting: Sighting | None = None  # where the policy sees the named object on the ground (a search may follow it)
    # every place it sees it, surest first (a stop the landing check keeps refusing sends the app to another)
    sightings: tuple[Sighting, ...] = ()

    def places_seen(self) -> tuple[Sighting, ...]:
        """The sightings, surest first; the one sighting for a policy that gives no list."""
        return self.sightings or (() if self.sighting is None else (self.sighting,))

    def for_state_machine(self) -> PolicyOutput:
        return PolicyOutput(self.waypoint, float(self.stop_prob), bool(self.grounded), self.confidence)


class PolicyUnavailable(Exception):
    """The policy cannot answer this time (a remote server timed out or is unreachable). The runner
    treats it as a missed deadline: hover, ask again, and yield if it lasts too long."""


class Policy(Protocol):
    name: str

    def reset(self, instruction: str) -> None:
        """Start a new episode."""

    def predict(self, obs: Observation) -> PolicyResult: ...
