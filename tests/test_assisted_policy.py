"""FreqNav with the baseline's search (flightapp/policies/assisted/policy.py), in the simulator and scripted."""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from flightapp.cli import mission as mission_cli
from flightapp.flight.runner import MissionRunner, RunnerConfig
from flightapp.logs.reader import read_messages
from flightapp.logs.writer import FlightLog
from flightapp.policies.assisted.config import AssistedConfig
from flightapp.policies.assisted.policy import SearchAssistedPolicy
from flightapp.policies.baseline.config import BaselineConfig
from flightapp.policies.landing.checks import make_landing_check
from flightapp.policies.protocol import Observation, PolicyResult
from flightapp.policies.registry import make_policy
from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.inprocess_vehicle import InProcessVehicle
from mission.action import Waypoint
from mission.spec import MissionSpec, RoughTarget, Timeouts, direction_prior
from sim.scenario import default_scenario
from sim.sitl import scenario_vehicle_kwargs
from sim.vehicle import SimVehicle

ASSISTED = AssistedConfig()


def _start_observation(prior_target: RoughTarget | None) -> Observation:
    world = default_scenario().world()
    pose = (np.array([0.0, 0.0, -25.0]), np.array([1.0, 0.0, 0.0, 0.0]))  # 25 m over the start, level, north
    frames = SimCameraSource(world, lambda: pose).capture()
    prior = direction_prior(0.0, 0.0, 0.0, prior_target)
    return Observation(step=0, capture_time_s=0.0, front=frames.front, down=frames.down,
                       instruction="land on the red truck", prior=prior, position_ned=pose[0],
                       velocity_ned=np.zeros(3), yaw_rad=0.0, altitude_m=25.0)


def test_with_an_operator_area_freqnav_flies_and_without_one_the_baseline_searches() -> None:
    policy = make_policy("freqnav-assisted")
    policy.reset("land on the red truck")
    given = policy.predict(_start_observation(RoughTarget(north_m=130.0, east_m=75.0, radius_m=40.0)))
    assert given.info["flying"] == "freqnav" and given.bank is not None  # the routed model answered
    policy.reset("land on the red truck")
    searching = policy.predict(_start_observation(None))
    assert searching.info["flying"] == "search" and searching.bank is None and searching.stop_prob == 0.0


def test_the_default_mission_searches_without_an_area_then_freqnav_lands_on_the_red_truck(
        tmp_path: Path) -> None:
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = mission_cli.main(["land on the red truck", "--lockstep", "--log-dir", str(tmp_path), "--json"])
    outcome = json.loads(out.getvalue().strip().splitlines()[-1])
    assert rc == 0 and outcome["success"] and outcome["distance_to_target_m"] <= 20.0, outcome
    log = Path(outcome["log_path"])
    answers = [m.data for m in read_messages(log, ["/policy/output"]) if m.data["answered"]]
    assert all(a["policy"] == "freqnav-assisted" for a in answers)  # the default policy
    flying = [a["info"]["flying"] for a in answers]
    handover = flying.index("freqnav")
    # The baseline searched first (and brought the vehicle down over the truck once it had confirmed it
    # from above); from then on FreqNav flew, and its stop is the one that landed.
    searched = flying.index("descent") if "descent" in flying[:handover] else handover
    assert searched > 0, flying
    assert flying[:handover] == ["search"] * searched + ["descent"] * (handover - searched), flying
    assert answers[-1]["info"]["flying"] == "freqnav" and answers[-1]["stop_prob"] > 0.5


class Scripted:
    """Hovers and always (or never) asks to stop: a FreqNav that takes whatever is below for the target,
    or one that does not take the confirmed object for it."""

    name = "scripted"

    def __init__(self, stop_prob: float) -> None:
        self.stop_prob = stop_prob

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        return PolicyResult(Waypoint(0.0, 0.0, 0.0), self.stop_prob, True)


def _fly(policy: SearchAssistedPolicy, spec: MissionSpec, tmp_path: Path) -> tuple[list[str], float]:
    """Fly the default scenario in lockstep with the landing check; who flew each answer, and where the
    vehicle landed from the red truck (inf: it did not land on a stop)."""
    scenario = default_scenario()
    sim = SimVehicle(seed=0, **scenario_vehicle_kwargs(scenario))
    camera = SimCameraSource(scenario.world(), lambda: sim.pose_snapshot[:2])
    log = FlightLog.open(tmp_path, "assisted")
    try:
        runner = MissionRunner(InProcessVehicle(sim), camera, policy, spec, log=log,
                               config=RunnerConfig(fly_abort=False),
                               landing_check=make_landing_check("colour"))
        result = asyncio.run(runner.run())
    finally:
        log.close()
    answers = [m.data for m in read_messages(log.path, ["/policy/output"]) if m.data["answered"]]
    flying = [a["info"]["flying"] for a in answers]
    truck = scenario.world().target
    assert truck is not None
    end = result.final_position_ned
    landed = result.landed and result.policy_stopped
    return flying, math.hypot(end[0] - truck.north, end[1] - truck.east) if landed else math.inf


def test_when_freqnav_does_not_stop_on_the_confirmed_target_the_baseline_lands_on_it(tmp_path: Path) -> None:
    spec = MissionSpec("land on the red truck", timeouts=Timeouts(max_steps=150))
    flying, miss_m = _fly(SearchAssistedPolicy(Scripted(0.0)), spec, tmp_path)
    first = flying.index("freqnav")
    # FreqNav had its handover_patience answers over the confirmed truck; then the baseline flew and landed.
    patience = ASSISTED.handover_patience
    assert flying[first:first + patience] == ["freqnav"] * patience
    assert set(flying[first + patience:]) == {"baseline"} and miss_m < 5.0


def test_when_freqnav_keeps_stopping_on_what_is_not_confirmed_the_baseline_finds_the_target_for_it(
        tmp_path: Path) -> None:
    area = RoughTarget(north_m=130.0, east_m=75.0, radius_m=40.0)  # given: FreqNav flies from the start
    spec = MissionSpec("land on the red truck", rough_target=area, timeouts=Timeouts(max_steps=150))
    flying, miss_m = _fly(SearchAssistedPolicy(Scripted(0.9)), spec, tmp_path)
    # Its stops over the start are refused; after stuck_stops of them the baseline searches until it has
    # confirmed the truck (and descends over it), then FreqNav flies again and its stop lands on the truck.
    stuck = ASSISTED.stuck_stops
    back = flying.index("freqnav", stuck)
    searched = flying.index("descent", stuck) if "descent" in flying[:back] else back
    assert flying[:stuck] == ["freqnav"] * stuck and searched > stuck
    assert flying[stuck:back] == ["search"] * (searched - stuck) + ["descent"] * (back - searched)
    assert flying[back:] == ["freqnav"] and miss_m < 8.0


class ScriptedSearch:
    """A baseline that has accepted a candidate 30 m north of the start for its first `accepted`
    answers (None: always), and then only still sees it, unverified (as when FreqNav flies low beside it)."""

    def __init__(self, accepted: int | None, goal_ne: tuple[float, float] = (30.0, 0.0)) -> None:
        self.accepted = accepted
        self.goal_ne = goal_ne
        self.calls = 0
        self.config = BaselineConfig()  # the heights and radius freqnav-assisted reads from its baseline

    def reset(self, instruction: str) -> None:
        self.calls = 0

    def predict(self, obs: Observation) -> PolicyResult:
        self.calls += 1
        status = "accepted" if self.accepted is None or self.calls <= self.accepted else "unverified"
        return PolicyResult(Waypoint(1.0, -1.5, 0.0), 0.9, True,
                            info={"goal_ne": list(self.goal_ne), "goal_status": status})


def _answers(policy: SearchAssistedPolicy, n: int) -> list[str]:
    policy.reset("land on the red truck")
    obs = _start_observation(RoughTarget(north_m=130.0, east_m=75.0, radius_m=40.0))
    return [policy.predict(replace(obs, step=i)).info["flying"] for i in range(n)]


def test_after_a_confirmation_every_freqnav_answer_counts_toward_the_fallback() -> None:
    policy = SearchAssistedPolicy(Scripted(0.0), search=ScriptedSearch(accepted=1))  # type: ignore[arg-type]
    # The acceptance lapsed after one answer; FreqNav still gets only handover_patience answers in all.
    patience = ASSISTED.handover_patience
    assert _answers(policy, patience + 3) == ["freqnav"] * patience + ["baseline"] * 3
    assert policy.flown == {"freqnav": patience, "baseline": 3}


def test_stops_away_from_the_confirmed_object_hand_the_flight_to_the_baseline() -> None:
    # FreqNav hovers over the start asking to stop, 30 m from what the baseline confirmed: after
    # stuck_stops of them the baseline flies the rest (it does not search: it has its target).
    search = ScriptedSearch(accepted=None)
    policy = SearchAssistedPolicy(Scripted(0.9), search=search)  # type: ignore[arg-type]
    stuck = ASSISTED.stuck_stops
    assert _answers(policy, stuck + 3) == ["freqnav"] * stuck + ["baseline"] * 3


def test_over_a_confirmed_object_the_baseline_brings_the_vehicle_down_before_freqnav_decides() -> None:
    # The baseline has confirmed an object 3 m from the vehicle, which is 25 m up: the baseline's own
    # descent flies (its stop withheld), and FreqNav answers once the vehicle is at the handover height.
    search = ScriptedSearch(accepted=None, goal_ne=(3.0, 0.0))
    policy = SearchAssistedPolicy(Scripted(0.9), search=search)  # type: ignore[arg-type]
    policy.reset("land on the red truck")
    high = _start_observation(None)
    descent = policy.predict(high)
    assert descent.info["flying"] == "descent" and descent.stop_prob == 0.0
    assert descent.waypoint == Waypoint(1.0, -1.5, 0.0)  # the baseline's own waypoint
    low = replace(high, step=1, altitude_m=policy.descent_handover_alt_m - 0.5,
                  position_ned=np.array([0.0, 0.0, -(policy.descent_handover_alt_m - 0.5)]))
    answer = policy.predict(low)
    assert answer.info["flying"] == "freqnav" and answer.stop_prob == 0.9
    # Far from the confirmed object, FreqNav flies at any height (its prior on the object).
    far = SearchAssistedPolicy(Scripted(0.0), search=ScriptedSearch(accepted=None))  # type: ignore[arg-type]
    far.reset("land on the red truck")
    assert far.predict(high).info["flying"] == "freqnav"
