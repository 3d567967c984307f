"""Search-then-reach mission state machine, in the style of PX4's commander/failsafe.

Pure and clock-free: the runner calls ``step(StepInput)`` once per tick with the time, the step
index, vehicle facts, the policy's answer (or ``None`` when it missed its deadline), operator
events and the envelope verdict, and gets back a ``Decision``: the phase, one command for the app,
and the transitions (each with a reason) that happened in this step.

At most one rule fires per step, checked in priority order:

1. LANDED is absorbing; TAKEOVER is left only by an operator hand_back.
2. Flight mode change the app did not make, while airborne -> TAKEOVER ("pilot mode switch to X").
3. Operator takeover -> TAKEOVER; hard envelope violation -> TAKEOVER ("envelope: ...").
4. Shutdown request -> LAND ("shutdown") when airborne (hover first, never just stop).
5. Operator land request -> LAND.
6. Horizon (max_steps or max_duration_s since navigation began) -> ABORT ("horizon").
7. Operator hold / resume.
8. The phase's own rules (takeoff complete, grounding, stop, touchdown, policy silence ...).

Commands: HOVER and FLY_WAYPOINT are level-triggered (send that setpoint this tick); ARM_TAKEOFF,
LAND and RTL are edges (issued in one Decision, followed by WAIT while the autopilot carries them
out); STOP_COMMANDING means stop offboard and leave the vehicle to the operator; DONE means the
mission needs nothing more from the app.

Mode switches: the runner sets ``VehicleFacts.mode_changed_by_app`` for every change it caused,
including the autopilot's follow-ups of its own commands (PX4 goes TAKEOFF -> HOLD by itself after
an auto takeoff); anything else while airborne is treated as the pilot (or a PX4 failsafe) taking
over, which is the safe reading.
"""

from __future__ import annotations

import enum
import logging
import math
from dataclasses import dataclass, field

from mission.action import Waypoint

log = logging.getLogger(__name__)


class Phase(enum.Enum):
    PREFLIGHT = "preflight"
    TAKEOFF = "takeoff"
    SEARCH = "search"  # target not yet grounded in a view
    REACH = "reach"  # target grounded; flying to it
    LAND = "land"
    LANDED = "landed"
    HOLD = "hold"  # operator asked to hover; resume returns to the phase held from
    TAKEOVER = "takeover"  # operator has control; left only by an explicit hand_back
    ABORT = "abort"  # mission failed: hover, then RTL or land

    @property
    def terminal(self) -> bool:
        """The mission's outcome is decided (TAKEOVER unless the operator hands back)."""
        return self in (Phase.LANDED, Phase.ABORT, Phase.TAKEOVER)


class Command(enum.Enum):
    NONE = "none"  # nothing to do this tick (kept for runners that need a neutral value)
    ARM_TAKEOFF = "arm_takeoff"
    WAIT = "wait"  # let the autopilot carry on with the last action
    FLY_WAYPOINT = "fly_waypoint"  # Decision.waypoint holds it
    HOVER = "hover"  # zero body-velocity setpoint
    LAND = "land"
    RTL = "rtl"
    STOP_COMMANDING = "stop_commanding"  # operator has control: send nothing
    DONE = "done"


class AbortAction(enum.Enum):
    RTL = "rtl"
    LAND = "land"  # land where it is ("land at home" = RTL with PX4's RTL_LAND_DELAY 0)


@dataclass(frozen=True)
class StateMachineConfig:
    stop_threshold: float = 0.5  # stop_prob strictly above this lands (in REACH only)
    grounding_steps_to_reach: int = 2  # consecutive grounded answers to enter REACH
    lost_steps_to_search: int = 3  # consecutive ungrounded answers in REACH to fall back to SEARCH
    policy_yield_s: float = 5.0  # no policy answer for longer than this -> TAKEOVER
    max_steps: int = 200  # horizon, counted from navigation start (first entry to SEARCH)
    max_duration_s: float = 600.0
    takeoff_altitude_m: float = 10.0
    takeoff_altitude_tolerance_m: float = 1.0
    takeoff_timeout_s: float = 60.0
    land_hover_s: float = 1.0  # settle in a hover before the LAND command
    abort_hover_s: float = 3.0  # hover before the abort action
    abort_action: AbortAction = AbortAction.RTL
    # A vehicle found already flying belongs to whoever flies it (e.g. the app was killed and
    # restarted): the app takes control of it only when the operator explicitly asks.
    take_control_airborne: bool = False

    def __post_init__(self) -> None:
        if not 0.0 <= self.stop_threshold < 1.0:
            raise ValueError(f"stop_threshold must be in [0, 1), got {self.stop_threshold!r}")
        for name in ("grounding_steps_to_reach", "lost_steps_to_search", "max_steps"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)!r}")
        for name in ("policy_yield_s", "max_duration_s", "takeoff_altitude_m", "takeoff_timeout_s"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)!r}")
        for name in ("takeoff_altitude_tolerance_m", "land_hover_s", "abort_hover_s"):
            if not getattr(self, name) >= 0:
                raise ValueError(f"{name} must be >= 0, got {getattr(self, name)!r}")


@dataclass(frozen=True)
class VehicleFacts:
    armed: bool
    in_air: bool
    landed: bool
    altitude_m: float  # above home
    flight_mode: str  # e.g. "OFFBOARD", "POSCTL"
    mode_changed_by_app: bool = True  # whether the app made the last mode change


@dataclass(frozen=True)
class PolicyOutput:
    waypoint: Waypoint
    stop_prob: float
    grounded: bool  # target grounded in the current view
    grounding_confidence: float | None = None  # logged only


@dataclass(frozen=True)
class OperatorEvents:
    takeover: bool = False
    hand_back: bool = False
    hold: bool = False
    resume: bool = False
    land: bool = False
    shutdown: bool = False  # Ctrl-C / SIGTERM


NO_EVENTS = OperatorEvents()


@dataclass(frozen=True)
class StepInput:
    time_s: float
    step: int
    vehicle: VehicleFacts
    policy: PolicyOutput | None = None  # None: no answer by the deadline (or not asked)
    policy_silence_s: float = 0.0  # time since the policy last answered
    operator: OperatorEvents = NO_EVENTS
    envelope_violation: str | None = None  # reasons of a hard envelope verdict, None if none


@dataclass(frozen=True)
class Transition:
    from_phase: Phase
    to_phase: Phase
    reason: str
    time_s: float
    step: int


@dataclass(frozen=True)
class Decision:
    phase: Phase
    command: Command
    reason: str  # why this command
    waypoint: Waypoint | None = None  # set with FLY_WAYPOINT
    transitions: tuple[Transition, ...] = ()

    @property
    def terminal(self) -> bool:
        return self.phase.terminal


@dataclass(frozen=True)
class MissionOutcome:
    """What the machine knows; success itself is judged by the app from the distance to the target."""

    phase: Phase
    terminal: bool
    final_reason: str | None  # reason of the transition into the terminal phase
    policy_stopped: bool  # LAND was entered because the policy predicted stop
    success_candidate: bool  # LANDED after a policy stop


_NAV = (Phase.SEARCH, Phase.REACH)
_HOLDABLE = (Phase.TAKEOFF, Phase.SEARCH, Phase.REACH, Phase.LAND)
_HORIZON = (Phase.SEARCH, Phase.REACH, Phase.HOLD)


@dataclass
class _Sub:
    """Per-phase bookkeeping, reset on every transition."""

    entered_s: float = 0.0
    action_sent: bool = False  # the edge command of this phase was issued
    hover_pending: bool = False  # TAKEOVER: send one hover before going quiet
    grounded_streak: int = 0
    lost_streak: int = 0


@dataclass
class MissionStateMachine:
    config: StateMachineConfig = field(default_factory=StateMachineConfig)
    phase: Phase = Phase.PREFLIGHT

    def __post_init__(self) -> None:
        self._history: list[Transition] = []
        self._step_transitions: list[Transition] = []
        self._sub = _Sub()
        self._last_mode: str | None = None
        self._nav_start: tuple[float, int] | None = None  # (time_s, step)
        self._held_from: Phase | None = None
        self._land_reason: str | None = None
        self._policy_stopped = False
        self._final_reason: str | None = None
        self._inp: StepInput | None = None

    # -- public -------------------------------------------------------------------------------

    @property
    def history(self) -> tuple[Transition, ...]:
        return tuple(self._history)

    @property
    def terminal(self) -> bool:
        return self.phase.terminal

    @property
    def final_reason(self) -> str | None:
        return self._final_reason if self.phase.terminal else None

    @property
    def outcome(self) -> MissionOutcome:
        return MissionOutcome(
            phase=self.phase,
            terminal=self.terminal,
            final_reason=self.final_reason,
            policy_stopped=self._policy_stopped,
            success_candidate=self.phase is Phase.LANDED and self._policy_stopped,
        )

    def step(self, inp: StepInput) -> Decision:
        self._inp = inp
        self._step_transitions = []
        try:
            command, reason, waypoint = self._step(inp)
        finally:
            self._last_mode = inp.vehicle.flight_mode
        return Decision(self.phase, command, reason, waypoint, tuple(self._step_transitions))

    # -- rules --------------------------------------------------------------------------------

    def _step(self, inp: StepInput) -> tuple[Command, str, Waypoint | None]:
        v, ops, ph = inp.vehicle, inp.operator, self.phase

        if ph is Phase.LANDED:
            return self._command(inp)
        if ph is Phase.TAKEOVER:
            if ops.hand_back:
                # Re-ground from scratch: whatever the policy saw before the takeover is stale.
                self._enter(Phase.SEARCH if v.in_air else Phase.PREFLIGHT, "operator hand back")
            return self._command(inp)

        if (
            v.in_air
            and ph is not Phase.PREFLIGHT
            and self._last_mode is not None
            and v.flight_mode != self._last_mode
            and not v.mode_changed_by_app
        ):
            self._enter(Phase.TAKEOVER, f"pilot mode switch to {v.flight_mode}")
            return self._command(inp)
        if ops.takeover:
            self._enter(Phase.TAKEOVER, "operator takeover", hover_first=True)
            return self._command(inp)
        if inp.envelope_violation is not None and ph is not Phase.PREFLIGHT:
            self._enter(Phase.TAKEOVER, f"envelope: {inp.envelope_violation}", hover_first=True)
            return self._command(inp)
        if ph is Phase.ABORT:
            return self._command(inp)  # already failing safe; only the operator can change that

        if ops.shutdown and ph is not Phase.LAND:
            self._policy_stopped = False
            if v.in_air:
                self._land_reason = "shutdown"
                self._enter(Phase.LAND, "shutdown")
            else:
                self._enter(Phase.ABORT, "shutdown")
            return self._command(inp)
        if ops.land and ph is not Phase.LAND and v.in_air:
            self._policy_stopped = False
            self._land_reason = "operator land request"
            self._enter(Phase.LAND, "operator land request")
            return self._command(inp)
        horizon = self._horizon_reason(inp)
        if horizon is not None:
            self._enter(Phase.ABORT, horizon)
            return self._command(inp)
        if ops.hold and ph in _HOLDABLE and v.in_air:
            self._held_from = ph
            self._enter(Phase.HOLD, "operator hold")
            return self._command(inp)
        if ops.resume and ph is Phase.HOLD:
            back = self._held_from or Phase.SEARCH
            self._enter(back, "operator resume")
            return self._command(inp)

        self._phase_rules(inp)
        return self._command(inp)

    def _horizon_reason(self, inp: StepInput) -> str | None:
        # LAND is exempt: the stop was already decided and aborting a landing in progress is riskier.
        if self.phase not in _HORIZON or self._nav_start is None:
            return None
        t0, s0 = self._nav_start
        if inp.step - s0 >= self.config.max_steps or inp.time_s - t0 >= self.config.max_duration_s:
            return "horizon"
        return None

    def _phase_rules(self, inp: StepInput) -> None:
        cfg, v, ph, sub = self.config, inp.vehicle, self.phase, self._sub
        takeoff_done = v.in_air and v.altitude_m >= cfg.takeoff_altitude_m - cfg.takeoff_altitude_tolerance_m

        if ph is Phase.PREFLIGHT:
            if v.in_air and not cfg.take_control_airborne:
                self._enter(Phase.TAKEOVER, "vehicle already airborne: not taking control")
            elif takeoff_done:
                self._enter(Phase.SEARCH, "already airborne: taking control as asked")
            else:
                self._enter(Phase.TAKEOFF, "start")
        elif ph is Phase.TAKEOFF:
            if takeoff_done:
                self._enter(Phase.SEARCH, f"takeoff complete at {v.altitude_m:.1f} m")
            elif inp.time_s - sub.entered_s > cfg.takeoff_timeout_s:
                self._enter(Phase.ABORT, "takeoff timeout")
        elif ph in _NAV:
            p = inp.policy
            if p is None:
                if inp.policy_silence_s > cfg.policy_yield_s:
                    self._enter(Phase.TAKEOVER, "policy silent", hover_first=True)
                return  # a missed deadline neither builds nor breaks a grounding streak
            if ph is Phase.SEARCH:
                sub.grounded_streak = sub.grounded_streak + 1 if p.grounded else 0
                if sub.grounded_streak >= cfg.grounding_steps_to_reach:
                    self._enter(Phase.REACH, f"target grounded for {sub.grounded_streak} steps")
            else:
                if p.stop_prob > cfg.stop_threshold:
                    self._policy_stopped = True
                    self._land_reason = "policy stop"
                    self._enter(Phase.LAND, f"stop p={p.stop_prob:.2f} > {cfg.stop_threshold:.2f}")
                    return
                sub.lost_streak = 0 if p.grounded else sub.lost_streak + 1
                if sub.lost_streak >= cfg.lost_steps_to_search:
                    self._enter(Phase.SEARCH, f"grounding lost for {sub.lost_streak} steps")
        elif ph is Phase.LAND:
            if v.landed and not v.armed:
                why = (
                    "touchdown" if self._land_reason == "policy stop" else f"touchdown ({self._land_reason})"
                )
                self._enter(Phase.LANDED, why)

    # -- commands -----------------------------------------------------------------------------

    def _command(self, inp: StepInput) -> tuple[Command, str, Waypoint | None]:
        cfg, v, ph, sub = self.config, inp.vehicle, self.phase, self._sub
        in_phase_s = inp.time_s - sub.entered_s

        if ph is Phase.PREFLIGHT:
            return Command.WAIT, "preflight", None
        if ph is Phase.TAKEOFF:
            return self._edge(Command.ARM_TAKEOFF, f"take off to {cfg.takeoff_altitude_m:.1f} m")
        if ph in _NAV:
            p = inp.policy
            if p is None:
                return Command.HOVER, "policy deadline missed", None
            if not all(math.isfinite(x) for x in (p.waypoint.dx, p.waypoint.dz, p.waypoint.dyaw)):
                return Command.HOVER, "policy waypoint not finite", None
            why = "fly waypoint"
            if ph is Phase.SEARCH and p.stop_prob > cfg.stop_threshold:
                why = "stop ignored: target not grounded"
            return Command.FLY_WAYPOINT, why, p.waypoint
        if ph is Phase.LAND:
            if in_phase_s < cfg.land_hover_s:
                return Command.HOVER, "settle before landing", None
            return self._edge(Command.LAND, f"land ({self._land_reason})")
        if ph is Phase.HOLD:
            return Command.HOVER, "operator hold", None
        if ph is Phase.TAKEOVER:
            if sub.hover_pending:
                sub.hover_pending = False
                return Command.HOVER, "hover, then yield to the operator", None
            return Command.STOP_COMMANDING, "operator has control", None
        if ph is Phase.ABORT:
            if v.landed or not v.in_air:
                if not v.armed:
                    return Command.DONE, "on the ground, disarmed", None
                return self._edge(Command.LAND, "disarm on the ground")
            if in_phase_s < cfg.abort_hover_s:
                return Command.HOVER, "hover before abort action", None
            action = Command.RTL if cfg.abort_action is AbortAction.RTL else Command.LAND
            return self._edge(action, f"abort: {action.value}")
        return Command.DONE, "landed", None  # LANDED

    def _edge(self, command: Command, reason: str) -> tuple[Command, str, Waypoint | None]:
        if self._sub.action_sent:
            return Command.WAIT, f"waiting: {reason}", None
        self._sub.action_sent = True
        return command, reason, None

    def _enter(self, to: Phase, reason: str, *, hover_first: bool = False) -> None:
        inp = self._inp
        assert inp is not None
        t = Transition(self.phase, to, reason, inp.time_s, inp.step)
        log.info("%s -> %s: %s (t=%.2f s, step %d)", t.from_phase.value, to.value, reason, t.time_s, t.step)
        self._history.append(t)
        self._step_transitions.append(t)
        self.phase = to
        self._sub = _Sub(entered_s=inp.time_s, hover_pending=hover_first)
        if to is Phase.SEARCH and self._nav_start is None:
            self._nav_start = (inp.time_s, inp.step)
        if to in (Phase.SEARCH, Phase.PREFLIGHT):
            self._policy_stopped = False  # a fresh attempt (hand-back) is judged on its own stop
        if to.terminal:
            self._final_reason = reason


__all__ = [
    "NO_EVENTS",
    "AbortAction",
    "Command",
    "Decision",
    "MissionOutcome",
    "MissionStateMachine",
    "OperatorEvents",
    "Phase",
    "PolicyOutput",
    "StateMachineConfig",
    "StepInput",
    "Transition",
    "VehicleFacts",
]
