"""The asyncio mission runner: sensors -> observation -> policy -> state machine -> envelope -> vehicle.

One replanning step per ActionSpec.period_s: capture both images with the pose they were taken
at, ask the policy (with a deadline), step the state machine, then stream body-velocity/yaw-rate
setpoints at `setpoint_hz` toward the waypoint anchored to the capture pose. Between replans every
setpoint tick still watches the flight mode, so a pilot's switch stops commanding within one tick.
The logger sits beside every arrow.
"""

from __future__ import annotations

import asyncio
import math
import time
from dataclasses import asdict, dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np
import pymap3d

from flightapp.common.jpeg import encode_jpeg
from flightapp.flight.camera_health import CameraHealth
from flightapp.flight.cameras.protocol import CameraSource
from flightapp.flight.vehicles.protocol import Telemetry, Vehicle, VehicleError
from flightapp.policies.overrides import config_dicts
from flightapp.policies.protocol import Observation, Policy, PolicyResult, PolicyUnavailable
from mission import envelope
from mission.action import DEFAULT_ACTION_SPEC, ActionSpec, Waypoint, waypoint_endpoint
from mission.angles import wrap_pi
from mission.envelope import EnvelopeContext, EnvelopeVerdict, Setpoint
from mission.leads import LeadsConfig, LeadTracker
from mission.search import SearchPlan, parse_compass
from mission.spec import MissionSpec, RoughTarget, direction_prior
from mission.state_machine import (
    Command,
    Decision,
    MissionOutcome,
    MissionStateMachine,
    OperatorEvents,
    Phase,
    StepInput,
    VehicleFacts,
)

if TYPE_CHECKING:
    from flightapp.policies.landing.checks import LandingCheck

# Modes the autopilot may show as a consequence of each app command (PX4 goes TAKEOFF -> HOLD by
# itself, LAND -> disarmed/READY, RTL -> LAND ...). Any other change while airborne is the pilot.
_EXPECTED_MODES: dict[str, frozenset[str]] = {
    "none": frozenset({"HOLD", "READY", "TAKEOFF", "LAND", "POSCTL", "UNKNOWN", "MANUAL"}),
    "takeoff": frozenset({"TAKEOFF", "HOLD", "READY"}),
    "offboard": frozenset({"OFFBOARD"}),
    "hold": frozenset({"HOLD"}),
    "land": frozenset({"LAND", "HOLD", "READY"}),
    "rtl": frozenset({"RTL", "LAND", "HOLD", "READY"}),
}


class OperatorInbox:
    """Operator requests (keys, monitor, signals) collected between ticks; read once per tick."""

    def __init__(self) -> None:
        self._pending: dict[str, bool] = {}
        self.log: list[tuple[float, str]] = []

    def post(self, event: str) -> None:
        """event: takeover | hand_back | hold | resume | land | shutdown."""
        if event not in OperatorEvents.__dataclass_fields__:
            raise ValueError(f"unknown operator event {event!r}")
        self._pending[event] = True
        self.log.append((time.time(), event))

    def take(self) -> OperatorEvents:
        events, self._pending = self._pending, {}
        return OperatorEvents(**events)

    @property
    def has_pending(self) -> bool:
        return bool(self._pending)


@dataclass(frozen=True)
class FlightConfig:
    """The runner's own tuning: what it does once a redirecting landing check (LandingCheck.redirects)
    has refused the policy's stops. Mission TOML ``[config.flight]``."""

    #: Refused stops after which the prior's area moves to where the landing check has confirmed the
    #: target or, while it has confirmed nothing, to where the policy's target mask sees the named object
    #: away from the refused spots (a lead, mission/leads.py): refused over the wrong object, FreqNav
    #: lingers there.
    refusals_before_handover: int = 3
    #: Radius (m) of the prior's area around the check's confirmed spot (the size of freqnav-assisted's
    #: handover area around the baseline's confirmed object).
    handover_radius_m: float = 10.0
    #: Agreeing sightings that start a lead after refused stops: hovering over the refused object, FreqNav
    #: looks at it, and another place enters its view now and then but rarely twice in a row, so one is
    #: enough (a search asks for LeadsConfig.confirm_sightings).
    stuck_lead_confirm: int = 1


@dataclass
class RunnerConfig:
    action: ActionSpec = DEFAULT_ACTION_SPEC
    setpoint_hz: float = 10.0
    connect_timeout_s: float = 30.0
    settle_timeout_s: float = 240.0  # after the horizon: time allowed for an RTL or landing to finish
    # Evaluation ends an episode when it is decided as a failure instead of flying the abort (RTL):
    # TravelUAV scores where the agent was when its episode ended, not where it was flown afterwards.
    fly_abort: bool = True
    take_control_airborne: bool = False  # see StateMachineConfig: off unless the operator asks
    flight: FlightConfig = FlightConfig()
    leads: LeadsConfig = field(default_factory=LeadsConfig)  # the lead tracker's (mission/leads.py)


@dataclass
class MissionResult:
    outcome: MissionOutcome
    landed: bool
    final_position_ned: np.ndarray
    trajectory: list[np.ndarray] = field(default_factory=list)
    nav_trajectory: list[np.ndarray] = field(default_factory=list)  # SEARCH/REACH/HOLD: the policy's flight
    path_length_m: float = 0.0
    duration_s: float = 0.0
    steps: int = 0
    reason: str = ""
    policy_stopped: bool = False
    deadline_misses: int = 0


@dataclass(frozen=True)
class StepTrack:
    """One step's waypoint as a reference moving at constant speed from the capture pose to the
    endpoint over the period, tracked with feed-forward plus a proportional correction.

    Why not "fly to the endpoint by the end of the period": that law brakes to near zero before every
    replan and jumps back to cruise after it, a 5 -> 0.5 -> 5 m/s jerk each second that pitches the
    airframe by 20 deg and throws every camera-based range estimate. Here the commanded velocity
    stays at the waypoint's own speed through the end of the step (and the replanning gap, where the
    autopilot holds the last setpoint), so consecutive steps join up."""

    start_ned: np.ndarray
    velocity_ned: np.ndarray  # the waypoint's displacement per period
    start_yaw: float
    yaw_rate: float
    start_s: float  # clock time of the capture the waypoint is anchored to
    period_s: float

    POSITION_GAIN = 1.0  # 1/s: the correction toward the moving reference
    YAW_GAIN = 1.5

    @staticmethod
    def toward(obs: Observation, waypoint: Waypoint, period_s: float) -> StepTrack:
        end, _ = waypoint_endpoint(tuple(obs.position_ned), obs.yaw_rad, waypoint)
        start = np.asarray(obs.position_ned, dtype=float)
        # dyaw unwrapped: a 40 deg turn stays a 40 deg turn
        return StepTrack(start, (np.array(end) - start) / period_s, obs.yaw_rad, waypoint.dyaw / period_s,
                         obs.capture_time_s, period_s)

    def setpoint(self, now_s: float, tel: Telemetry) -> Setpoint:
        """The body-frame velocity/yaw-rate setpoint at clock time `now_s`."""
        t = min(max(now_s - self.start_s, 0.0), self.period_s)
        ref = self.start_ned + self.velocity_ned * t
        v_ned = self.velocity_ned + self.POSITION_GAIN * (ref - tel.position_ned)
        yaw_rate = self.yaw_rate + self.YAW_GAIN * wrap_pi(self.start_yaw + self.yaw_rate * t - tel.yaw_rad)
        c, s = math.cos(tel.yaw_rad), math.sin(tel.yaw_rad)
        return Setpoint(c * v_ned[0] + s * v_ned[1], -s * v_ned[0] + c * v_ned[1], float(v_ned[2]), yaw_rate)


class MissionRunner:
    """Flies one mission with one policy on one vehicle; `run()` returns when the mission is decided."""

    def __init__(
        self,
        vehicle: Vehicle,
        camera: CameraSource,
        policy: Policy,
        spec: MissionSpec,
        log=None,  # type: ignore[no-untyped-def]  # flightapp.logs.writer.FlightLog or None
        operator: OperatorInbox | None = None,
        config: RunnerConfig | None = None,
        landing_check: LandingCheck | None = None,
    ) -> None:
        self.vehicle = vehicle
        self.camera = camera
        self.policy = policy
        self.spec = spec
        self.log = log
        self.operator = operator or OperatorInbox()
        self.config = config or RunnerConfig()
        self.clock = vehicle.clock
        self.sm = MissionStateMachine(replace(spec.state_machine_config(),
                                              take_control_airborne=self.config.take_control_airborne))
        self._expected_modes = _EXPECTED_MODES["none"]
        self._camera_health = CameraHealth()
        self._prev_estimate: tuple[float, np.ndarray, np.ndarray] | None = None
        self._camera_fault: str | None = None
        self._awaiting_modes: frozenset[str] | None = None
        self._offboard = False
        self._commanding = True
        self._step = 0
        self._last_answer_s = 0.0
        self._takeoff_s: float | None = None
        self._trajectory: list[np.ndarray] = []
        self._nav_trajectory: list[np.ndarray] = []
        self._deadline_misses = 0
        self._pending: asyncio.Future | None = None
        self._last_result: PolicyResult | None = None
        self._search: SearchPlan | None = None
        # used while a search pattern stands in for the prior, and after refused stops with no confirmed spot
        self._leads = LeadTracker(self.config.leads)
        self.landing_check = landing_check  # vetoes stops on unconfirmed objects (flightapp/policies/landing/checks.py)
        self._refusals = 0
        self._handover: tuple[float, float] | None = None  # the check's confirmed spot, after refused stops
        self.latest: dict[str, object] = {}  # for the monitor: last observation/result/setpoint

    # -- main loop ---------------------------------------------------------------------------
    async def run(self) -> MissionResult:
        await self.vehicle.connect(self.config.connect_timeout_s)
        if self.log is not None:
            self.log.clock_ns = self._t_ns  # everything logged from here on shares the runner's clock
        self.policy.reset(self.spec.instruction)
        if self.landing_check is not None and (note := self.landing_check.reset(self.spec.instruction)):
            self._event("check_inactive", note, "WARN", check=self.landing_check.name)
        self._log_json("/mission/spec", self.spec.to_dict())
        self._log_json("/config", {
            "runner": asdict(self.config), "policy": config_dicts(self.policy),
            "landing_check": None if self.landing_check is None else config_dicts(self.landing_check)})
        start = self.clock.now()
        self._last_answer_s = start
        decision: Decision | None = None
        period = self.config.action.period_s
        while True:
            tel = self.vehicle.telemetry()
            self._track(tel)
            obs, result = None, None
            if self.sm.phase in (Phase.SEARCH, Phase.REACH):
                obs = self._observe(tel)
                fault = self._camera_health.check(obs.front, obs.down, obs.position_ned, obs.yaw_rad)
                if fault != self._camera_fault:
                    if fault:
                        self._event("camera_fault", f"camera fault: {fault}", "WARN", fault=fault)
                    else:
                        self._event("camera_fault_cleared", "camera fault cleared")
                    self._camera_fault = fault
                # Images that cannot be trusted are not shown to the policy: hover, as on a missed
                # deadline, and yield to the operator if it lasts past policy_yield_s.
                if fault is None:
                    result = await self._ask_policy(obs)
                    self._follow_sightings(obs, result)
                    if self.landing_check is not None:
                        self.landing_check.observe(obs)
                        result = self._checked_stop(obs, result)
                else:
                    self._log_json("/policy/output", {"step": obs.step, "policy": self.policy.name,
                                                      "answered": False, "skipped": fault})
            decision = self._decide(tel, result)
            self._step += 1
            if self._finished(decision):
                if decision.command == Command.STOP_COMMANDING:
                    await self._stop_commanding()
                break
            await self._execute(decision, obs, period)
            if self.clock.now() - start > self.spec.timeouts.max_duration_s + self.config.settle_timeout_s:
                self._event("wall_time_cap",
                            "mission wall-time cap reached; leaving the vehicle in its current mode", "WARN",
                            elapsed_s=self.clock.now() - start)
                break
        tel = self.vehicle.telemetry()
        self._track(tel)
        return self._result(start, tel)

    def _finished(self, decision: Decision) -> bool:
        if decision.command == Command.DONE:
            return True
        if self.sm.phase == Phase.ABORT and not self.config.fly_abort:
            return True
        return self.sm.phase == Phase.TAKEOVER and decision.command == Command.STOP_COMMANDING

    # -- sensing and the policy ----------------------------------------------------------------
    def _observe(self, tel: Telemetry) -> Observation:
        frames = self.camera.capture()
        rel = self._from_home(tel)
        north, east = float(tel.position_ned[0]), float(tel.position_ned[1])
        prior = direction_prior(north, east, tel.yaw_rad, self._rough_target(north, east, tel.yaw_rad))
        obs = Observation(
            step=self._step,
            capture_time_s=tel.time_s,
            front=frames.front,
            down=frames.down,
            instruction=self.spec.instruction,
            prior=prior,
            position_ned=tel.position_ned.copy(),
            velocity_ned=tel.velocity_ned.copy(),
            yaw_rad=tel.yaw_rad,
            altitude_m=float(-rel[2]),
        )
        if self.log is not None:
            t_ns = self._t_ns()
            self.log.image("/camera/front", encode_jpeg(frames.front), "camera_front", t_ns)
            self.log.image("/camera/down", encode_jpeg(frames.down), "camera_down", t_ns)
            lead = self._leads.lead
            self._log_json("/observation", {
                "step": obs.step, "capture_time_s": obs.capture_time_s, "instruction": obs.instruction,
                "prior": None if prior is None else {"eta_rad": prior.eta_rad, "label": prior.label,
                                                      "distance_m": prior.distance_m},
                **({} if self._search is None else {"search_point": self._search.points[0],
                                                     "search_points_visited": self._search.visited}),
                **({} if self._search is None and lead is None else {
                    "lead": None if lead is None else [lead.north_m, lead.east_m]}),
                "position_ned": obs.position_ned, "velocity_ned": obs.velocity_ned, "yaw_rad": obs.yaw_rad,
                "altitude_m": obs.altitude_m, "state": obs.state_vector(),
            }, t_ns)
        self.latest["observation"] = obs
        return obs

    def _rough_target(self, north: float, east: float, yaw: float) -> RoughTarget | None:
        """The operator's rough target; for a policy that needs a prior at every step (FreqNav) and
        an operator who gave no area, the current point of a search pattern (mission/search.py); once
        the landing check has refused stops, an area where it confirmed the target elsewhere or, failing
        that, where the policy sees the named object away from the refused spots (a lead)."""
        if self._handover is not None:
            north_m, east_m = self._handover
            return RoughTarget(north_m=north_m, east_m=east_m, radius_m=self.config.flight.handover_radius_m)
        if self._redirecting and (lead := self._leads.area()) is not None:
            return lead
        rough = self.spec.rough_target
        if (rough is not None and rough.has_position) or not getattr(self.policy, "needs_prior", False):
            return rough
        if not all(math.isfinite(v) for v in (north, east, yaw)):
            return None  # no prior is better than a wrong one (and a plan started here would be NaN)
        if self._search is None:
            bearing = math.radians(rough.bearing_deg) if rough is not None and rough.bearing_deg is not None \
                else parse_compass(self.spec.instruction)
            self._search = SearchPlan.start(north, east, yaw, bearing)
            kind = "a sector sweep along the given bearing" if bearing is not None else "an expanding square"
            self._event("search_started", f"no rough target given: the policy's prior follows {kind}",
                        pattern="expanding_square" if bearing is None else "sector_sweep",
                        bearing_deg=None if bearing is None else math.degrees(bearing))
        lead = self._leads.area()
        if lead is not None:
            return lead  # the pattern waits where it was while a sighting is followed
        before = self._search.visited
        target = self._search.prior_target(north, east)
        if self._search.visited != before:
            self._event("search_point_reached", f"search point {self._search.visited} reached; next "
                        f"({target.north_m:.0f}, {target.east_m:.0f}) m", visited=self._search.visited,
                        next_north_m=target.north_m, next_east_m=target.east_m)
        return target

    @property
    def _redirecting(self) -> bool:
        """The landing check has refused enough stops for the policy's prior to be moved (flightapp/
        landing_check.py LandingCheck.redirects)."""
        return (self.landing_check is not None and self.landing_check.redirects
                and self._refusals >= self.config.flight.refusals_before_handover)

    def _follow_sightings(self, obs: Observation, result: PolicyResult | None) -> None:
        """During a search, a target the policy keeps seeing outside the pattern's area becomes the
        prior's area until it is landed on or dropped (mission/leads.py); so does, once the landing check
        has refused its stops and confirmed nothing, a place it sees (once) away from the refused spots."""
        stuck = self._redirecting and self._handover is None
        if self._search is None and not stuck:
            return
        seen = () if result is None else result.places_seen()
        if not stuck:
            seen = seen[:1]  # a search follows the surest place only, as it was measured (README, "Leads")
        event = self._leads.update(seen, float(obs.position_ned[0]), float(obs.position_ned[1]),
                                   confirm=self.config.flight.stuck_lead_confirm if stuck else None)
        if event is not None:
            self._event(event.kind, event.text, **event.fields)

    def _checked_stop(self, obs: Observation, result: PolicyResult | None) -> PolicyResult | None:
        """A stop lands only where the landing check has confirmed the named object; otherwise the
        state machine is shown no stop, and the policy flies on and is asked again."""
        assert self.landing_check is not None
        if (self.sm.phase is not Phase.REACH or result is None
                or result.stop_prob <= self.sm.config.stop_threshold):
            return result  # only a stop in REACH lands (mission/state_machine.py)
        north, east = float(obs.position_ned[0]), float(obs.position_ned[1])
        if self.landing_check.confirms(north, east):
            return result
        detail = self.landing_check.explain(north, east)
        self._event("stop_refused", f"stop p={result.stop_prob:.2f} refused: the {self.landing_check.name} "
                    f"landing check has not confirmed the target below ({detail})",
                    check=self.landing_check.name, stop_prob=result.stop_prob, north_m=north, east_m=east,
                    refusals=self._refusals + 1, detail=detail)
        self._refusals += 1
        if self.landing_check.redirects:
            self._leads.refuse(north, east)
        if self._redirecting:
            self._hand_over(self.landing_check.confirmed_spot())
        return replace(result, stop_prob=0.0)

    def _hand_over(self, spot: tuple[float, float] | None) -> None:
        """The prior's area moves to the check's confirmed spot (or its surest one, as it changes)."""
        assert self.landing_check is not None
        if spot is None:
            return
        same_m = self.landing_check.config.confirm_radius_m
        if self._handover is not None and math.dist(spot, self._handover) <= same_m:
            return  # the same object
        self._handover = spot
        self._event("handover", f"the {self.landing_check.name} landing check confirmed the target at "
                    f"({spot[0]:.0f}, {spot[1]:.0f}) m after {self._refusals} refused stops: the prior's "
                    "area moves there", check=self.landing_check.name, north_m=spot[0], east_m=spot[1],
                    refusals=self._refusals)

    async def _ask_policy(self, obs: Observation) -> PolicyResult | None:
        """Ask with a deadline. Lockstep: inline (no sim time passes). Wall clock: in a worker thread;
        a late answer is dropped, and a call still running is not doubled up (hover, keep asking)."""
        deadline = self.spec.timeouts.policy_deadline_s
        t0 = time.perf_counter()
        result: PolicyResult | None = None
        if self.clock.lockstep:
            try:
                result = self.policy.predict(obs)
            except PolicyUnavailable as e:
                self._event("policy_unavailable", f"policy unavailable: {e}", "WARN", error=str(e))
                result = None
            except Exception as e:  # a crashing policy must not crash the flight: hover and ask again
                self._event("policy_error", f"policy error: {type(e).__name__}: {e}", "ERROR",
                            error_type=type(e).__name__, error=str(e))
                result = None
        else:
            if self._pending is not None and not self._pending.done():
                result = None  # the previous call is still running: its answer would be stale
            else:
                self._pending = asyncio.ensure_future(asyncio.to_thread(self.policy.predict, obs))
                try:
                    # the deadline is in mission seconds; a sped-up SITL's clock runs faster than the wall
                    wall = deadline / getattr(self.clock, "speed", 1.0)
                    result = await asyncio.wait_for(asyncio.shield(self._pending), wall)
                except TimeoutError:
                    result = None
                except PolicyUnavailable as e:
                    self._event("policy_unavailable", f"policy unavailable: {e}", "WARN", error=str(e))
                    result = None
                except Exception as e:  # a crashing policy must not crash the flight
                    self._event("policy_error", f"policy error: {type(e).__name__}: {e}", "ERROR",
                                error_type=type(e).__name__, error=str(e))
                    result = None
        latency = time.perf_counter() - t0
        invalid = None if result is None else _invalid_answer(result)
        if invalid is not None:
            # Never executed, and it does not count as an answer: a policy that keeps producing
            # garbage is as silent as one that produces nothing, and is yielded the same way.
            self._event("answer_rejected", f"policy answer rejected at step {obs.step}: {invalid}", "WARN",
                        step=obs.step, why=invalid)
            result = None
        if result is None:
            self._deadline_misses += 1
            if invalid is None:
                self._event("deadline_missed",
                            f"policy missed its {deadline:.2f} s deadline at step {obs.step}", "WARN",
                            step=obs.step, deadline_s=deadline)
        else:
            self._last_answer_s = self.clock.now()
        self._last_result = result
        if result is not None:
            self.latest["result"] = result
        self._log_json("/policy/output", {
            "step": obs.step, "policy": self.policy.name, "latency_s": latency, "deadline_s": deadline,
            "answered": result is not None, **({"rejected": invalid} if invalid else {}),
            **({} if result is None else {
                "waypoint": {"dx": result.waypoint.dx, "dz": result.waypoint.dz, "dyaw": result.waypoint.dyaw},
                "stop_prob": result.stop_prob, "grounded": result.grounded, "confidence": result.confidence,
                "bank": result.bank, "info": result.info,
                "heatmap": None if result.heatmap is None else np.round(result.heatmap, 3),
            }),
        })
        self.latest["latency_s"] = latency
        return result

    # -- the state machine ---------------------------------------------------------------------
    def _expect(self, command: str) -> None:
        """The app is about to command a mode change: until telemetry shows the new mode, both the
        old and the new modes are the app's (telemetry lags a command by up to a heartbeat)."""
        self._awaiting_modes = _EXPECTED_MODES[command]
        self._expected_modes = self._expected_modes | self._awaiting_modes

    def _mode_is_apps(self, mode: str) -> bool:
        if self._awaiting_modes is not None and mode in self._awaiting_modes:
            self._expected_modes, self._awaiting_modes = self._awaiting_modes, None
        return mode in self._expected_modes

    def _facts(self, tel: Telemetry) -> VehicleFacts:
        mode = tel.flight_mode
        by_app = self._mode_is_apps(mode)
        return VehicleFacts(
            armed=tel.armed,
            in_air=tel.in_air,
            landed=not tel.in_air,
            altitude_m=float(-self._from_home(tel)[2]),
            flight_mode=mode,
            mode_changed_by_app=by_app,
        )

    def _decide(self, tel: Telemetry, result: PolicyResult | None) -> Decision:
        now = self.clock.now()
        decision = self.sm.step(StepInput(
            time_s=now,
            step=self._step,
            vehicle=self._facts(tel),
            policy=None if result is None else result.for_state_machine(),
            policy_silence_s=now - self._last_answer_s,
            operator=self.operator.take(),
            envelope_violation=self._hard_violation,
        ))
        self._hard_violation = None
        for tr in decision.transitions:
            self._log_json("/mission/transition", {"from": tr.from_phase.value, "to": tr.to_phase.value,
                                                   "reason": tr.reason, "time_s": tr.time_s, "step": tr.step})
            self._event("transition", f"{tr.from_phase.value} -> {tr.to_phase.value}: {tr.reason}",
                        **{"from": tr.from_phase.value, "to": tr.to_phase.value}, reason=tr.reason,
                        step=tr.step)
        self.latest["phase"] = self.sm.phase
        self.latest["decision"] = decision
        return decision

    _hard_violation: str | None = None

    # -- acting -------------------------------------------------------------------------------
    async def _execute(self, decision: Decision, obs: Observation | None, period: float) -> None:
        cmd = decision.command
        try:
            if cmd == Command.ARM_TAKEOFF:
                self._expect("takeoff")
                tel = self.vehicle.telemetry()
                if not tel.armed:
                    await self.vehicle.arm()
                await self.vehicle.takeoff(self.spec.takeoff_altitude_m)
                self._takeoff_s = self.clock.now()
            elif cmd == Command.LAND:
                self._expect("land")
                self._offboard = False
                await self.vehicle.land()
            elif cmd == Command.RTL:
                self._expect("rtl")
                self._offboard = False
                await self.vehicle.return_to_launch()
            elif cmd == Command.STOP_COMMANDING:
                await self._stop_commanding()
                return
        except VehicleError as e:
            self._event("command_failed", f"vehicle command {cmd.value} failed: {e}", "ERROR",
                        command=cmd.value, error=str(e))
        if cmd in (Command.FLY_WAYPOINT, Command.HOVER) and self._commanding:
            await self._stream(decision.waypoint if cmd == Command.FLY_WAYPOINT else None, obs, period)
        else:
            await self._wait_ticks(period)

    async def _ensure_offboard(self) -> bool:
        if self._offboard:
            return True
        try:
            self._expect("offboard")
            await self.vehicle.start_offboard()
            self._offboard = True
            self._event("offboard_started", "offboard started")
        except VehicleError as e:
            self._event("offboard_failed", f"cannot start offboard: {e}", "ERROR", error=str(e))
        return self._offboard

    async def _stream(self, waypoint: Waypoint | None, obs: Observation | None, period: float) -> None:
        """Stream setpoints toward the waypoint anchored at the capture pose (or hover) for one period."""
        if not await self._ensure_offboard():
            await self._wait_ticks(period)
            return
        dt = 1.0 / self.config.setpoint_hz
        n = max(1, round(period / dt))
        track: StepTrack | None = None
        if waypoint is not None and obs is not None:
            track = StepTrack.toward(obs, waypoint, period)
        for _ in range(n):
            tel = self.vehicle.telemetry()
            self._track(tel)
            if self._pilot_took_over(tel) or self.operator.has_pending:
                await self.clock.sleep(dt)  # the next replanning step handles it right away
                return
            sp = Setpoint.hover() if track is None else track.setpoint(self.clock.now(), tel)
            verdict = self._check(sp, tel)
            sent = verdict.setpoint_sent
            await self.vehicle.set_velocity_body(sent.forward_m_s, sent.right_m_s, sent.down_m_s,
                                                 math.degrees(sent.yaw_rate_rad_s))
            self._log_setpoint(sp, verdict)
            if verdict.hard:
                self._hard_violation = "; ".join(verdict.reasons)
                return
            await self.clock.sleep(dt)

    def _innovation(self, tel: Telemetry) -> float:
        """How far the position estimate moved from where its previous value and velocity predicted."""
        prev, self._prev_estimate = self._prev_estimate, (tel.time_s, tel.position_ned.copy(), tel.velocity_ned.copy())
        if prev is None or not np.all(np.isfinite(tel.position_ned)):
            return 0.0
        t0, p0, v0 = prev
        dt = max(0.0, tel.time_s - t0)
        if dt > 2.0:  # too long since the last check to predict anything useful
            return 0.0
        predicted = p0 + 0.5 * (v0 + tel.velocity_ned) * dt
        return float(np.hypot(*(tel.position_ned[:2] - predicted[:2])))

    def _check(self, sp: Setpoint, tel: Telemetry) -> EnvelopeVerdict:
        rel = self._from_home(tel)
        aloft = 0.0 if self._takeoff_s is None else self.clock.now() - self._takeoff_s
        ctx = EnvelopeContext(
            position_ned_m=(float(rel[0]), float(rel[1]), float(rel[2])),
            velocity_ned_m_s=tuple(float(x) for x in tel.velocity_ned),  # type: ignore[arg-type]
            yaw_rad=tel.yaw_rad,
            altitude_m=float(-rel[2]),
            time_aloft_s=aloft,
            battery_fraction=None if math.isnan(tel.battery_remaining) else tel.battery_remaining,
            phase_allows_low_altitude=self.sm.phase in (Phase.LAND, Phase.TAKEOFF),
            position_innovation_m=self._innovation(tel),
        )
        verdict = envelope.check(sp, ctx, self.spec.envelope)
        self.latest["setpoint"] = verdict
        return verdict

    async def _wait_ticks(self, period: float) -> None:
        """Wait one period in setpoint ticks, still watching for a pilot's mode switch."""
        dt = 1.0 / self.config.setpoint_hz
        for _ in range(max(1, round(period / dt))):
            tel = self.vehicle.telemetry()
            self._track(tel)
            if self._pilot_took_over(tel) or self.operator.has_pending:
                break
            await self.clock.sleep(dt)
        else:
            return
        await self.clock.sleep(dt)  # never spin: the next replanning step handles what we saw

    def _pilot_took_over(self, tel: Telemetry) -> bool:
        if not tel.in_air or self._mode_is_apps(tel.flight_mode):
            return False
        # Stop at once, in this very tick; the state machine records the takeover next.
        self._commanding = False
        self._offboard = False
        asyncio.ensure_future(self.vehicle.stop_commanding())
        return True

    async def _stop_commanding(self) -> None:
        if self._commanding or self._offboard:
            self._event("operator_control", "operator has control: offboard commands stopped",
                        reason=self.sm.final_reason)
        self._commanding = False
        self._offboard = False
        await self.vehicle.stop_commanding()
        self._log_json("/operator/event", {"event": "takeover", "reason": self.sm.final_reason})

    # -- bookkeeping ------------------------------------------------------------------------
    def _from_home(self, tel: Telemetry) -> np.ndarray:
        """Position relative to home (WGS-84 via pymap3d)."""
        if tel.home is None or math.isnan(tel.lat_deg):
            return tel.position_ned
        return np.array(pymap3d.geodetic2ned(tel.lat_deg, tel.lon_deg, tel.alt_amsl_m,
                                             tel.home.lat_deg, tel.home.lon_deg, tel.home.alt_m))

    def _track(self, tel: Telemetry) -> None:
        # Autopilot announcements (failsafes, injected faults) go into the log as they come.
        for level, text in self.vehicle.status_texts():
            self._event("vehicle_status", f"vehicle: {text}", level, status_text=text)
            self._log_json("/vehicle/status_text", {"level": level, "text": text})
        if not np.all(np.isfinite(tel.position_ned)):
            return
        self._trajectory.append(tel.position_ned.copy())
        if self.sm.phase in (Phase.SEARCH, Phase.REACH, Phase.HOLD):
            self._nav_trajectory.append(tel.position_ned.copy())
        if self.log is not None:
            t_ns = self._t_ns()
            self.log.pose(tel.position_ned, tel.quaternion, t_ns)
            if not math.isnan(tel.lat_deg):
                self.log.location(tel.lat_deg, tel.lon_deg, tel.alt_amsl_m, t_ns)
            self._log_json("/vehicle/state", {
                "time_s": tel.time_s, "position_ned": tel.position_ned, "velocity_ned": tel.velocity_ned,
                "yaw_rad": tel.yaw_rad, "relative_alt_m": tel.relative_alt_m, "armed": tel.armed,
                "in_air": tel.in_air, "flight_mode": tel.flight_mode, "battery_remaining": tel.battery_remaining,
                "battery_voltage_v": tel.battery_voltage_v, "phase": self.sm.phase.value,
            }, t_ns)
        self.latest["telemetry"] = tel

    def _log_setpoint(self, requested: Setpoint, verdict: EnvelopeVerdict) -> None:
        sent = verdict.setpoint_sent
        self._log_json("/setpoint", {
            "requested": _sp_dict(requested), "sent": _sp_dict(sent), "status": verdict.status.value,
            "reasons": list(verdict.reasons), "phase": self.sm.phase.value,
        })

    def _log_json(self, topic: str, obj: dict, t_ns: int | None = None) -> None:
        if self.log is not None:
            self.log.json(topic, obj, t_ns if t_ns is not None else self._t_ns())

    def _event(self, kind: str, text: str, level: str = "INFO", **fields: object) -> None:
        """kind: a flightapp/logs/schema.py EventKind value (this layer cannot import it), so that tools
        read what happened from the kind and the fields, never from the text's wording."""
        if self.log is not None:
            self.log.event(kind, text, level, self._t_ns(), **fields)
            if level in ("WARN", "ERROR"):
                self.log.flush()  # what led up to a safety event must survive whatever comes next
        self.latest.setdefault("events", [])
        events = self.latest["events"]
        assert isinstance(events, list)
        events.append((self.clock.now(), level, text, kind))
        del events[:-50]

    def _t_ns(self) -> int:
        """One epoch clock for the log; in lockstep, sim time offset from the run's start epoch."""
        if self.clock.lockstep:
            if not hasattr(self, "_epoch0"):
                self._epoch0 = time.time_ns()
            return self._epoch0 + int(self.clock.now() * 1e9)
        return time.time_ns()

    def _result(self, start: float, tel: Telemetry) -> MissionResult:
        traj = self._trajectory
        length = float(sum(np.linalg.norm(b[:2] - a[:2]) for a, b in zip(traj, traj[1:])))
        outcome = self.sm.outcome
        return MissionResult(
            outcome=outcome,
            landed=not tel.in_air and not tel.armed,
            final_position_ned=tel.position_ned.copy(),
            trajectory=traj[:: max(1, len(traj) // 2000)],
            nav_trajectory=self._nav_trajectory[:: max(1, len(self._nav_trajectory) // 2000)],
            path_length_m=length,
            duration_s=self.clock.now() - start,
            steps=self._step,
            reason=outcome.final_reason or decision_reason(self.sm),
            policy_stopped=outcome.policy_stopped,
            deadline_misses=self._deadline_misses,
        )


def decision_reason(sm: MissionStateMachine) -> str:
    hist = sm.history
    return hist[-1].reason if hist else "not started"


def _invalid_answer(r: PolicyResult) -> str | None:
    """Why a policy answer cannot be used, or None."""
    wp = r.waypoint
    if not all(isinstance(v, (int, float)) and math.isfinite(v) for v in (wp.dx, wp.dz, wp.dyaw)):
        return f"non-finite waypoint ({wp.dx}, {wp.dz}, {wp.dyaw})"
    if not (isinstance(r.stop_prob, (int, float)) and 0.0 <= r.stop_prob <= 1.0):
        return f"stop probability {r.stop_prob!r} outside [0, 1]"
    return None


def _sp_dict(sp: Setpoint) -> dict[str, float]:
    return {"forward_m_s": sp.forward_m_s, "right_m_s": sp.right_m_s, "down_m_s": sp.down_m_s,
            "yaw_rate_rad_s": sp.yaw_rate_rad_s}
