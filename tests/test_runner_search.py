"""With no rough target, a policy that needs a prior (FreqNav) gets the search pattern's, in lockstep."""

from __future__ import annotations

import asyncio
import math
from pathlib import Path

from flightapp.flight.runner import MissionRunner, RunnerConfig
from flightapp.logs.reader import read_events, read_messages
from flightapp.logs.schema import EventKind
from flightapp.logs.writer import FlightLog
from flightapp.policies.protocol import Observation, PolicyResult
from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.inprocess_vehicle import InProcessVehicle
from mission.action import Waypoint
from mission.leads import LeadsConfig, Sighting
from mission.search import POINT_SPACING_M, SQUARE_LANE_M
from mission.spec import MissionSpec, RoughTarget, Timeouts
from sim.scenario import default_scenario
from sim.sitl import scenario_vehicle_kwargs
from sim.vehicle import SimVehicle

LEADS = LeadsConfig()


class PriorFollower:
    """Turns toward the prior's bearing and flies on: what a prior-trained policy does with no target
    in view. Records every prior it was shown."""

    name = "prior-follower"

    def __init__(self, needs_prior: bool) -> None:
        self.needs_prior = needs_prior
        self.priors: list = []

    def reset(self, instruction: str) -> None:
        self.priors.clear()

    def predict(self, obs: Observation) -> PolicyResult:
        self.priors.append(obs.prior)
        if obs.prior is None:
            return PolicyResult(Waypoint(0.0, 0.0, 0.0), 0.0, False)
        turn = max(-0.7, min(0.7, obs.prior.eta_rad))
        return PolicyResult(Waypoint(6.0 if abs(obs.prior.eta_rad) < 0.5 else 1.0, 0.0, turn), 0.0, False)


def _fly(policy: PriorFollower, spec: MissionSpec, log: FlightLog | None = None) -> None:
    scenario = default_scenario()
    sim = SimVehicle(seed=0, **scenario_vehicle_kwargs(scenario))
    runner = MissionRunner(InProcessVehicle(sim), SimCameraSource(scenario.world(), lambda: sim.pose_snapshot[:2]),
                           policy, spec, log=log, config=RunnerConfig(fly_abort=False))
    asyncio.run(runner.run())


def test_a_prior_needing_policy_flies_the_search_pattern_and_it_is_logged(tmp_path: Path) -> None:
    policy = PriorFollower(needs_prior=True)
    log = FlightLog.open(tmp_path, "search")
    try:
        _fly(policy, MissionSpec("land on the red truck", timeouts=Timeouts(max_steps=60)), log)
    finally:
        log.close()
    assert policy.priors and all(p is not None and p.distance_m is not None for p in policy.priors)
    # First point: on the first leg, one lane long along the take-off heading (north here).
    first = policy.priors[0]
    assert abs(first.eta_rad) < 0.1 and 0.0 < first.distance_m <= min(SQUARE_LANE_M, POINT_SPACING_M) + 3.0
    observations = [m.data for m in read_messages(log.path, ["/observation"])]
    visited = [o["search_points_visited"] for o in observations]
    assert visited[-1] >= 1 and visited == sorted(visited)  # it reached the first corner and moved on
    events = list(read_events(log.path))
    started = [e.fields for e in events if e.kind == EventKind.SEARCH_STARTED]
    assert started == [{"pattern": "expanding_square", "bearing_deg": None}]
    assert next(e.fields["visited"] for e in events if e.kind == EventKind.SEARCH_POINT_REACHED) == 1


def test_no_search_pattern_for_a_policy_that_searches_itself_or_with_an_area() -> None:
    own = PriorFollower(needs_prior=False)
    _fly(own, MissionSpec("land on the red truck", timeouts=Timeouts(max_steps=5)))
    assert own.priors and all(p is None for p in own.priors)
    area = PriorFollower(needs_prior=True)
    rough = RoughTarget(north_m=130.0, east_m=75.0, radius_m=40.0)
    _fly(area, MissionSpec("land on the red truck", rough_target=rough, timeouts=Timeouts(max_steps=5)))
    assert all(math.isclose(p.distance_m, math.hypot(130.0, 75.0), rel_tol=0.1) for p in area.priors)


def test_a_compass_word_gives_a_sweep_along_its_bearing() -> None:
    policy = PriorFollower(needs_prior=True)
    _fly(policy, MissionSpec("the red truck is east of here, land on it", timeouts=Timeouts(max_steps=5)))
    eta = policy.priors[0].eta_rad  # relative to a vehicle facing north: about +90 degrees
    assert math.isclose(eta, math.pi / 2, abs_tol=0.2)


class Spotter(PriorFollower):
    """A PriorFollower whose target mask 'sees' a fixed ground spot from step `from_step` on."""

    def __init__(self, spot: tuple[float, float], from_step: int) -> None:
        super().__init__(needs_prior=True)
        self.spot, self.from_step = spot, from_step

    def predict(self, obs: Observation) -> PolicyResult:
        result = super().predict(obs)
        if obs.step >= self.from_step:
            result.sighting = Sighting(self.spot[0], self.spot[1], 0.8, "front")
        return result


def test_a_search_breaks_off_for_what_the_policy_sees_and_drops_it_if_the_policy_never_stops(
        tmp_path: Path) -> None:
    spot = (20.0, -60.0)  # 63 m out, nowhere near the expanding square's first point (40, 0)
    policy = Spotter(spot, from_step=12)
    log = FlightLog.open(tmp_path, "lead")
    try:
        _fly(policy, MissionSpec("land on the red truck", timeouts=Timeouts(max_steps=80)), log)
    finally:
        log.close()
    observations = [m.data for m in read_messages(log.path, ["/observation"])]
    led = [o for o in observations if o.get("lead") is not None]
    assert led and all(math.dist(o["lead"], spot) < 1.0 for o in led)
    # While it follows the lead the prior points at the spot (the pattern waits), and the vehicle gets there.
    assert all(o["search_point"] == led[0]["search_point"] for o in led)
    assert min(math.dist(o["position_ned"][:2], spot) for o in led) < 10.0
    # Hovered over for overhead_steps answers without a stop, it is dropped for good although the
    # policy still "sees" it, and the pattern resumes.
    assert observations[-1].get("lead") is None and observations[-1]["search_points_visited"] > led[0][
        "search_points_visited"]
    events = list(read_events(log.path))
    [lead] = [e.fields for e in events if e.kind == EventKind.LEAD_STARTED]
    assert math.dist((lead["north_m"], lead["east_m"]), spot) < 1.0 and lead["view"] == "front"
    [dropped] = [e.fields for e in events if e.kind == EventKind.LEAD_DROPPED]
    assert dropped["reason"] == "no_stop" and dropped["answers"] == LEADS.overhead_steps


def test_an_operator_area_is_never_replaced_by_a_sighting(tmp_path: Path) -> None:
    policy = Spotter((20.0, -60.0), from_step=0)
    rough = RoughTarget(north_m=130.0, east_m=75.0, radius_m=40.0)
    log = FlightLog.open(tmp_path, "area")
    try:
        _fly(policy, MissionSpec("land on the red truck", rough_target=rough, timeouts=Timeouts(max_steps=20)), log)
    finally:
        log.close()
    observations = [m.data for m in read_messages(log.path, ["/observation"])]
    assert observations and all("lead" not in o for o in observations)
    for o in observations:
        assert math.isclose(o["prior"]["distance_m"], math.dist(o["position_ned"][:2], (130.0, 75.0)), abs_tol=0.5)
