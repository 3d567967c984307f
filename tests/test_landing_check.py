"""The landing checks against the simulator: a stop over a same-colour object of another size is refused."""

from __future__ import annotations

import asyncio
import math
from dataclasses import replace
from pathlib import Path

import pytest

from flightapp.flight.runner import MissionResult, MissionRunner, RunnerConfig
from flightapp.logs.reader import LoggedEvent, read_events
from flightapp.logs.schema import EventKind
from flightapp.logs.writer import FlightLog
from flightapp.policies.landing.checks import (
    DEFAULT_VERIFIER,
    LandingCheck,
    LearnedLandingCheck,
    make_landing_check,
)
from flightapp.policies.landing.verifier import Verifier, load_verifier, save_verifier
from flightapp.policies.protocol import Observation, PolicyResult
from flightapp.sitl.camera import SimCameraSource
from flightapp.sitl.inprocess_vehicle import InProcessVehicle
from mission.action import Waypoint
from mission.leads import Sighting
from mission.spec import MissionSpec, Timeouts
from sim.scenario import default_scenario
from sim.sitl import scenario_vehicle_kwargs
from sim.vehicle import SimVehicle
from sim.world import WorldObject


def _steer(obs: Observation, goal: tuple[float, float], low_m: float, stop: bool) -> PolicyResult:
    """Toward a ground point at 25 m, down to ``low_m`` within 15 m of it; a stop over it if ``stop``."""
    dn, de = goal[0] - obs.position_ned[0], goal[1] - obs.position_ned[1]
    dist = math.hypot(dn, de)
    bearing = math.atan2(de, dn) - obs.yaw_rad
    bearing = math.atan2(math.sin(bearing), math.cos(bearing))
    fwd = dist * math.cos(bearing)
    turn = max(-0.7, min(0.7, bearing)) if dist > 4.0 else 0.0
    dz = max(-2.0, min(2.0, obs.altitude_m - (low_m if dist < 15.0 else 25.0)))
    p_stop = 0.9 if stop and dist < 2.5 and obs.altitude_m < low_m + 4.0 else 0.0
    return PolicyResult(Waypoint(max(-1.0, min(5.0, fwd)), dz, turn), p_stop, True)


class GoAndStop:
    """Flies to a fixed ground point, descends to 12 m over it and asks to stop there: a policy that has
    taken whatever stands at that point for the target."""

    name = "go-and-stop"

    def __init__(self, goal: tuple[float, float]) -> None:
        self.goal = goal

    def reset(self, instruction: str) -> None:
        pass

    def predict(self, obs: Observation) -> PolicyResult:
        return _steer(obs, self.goal, 12.0, stop=True)


class PassThenStop(GoAndStop):
    """Passes over ``over`` at 20 m without stopping, then stops over ``goal``, but flies to the centre of
    the prior's area and stops there once the runner gives it one (it is given none at first)."""

    name = "pass-then-stop"

    def __init__(self, over: tuple[float, float], goal: tuple[float, float]) -> None:
        super().__init__(goal)
        self.over = over
        self.passed = False

    def predict(self, obs: Observation) -> PolicyResult:
        if obs.prior is not None and obs.prior.distance_m is not None:
            a = obs.yaw_rad + obs.prior.eta_rad
            centre = (obs.position_ned[0] + obs.prior.distance_m * math.cos(a),
                      obs.position_ned[1] + obs.prior.distance_m * math.sin(a))
            return _steer(obs, centre, 12.0, stop=True)
        self.passed = self.passed or math.dist(self.over, obs.position_ned[:2]) < 3.0
        if self.passed:
            return _steer(obs, self.goal, 12.0, stop=True)
        return _steer(obs, self.over, 20.0, stop=False)


class SeesBoth(GoAndStop):
    """Stops over ``goal`` but its target mask also sees ``also``, less surely; flies to the centre of the
    prior's area and stops there once the runner gives it one (it is given none at first)."""

    name = "sees-both"

    def __init__(self, goal: tuple[float, float], also: tuple[float, float]) -> None:
        super().__init__(goal)
        self.seen = (Sighting(*goal, 0.9, "front"), Sighting(*also, 0.5, "front"))

    def predict(self, obs: Observation) -> PolicyResult:
        goal = self.goal
        if obs.prior is not None and obs.prior.distance_m is not None:
            a = obs.yaw_rad + obs.prior.eta_rad
            goal = (obs.position_ned[0] + obs.prior.distance_m * math.cos(a),
                    obs.position_ned[1] + obs.prior.distance_m * math.sin(a))
        return replace(_steer(obs, goal, 12.0, stop=True), sightings=self.seen)


def _truck_and_red_car() -> tuple[WorldObject, WorldObject]:
    """The default scenario's target, the red truck, and the red car near it."""
    world = default_scenario().world()
    car = next(o for o in world.objects if o.category == "car" and o.colour == "red")
    assert world.target is not None
    return world.target, car


def _assert_landed_on(result: MissionResult, obj: WorldObject, within_m: float) -> None:
    """The policy's own stop landed within ``within_m`` of the object."""
    assert result.landed and result.policy_stopped
    end = result.final_position_ned
    assert math.hypot(end[0] - obj.north, end[1] - obj.east) < within_m


def _fly_to(goal: tuple[float, float], check: str | LandingCheck, tmp_path: Path,
            instruction: str = "land on the red truck", policy: GoAndStop | None = None,
            max_steps: int = 110) -> tuple[MissionResult, list[LoggedEvent]]:
    scenario = default_scenario()
    sim = SimVehicle(seed=0, **scenario_vehicle_kwargs(scenario))
    log = FlightLog.open(tmp_path, f"check-{check if isinstance(check, str) else check.name}")
    try:
        camera = SimCameraSource(scenario.world(), lambda: sim.pose_snapshot[:2])
        spec = MissionSpec(instruction, timeouts=Timeouts(max_steps=max_steps))
        runner = MissionRunner(InProcessVehicle(sim), camera, policy or GoAndStop(goal), spec, log=log,
                               config=RunnerConfig(fly_abort=False),
                               landing_check=make_landing_check(check) if isinstance(check, str) else check)
        result = asyncio.run(runner.run())
    finally:
        log.close()
    return result, list(read_events(log.path))


def _of(events: list[LoggedEvent], kind: EventKind) -> list[dict]:
    """The fields of each event of this kind."""
    return [e.fields for e in events if e.kind == kind]


@pytest.mark.parametrize("check", ["colour", "learned"])
def test_a_landing_check_refuses_a_stop_over_a_red_car_and_lets_one_over_the_truck_land(
        check: str, tmp_path: Path) -> None:
    truck, car = _truck_and_red_car()
    # Without the check the stop over the car lands: it is the check that refuses it.
    unchecked, _ = _fly_to((car.north, car.east), "none", tmp_path)
    assert unchecked.landed and unchecked.policy_stopped
    refused, events = _fly_to((car.north, car.east), check, tmp_path)
    refusals = _of(events, EventKind.STOP_REFUSED)
    assert not refused.landed and refusals and all(r["check"] == check for r in refusals)
    assert all(math.dist((r["north_m"], r["east_m"]), (car.north, car.east)) < 10.0 for r in refusals)
    # the refusal says what the check saw there
    seen = " ".join(r["detail"] for r in refusals)
    if check == "learned":
        assert "views within 4 m read an object " in seen
        assert ", truck 0." in seen and "; bar 0.30" in seen
    else:
        assert any(w in seen for w in ("no object of the named colour and size confirmed yet",
                                       "confirmed one is"))
    landed, events = _fly_to((truck.north, truck.east), check, tmp_path)
    assert not _of(events, EventKind.STOP_REFUSED)
    _assert_landed_on(landed, truck, 5.0)


def test_after_refused_stops_the_learned_check_sends_the_policy_to_the_target_it_confirmed_on_the_way(
        tmp_path: Path) -> None:
    truck, car = _truck_and_red_car()
    policy = PassThenStop((truck.north, truck.east), (car.north, car.east))
    result, events = _fly_to((car.north, car.east), "learned", tmp_path, policy=policy, max_steps=170)
    assert policy.passed and _of(events, EventKind.STOP_REFUSED)
    [handover] = _of(events, EventKind.HANDOVER)
    spot = (handover["north_m"], handover["east_m"])
    assert handover["check"] == "learned" and math.dist(spot, (truck.north, truck.east)) < math.dist(
        spot, (car.north, car.east))
    _assert_landed_on(result, truck, 8.0)
    # the colour check leaves where to fly to the policy: it stays over the car, refused
    policy = PassThenStop((truck.north, truck.east), (car.north, car.east))
    result, events = _fly_to((car.north, car.east), "colour", tmp_path, policy=policy, max_steps=120)
    assert not result.landed and _of(events, EventKind.STOP_REFUSED) and not _of(events, EventKind.HANDOVER)


def test_after_refused_stops_with_nothing_confirmed_the_policy_is_sent_where_its_mask_also_sees_the_target(
        tmp_path: Path) -> None:
    truck, car = _truck_and_red_car()
    policy = SeesBoth((car.north, car.east), (truck.north, truck.east))
    result, events = _fly_to((car.north, car.east), "learned", tmp_path, policy=policy, max_steps=170)
    # the truck never passed under the vehicle: nothing confirmed, so the mask's other place is followed
    assert _of(events, EventKind.STOP_REFUSED) and not _of(events, EventKind.HANDOVER)
    [lead] = _of(events, EventKind.LEAD_STARTED)
    assert abs(lead["north_m"] - truck.north) < 1.0 and abs(lead["east_m"] - truck.east) < 1.0
    _assert_landed_on(result, truck, 8.0)
    # the flight review counts the lead among the landing check's events
    from flightapp.logs.review import format_summary, summarise

    (log,) = tmp_path.glob("*-check-learned*.mcap")
    check = summarise(log)["landing_check"]
    assert check["leads"] == 1 and check["refused"] == len(_of(events, EventKind.STOP_REFUSED)) >= 3
    assert "1 lead(s) followed after them" in format_summary(summarise(log))
    # the colour check does not redirect the policy: it stays over the car, refused
    policy = SeesBoth((car.north, car.east), (truck.north, truck.east))
    result, events = _fly_to((car.north, car.east), "colour", tmp_path, policy=policy, max_steps=120)
    assert not result.landed and _of(events, EventKind.STOP_REFUSED)
    assert not _of(events, EventKind.LEAD_STARTED)


def _without_attribute_head(tmp_path: Path) -> LearnedLandingCheck:
    shipped = load_verifier(DEFAULT_VERIFIER)
    plain = Verifier(replace(shipped.config, taught_colours=()))
    plain.load_state_dict(shipped.state_dict(), strict=False)
    save_verifier(plain, tmp_path / "plain", {})
    return LearnedLandingCheck(str(tmp_path / "plain"))


def test_without_an_attribute_head_the_learned_check_lets_a_stop_land_unchecked_and_logs_why(
        tmp_path: Path) -> None:
    car = next(o for o in default_scenario().world().objects if o.category == "car" and o.colour == "red")
    result, events = _fly_to((car.north, car.east), _without_attribute_head(tmp_path), tmp_path,
                             "land on the silver car")
    assert result.landed and result.policy_stopped
    assert _of(events, EventKind.CHECK_INACTIVE) == [{"check": "learned"}]
    assert not _of(events, EventKind.STOP_REFUSED)


def test_the_learned_check_judges_a_held_out_colour_by_the_colour_it_reads(tmp_path: Path) -> None:
    # silver is held out of everything the verifier was taught; its attribute head reads the colour, and
    # CSS silver is nearer a silver truck than any taught colour is
    world = default_scenario().world()
    red = world.target
    silver = next(o for o in world.objects if o.category == "truck" and o.colour == "silver")
    assert red is not None and red.category == "truck"
    refused, events = _fly_to((red.north, red.east), "learned", tmp_path, "land on the silver truck")
    assert not refused.landed and _of(events, EventKind.STOP_REFUSED)
    assert not _of(events, EventKind.CHECK_INACTIVE)
    landed, events = _fly_to((silver.north, silver.east), "learned", tmp_path, "land on the silver truck")
    assert landed.landed and landed.policy_stopped and not _of(events, EventKind.STOP_REFUSED)


def test_the_learned_check_refuses_unseen_stops_and_abstains_on_words_it_never_learnt(tmp_path: Path) -> None:
    check = make_landing_check("learned")
    assert check is not None
    assert check.reset("land on the red truck") is None
    assert not check.confirms(0.0, 0.0)  # nothing seen there yet
    assert check.explain(0.0, 0.0).startswith("no down view within 4 m")
    assert check.reset("land on the silver truck") is None  # the attribute head reads silver
    # without it, silver is a word the check cannot judge: it lets the policy decide, and says so in the
    # flight log
    plain = _without_attribute_head(tmp_path)
    note = plain.reset("land on the silver truck")
    assert note is not None and "'silver truck'" in note and "unchecked" in note
    assert plain.confirms(0.0, 0.0)


def test_the_flight_review_lists_the_refused_stops_and_what_the_check_saw(tmp_path: Path) -> None:
    from flightapp.logs.review import format_summary, summarise

    car = next(o for o in default_scenario().world().objects if o.category == "car" and o.colour == "red")
    result, events = _fly_to((car.north, car.east), "learned", tmp_path, max_steps=70)
    (log,) = tmp_path.glob("*.mcap")
    check = summarise(log)["landing_check"]
    assert not result.landed and check["refused"] == len(_of(events, EventKind.STOP_REFUSED)) >= 1
    assert check["handovers"] == 0  # the truck was never under the vehicle: no spot to send it to
    assert check["leads"] == 0  # GoAndStop's answers carry no sightings
    text = format_summary(summarise(log))
    assert f"{check['refused']} stop(s) refused by the landing check" in text
    assert "views within 4 m read an object" in text
