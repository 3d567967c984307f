"""Mission state machine: transition table, timeouts, operator events, TAKEOVER stickiness."""

from __future__ import annotations

import math
from dataclasses import replace

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from mission.action import Waypoint
from mission.state_machine import (
    AbortAction,
    Command,
    MissionStateMachine,
    OperatorEvents,
    Phase,
    PolicyOutput,
    StateMachineConfig,
    StepInput,
    VehicleFacts,
)

CFG = StateMachineConfig(
    grounding_steps_to_reach=2, lost_steps_to_search=3, max_steps=50, max_duration_s=100.0, land_hover_s=1.0
)
WP = Waypoint(2.0, 0.0, 0.1)
GROUND = VehicleFacts(armed=False, in_air=False, landed=True, altitude_m=0.0, flight_mode="READY")
AIR = VehicleFacts(armed=True, in_air=True, landed=False, altitude_m=10.0, flight_mode="OFFBOARD")
TOUCHDOWN = VehicleFacts(armed=False, in_air=False, landed=True, altitude_m=0.0, flight_mode="LAND")


def pol(stop: float = 0.0, grounded: bool = False) -> PolicyOutput:
    return PolicyOutput(WP, stop, grounded)


class Driver:
    """Feeds the machine with a running step index and clock (1 s per step by default)."""

    def __init__(self, cfg: StateMachineConfig = CFG) -> None:
        self.sm = MissionStateMachine(cfg)
        self.t = 0.0
        self.k = 0

    def __call__(self, vehicle=AIR, policy=None, dt: float = 1.0, **kw):
        d = self.sm.step(StepInput(self.t, self.k, vehicle, policy, **kw))
        self.t += dt
        self.k += 1
        return d

    def to_search(self):
        assert self(GROUND).command is Command.ARM_TAKEOFF
        d = self(AIR)
        assert d.phase is Phase.SEARCH
        return d

    def to_reach(self):
        self.to_search()
        self(policy=pol(grounded=True))
        d = self(policy=pol(grounded=True))
        assert d.phase is Phase.REACH
        return d


def test_preflight_takeoff_search():
    drv = Driver()
    d = drv(GROUND)
    assert (d.phase, d.command) == (Phase.TAKEOFF, Command.ARM_TAKEOFF)
    assert [(t.from_phase, t.to_phase, t.reason) for t in d.transitions] == [
        (Phase.PREFLIGHT, Phase.TAKEOFF, "start")
    ]
    climbing = replace(AIR, altitude_m=4.0)
    assert drv(climbing).command is Command.WAIT  # takeoff is an edge command, issued once
    d = drv(AIR)
    assert d.phase is Phase.SEARCH and d.transitions[0].reason.startswith("takeoff complete")
    assert d.transitions[0].step == 2 and d.transitions[0].time_s == 2.0


def test_already_airborne_is_not_taken_over_unless_asked():
    d = Driver()(AIR)
    assert d.phase is Phase.TAKEOVER and d.command is Command.STOP_COMMANDING
    assert d.transitions[0].reason == "vehicle already airborne: not taking control"
    d = Driver(replace(CFG, take_control_airborne=True))(AIR)
    assert d.phase is Phase.SEARCH and d.transitions[0].reason.startswith("already airborne: taking control")


def test_takeoff_timeout_aborts():
    drv = Driver(replace(CFG, takeoff_timeout_s=5.0))
    drv(GROUND)
    for _ in range(5):
        assert drv(GROUND).phase is Phase.TAKEOFF
    d = drv(GROUND)
    assert d.phase is Phase.ABORT and drv.sm.final_reason == "takeoff timeout"
    assert d.command is Command.DONE  # never left the ground, disarmed


def test_search_flies_waypoints_and_grounding_streak_enters_reach():
    drv = Driver()
    drv.to_search()
    d = drv(policy=pol(grounded=True))
    assert (d.phase, d.command, d.waypoint) == (Phase.SEARCH, Command.FLY_WAYPOINT, WP)
    d = drv(policy=pol(grounded=False))  # streak broken
    assert d.phase is Phase.SEARCH
    drv(policy=pol(grounded=True))
    d = drv(policy=pol(grounded=True))
    assert d.phase is Phase.REACH and d.command is Command.FLY_WAYPOINT
    assert d.transitions[0].reason == "target grounded for 2 steps"


def test_missed_deadline_neither_builds_nor_breaks_streak():
    drv = Driver()
    drv.to_search()
    drv(policy=pol(grounded=True))
    d = drv(policy=None, policy_silence_s=1.0)
    assert (d.phase, d.command, d.reason) == (Phase.SEARCH, Command.HOVER, "policy deadline missed")
    assert drv(policy=pol(grounded=True)).phase is Phase.REACH


def test_stop_in_search_does_not_land():
    drv = Driver()
    drv.to_search()
    for _ in range(5):
        d = drv(policy=pol(stop=0.99, grounded=False))
        assert d.phase is Phase.SEARCH and d.command is Command.FLY_WAYPOINT
        assert d.reason == "stop ignored: target not grounded"
    # A single grounded step with stop is still not enough: REACH needs the streak first.
    assert drv(policy=pol(stop=0.99, grounded=True)).phase is Phase.SEARCH


def test_stop_in_reach_lands_then_touchdown_is_success_candidate():
    drv = Driver()
    drv.to_reach()
    assert drv(policy=pol(stop=0.5, grounded=True)).phase is Phase.REACH  # threshold is strict
    d = drv(policy=pol(stop=0.8, grounded=True), dt=0.5)
    assert d.phase is Phase.LAND and d.command is Command.HOVER  # settle first
    assert d.transitions[0].reason == "stop p=0.80 > 0.50"
    assert drv(dt=0.5).command is Command.HOVER
    assert drv().command is Command.LAND
    assert drv(replace(AIR, flight_mode="LAND", mode_changed_by_app=True)).command is Command.WAIT
    assert drv(replace(TOUCHDOWN, armed=True)).phase is Phase.LAND  # must also disarm
    d = drv(TOUCHDOWN)
    assert d.phase is Phase.LANDED and d.transitions[0].reason == "touchdown"
    out = drv.sm.outcome
    assert out.terminal and out.success_candidate and out.policy_stopped and out.final_reason == "touchdown"
    assert drv(TOUCHDOWN, operator=OperatorEvents(takeover=True)).phase is Phase.LANDED


def test_losing_grounding_returns_to_search():
    drv = Driver()
    drv.to_reach()
    drv(policy=pol(grounded=False))
    drv(policy=pol(grounded=False))
    drv(policy=pol(grounded=True))  # resets the lost streak
    drv(policy=pol(grounded=False))
    drv(policy=pol(grounded=False))
    d = drv(policy=pol(grounded=False))
    assert d.phase is Phase.SEARCH and d.transitions[0].reason == "grounding lost for 3 steps"
    # Back in SEARCH the grounding streak starts again from zero.
    assert drv(policy=pol(grounded=True)).phase is Phase.SEARCH


def test_policy_silence_yields_to_operator():
    drv = Driver()
    drv.to_search()
    assert drv(policy_silence_s=5.0).phase is Phase.SEARCH  # not longer than policy_yield_s yet
    d = drv(policy_silence_s=5.1)
    assert d.phase is Phase.TAKEOVER and d.transitions[0].reason == "policy silent"
    assert d.command is Command.HOVER  # hover, then yield
    assert drv(policy=pol()).command is Command.STOP_COMMANDING


@pytest.mark.parametrize("by", ["steps", "seconds"])
def test_horizon_aborts(by):
    cfg = (
        replace(CFG, max_steps=10, max_duration_s=1000.0)
        if by == "steps"
        else replace(CFG, max_steps=10_000, max_duration_s=10.0)
    )
    drv = Driver(cfg)
    nav = drv.to_search().transitions[0]
    dt = 1.0
    while True:
        d = drv(policy=pol(), dt=dt)
        if d.phase is not Phase.SEARCH:
            break
    assert d.phase is Phase.ABORT and d.transitions[0].reason == "horizon"
    assert drv.sm.final_reason == "horizon" and drv.sm.terminal
    if by == "steps":
        assert d.transitions[0].step - nav.step == 10
    else:
        assert d.transitions[0].time_s - nav.time_s == pytest.approx(10.0)


def test_horizon_counts_during_hold():
    drv = Driver(replace(CFG, max_steps=5))
    drv.to_search()
    drv(operator=OperatorEvents(hold=True))
    phases = [drv().phase for _ in range(6)]
    assert Phase.ABORT in phases


def test_abort_hovers_then_rtl_or_land():
    for action, cmd in ((AbortAction.RTL, Command.RTL), (AbortAction.LAND, Command.LAND)):
        drv = Driver(replace(CFG, max_steps=3, abort_hover_s=2.0, abort_action=action))
        drv.to_search()
        cmds = [drv(policy=pol()).command for _ in range(7)]
        assert cmds == [Command.FLY_WAYPOINT] * 2 + [
            Command.HOVER,
            Command.HOVER,
            cmd,
            Command.WAIT,
            Command.WAIT,
        ]
        assert drv(TOUCHDOWN).command is Command.DONE
        assert drv.sm.phase is Phase.ABORT and not drv.sm.outcome.success_candidate


def test_pilot_mode_switch_takes_over_and_stops_commanding():
    drv = Driver()
    drv.to_reach()
    d = drv(
        replace(AIR, flight_mode="POSCTL", mode_changed_by_app=False), policy=pol(stop=0.9, grounded=True)
    )
    assert d.phase is Phase.TAKEOVER and d.command is Command.STOP_COMMANDING
    assert d.transitions[0].reason == "pilot mode switch to POSCTL"
    assert drv.sm.final_reason == "pilot mode switch to POSCTL"


def test_app_mode_change_is_not_a_takeover():
    drv = Driver()
    drv.to_search()
    d = drv(replace(AIR, flight_mode="HOLD", mode_changed_by_app=True))
    assert d.phase is Phase.SEARCH
    # Same mode as last step, even if the flag says otherwise: no change happened.
    assert drv(replace(AIR, flight_mode="HOLD", mode_changed_by_app=False)).phase is Phase.SEARCH


def test_hand_back_leaves_takeover_and_regrounds():
    drv = Driver()
    drv.to_reach()
    drv(operator=OperatorEvents(takeover=True))
    assert drv.sm.phase is Phase.TAKEOVER and drv.sm.final_reason == "operator takeover"
    d = drv(operator=OperatorEvents(hand_back=True))
    assert d.phase is Phase.SEARCH and d.transitions[0].reason == "operator hand back"
    assert not drv.sm.terminal and drv.sm.final_reason is None
    assert drv(policy=pol(grounded=True)).phase is Phase.SEARCH  # streak restarted
    on_ground = Driver()
    on_ground.to_search()
    on_ground(operator=OperatorEvents(takeover=True))
    assert on_ground(TOUCHDOWN, operator=OperatorEvents(hand_back=True)).phase is Phase.PREFLIGHT
    assert on_ground(GROUND).phase is Phase.TAKEOFF


def test_envelope_violation_hovers_then_yields():
    drv = Driver()
    drv.to_search()
    d = drv(policy=pol(), envelope_violation="battery 15% below reserve 20%")
    assert d.phase is Phase.TAKEOVER and d.command is Command.HOVER
    assert d.transitions[0].reason == "envelope: battery 15% below reserve 20%"
    assert drv().command is Command.STOP_COMMANDING


@pytest.mark.parametrize("start", ["search", "reach", "hold"])
def test_shutdown_hovers_then_lands(start):
    drv = Driver()
    drv.to_reach() if start == "reach" else drv.to_search()
    if start == "hold":
        drv(operator=OperatorEvents(hold=True))
    d = drv(policy=pol(), operator=OperatorEvents(shutdown=True))
    assert d.phase is Phase.LAND and d.transitions[0].reason == "shutdown"
    assert d.command is Command.HOVER
    assert (
        drv(operator=OperatorEvents(shutdown=True)).command is Command.LAND
    )  # repeated request: still landing
    drv(TOUCHDOWN)
    out = drv.sm.outcome
    assert (
        out.phase is Phase.LANDED and not out.success_candidate and out.final_reason == "touchdown (shutdown)"
    )


def test_shutdown_on_ground_aborts_without_flying():
    d = Driver()(GROUND, operator=OperatorEvents(shutdown=True))
    assert d.phase is Phase.ABORT and d.command is Command.DONE


def test_operator_land_request():
    drv = Driver()
    drv.to_search()
    d = drv(operator=OperatorEvents(land=True))
    assert d.phase is Phase.LAND and d.transitions[0].reason == "operator land request"
    assert not drv.sm.outcome.policy_stopped


def test_hold_and_resume_return_to_previous_phase():
    drv = Driver()
    drv.to_reach()
    d = drv(policy=pol(stop=0.9, grounded=True), operator=OperatorEvents(hold=True))
    assert d.phase is Phase.HOLD and d.command is Command.HOVER  # hold wins over the stop
    assert drv(policy=pol(stop=0.9, grounded=True)).phase is Phase.HOLD
    d = drv(operator=OperatorEvents(resume=True))
    assert d.phase is Phase.REACH and d.transitions[0].reason == "operator resume"


def test_non_finite_waypoint_hovers():
    drv = Driver()
    drv.to_search()
    d = drv(policy=PolicyOutput(Waypoint(math.nan, 0.0, 0.0), 0.0, False))
    assert d.command is Command.HOVER and d.waypoint is None


def test_history_records_every_transition_in_order():
    drv = Driver()
    drv.to_reach()
    drv(policy=pol(stop=0.9, grounded=True))
    drv()
    drv(TOUCHDOWN)
    assert [t.to_phase for t in drv.sm.history] == [
        Phase.TAKEOFF,
        Phase.SEARCH,
        Phase.REACH,
        Phase.LAND,
        Phase.LANDED,
    ]
    assert all(t.reason for t in drv.sm.history)
    assert [t.step for t in drv.sm.history] == sorted(t.step for t in drv.sm.history)


def test_config_validation():
    with pytest.raises(ValueError, match="stop_threshold"):
        StateMachineConfig(stop_threshold=1.5)
    with pytest.raises(ValueError, match="grounding_steps_to_reach"):
        StateMachineConfig(grounding_steps_to_reach=0)


# -- property: nothing but hand_back leaves TAKEOVER --------------------------------------------------

vehicles = st.builds(
    VehicleFacts,
    armed=st.booleans(),
    in_air=st.booleans(),
    landed=st.booleans(),
    altitude_m=st.one_of(st.floats(-10, 200), st.just(math.nan)),
    flight_mode=st.sampled_from(["OFFBOARD", "POSCTL", "HOLD", "LAND", "RTL", "MANUAL"]),
    mode_changed_by_app=st.booleans(),
)
policies = st.one_of(
    st.none(),
    st.builds(
        PolicyOutput,
        st.builds(Waypoint, st.floats(allow_nan=True), st.floats(allow_nan=True), st.floats(allow_nan=True)),
        st.one_of(st.floats(0, 1), st.just(math.nan)),
        st.booleans(),
    ),
)
events_without_hand_back = st.builds(
    OperatorEvents,
    takeover=st.booleans(),
    hand_back=st.just(False),
    hold=st.booleans(),
    resume=st.booleans(),
    land=st.booleans(),
    shutdown=st.booleans(),
)
step_inputs = st.tuples(
    vehicles,
    policies,
    st.floats(0, 100),
    events_without_hand_back,
    st.one_of(st.none(), st.just("non-finite setpoint")),
    st.floats(0, 50),
)


@settings(max_examples=150, deadline=None)
@given(st.sampled_from(["pilot", "operator", "envelope", "silence"]), st.lists(step_inputs, max_size=30))
def test_takeover_is_sticky_without_hand_back(entry, seq):
    drv = Driver(replace(CFG, max_steps=5, max_duration_s=5.0))
    drv.to_reach()
    if entry == "pilot":
        drv(replace(AIR, flight_mode="ALTCTL", mode_changed_by_app=False))
    elif entry == "operator":
        drv(operator=OperatorEvents(takeover=True))
    elif entry == "envelope":
        drv(envelope_violation="geofence")
    else:
        drv(policy_silence_s=60.0)
    assert drv.sm.phase is Phase.TAKEOVER
    reason = drv.sm.final_reason
    n_hist = len(drv.sm.history)
    for vehicle, policy, silence, ops, violation, dt in seq:
        d = drv(vehicle, policy, dt=dt, policy_silence_s=silence, operator=ops, envelope_violation=violation)
        assert d.phase is Phase.TAKEOVER and d.transitions == ()
        assert d.command in (Command.HOVER, Command.STOP_COMMANDING)
    assert len(drv.sm.history) == n_hist and drv.sm.final_reason == reason
    if seq:
        assert d.command is Command.STOP_COMMANDING


@settings(max_examples=150, deadline=None)
@given(st.lists(step_inputs, max_size=40))
def test_any_input_sequence_gives_well_formed_decisions(seq):
    drv = Driver(replace(CFG, max_steps=8))
    for vehicle, policy, silence, ops, violation, dt in seq:
        before = drv.sm.phase
        d = drv(vehicle, policy, dt=dt, policy_silence_s=silence, operator=ops, envelope_violation=violation)
        assert len(d.transitions) <= 1
        if d.transitions:
            assert d.transitions[0].from_phase is before and d.transitions[0].to_phase is d.phase
            assert d.transitions[0].reason
        else:
            assert d.phase is before
        assert (d.waypoint is not None) == (d.command is Command.FLY_WAYPOINT)
        if d.command is Command.FLY_WAYPOINT:
            assert d.phase in (Phase.SEARCH, Phase.REACH)
        if before is Phase.SEARCH:
            assert d.phase is not Phase.LAND or d.transitions[0].reason in (
                "shutdown",
                "operator land request",
            )
        if before is Phase.LANDED:
            assert d.phase is Phase.LANDED and d.command is Command.DONE
