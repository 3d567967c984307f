"""The simulated PX4 vehicle: flight modes and failsafes around the control cascade and dynamics.

`SimVehicle` is the one thing both the MAVLink endpoint (sim/mavlink_endpoint.py) and the app's
in-process vehicle drive. It behaves like PX4's commander for the parts the app relies on:
arming rules, takeoff to MIS_TAKEOFF_ALT then hold, offboard needing a setpoint stream first and
falling back to HOLD after COM_OF_LOSS_T without one, land with touchdown detection and
auto-disarm, RTL, and a simulated RC pilot whose mode switch always wins.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import pymap3d

from mission.angles import wrap_pi_half_open
from sim.battery import Battery, BatteryParams
from sim.controller import (
    AttitudeRateController,
    ControllerGains,
    Mixer,
    PositionVelocityController,
    limit_velocity,
)
from sim.dynamics import Environment, QuadDynamics, QuadParams
from sim.faults import PILOT_SWITCH_MODES, Fault, FaultEvent, FaultSchedule, LinkState, parse_fault
from sim.rotations import quat_from_euler
from sim.state import BatteryState, CommandResult, FlightMode, GeoPoint, StatusText, VehicleState

DEFAULT_HOME = GeoPoint(47.397742, 8.545594, 488.0)  # PX4 SITL's default home (Zurich)

# MAV_SEVERITY values used in STATUSTEXT.
SEV_CRITICAL, SEV_WARNING, SEV_NOTICE, SEV_INFO = 2, 4, 5, 6

DEFAULT_PARAMS: dict[str, float] = {
    "MIS_TAKEOFF_ALT": 2.5,
    "COM_OF_LOSS_T": 1.0,
    "COM_DISARM_PRFLT": 10.0,
    "COM_DISARM_LAND": 2.0,
    "MPC_XY_VEL_MAX": 12.0,
    "MPC_XY_CRUISE": 5.0,
    "MPC_Z_VEL_MAX_UP": 3.0,
    "MPC_Z_VEL_MAX_DN": 1.5,
    "MPC_TKO_SPEED": 1.5,
    "MPC_LAND_SPEED": 0.7,
    "MPC_YAWRAUTO_MAX": 45.0,
    "RTL_RETURN_ALT": 30.0,
    "BAT_LOW_THR": 0.15,
    "BAT_CRIT_THR": 0.07,
    "SYS_AUTOSTART": 4001.0,
    "MAV_SYS_ID": 1.0,
}

PILOT_MODES = tuple(FlightMode[name] for name in PILOT_SWITCH_MODES)  # POSCTL, HOLD, ALTCTL, LAND, RTL


@dataclass
class SimConfig:
    """Everything that makes one simulated vehicle: airframe, gains, rates, noise, battery."""

    physics_hz: int = 250
    control_hz: int = 50
    quad: QuadParams = field(default_factory=QuadParams)
    gains: ControllerGains = field(default_factory=ControllerGains)
    battery: BatteryParams = field(default_factory=BatteryParams)
    position_noise_m: float = 0.02  # std of the estimate the controller and telemetry see
    velocity_noise_ms: float = 0.02
    gyro_noise_rad_s: float = 0.003


@dataclass
class _OffboardSetpoint:
    time_s: float
    body_frame: bool
    velocity: np.ndarray  # body fwd/right/down or NED
    yaw_rad: float | None = None  # absolute heading (LOCAL_NED form)
    yaw_rate_rad_s: float = 0.0  # body form


class SimVehicle:
    """A PX4-like multirotor in lockstep: call `step()` / `run_for()`; nothing here reads a clock."""

    def __init__(
        self,
        config: SimConfig | None = None,
        home: GeoPoint = DEFAULT_HOME,
        seed: int = 0,
        start_ned: tuple[float, float, float] = (0.0, 0.0, 0.0),
        start_yaw_rad: float = 0.0,
        faults: Iterable[Fault] = (),
    ) -> None:
        """`faults` are scheduled on the sim-time line (sim/faults.py); see also `inject_fault`."""
        self.config = config or SimConfig()
        c = self.config
        self.origin = home  # the local NED frame's origin (EKF origin); the world is laid out in it
        lat, lon, _ = pymap3d.ned2geodetic(start_ned[0], start_ned[1], 0.0, home.lat_deg, home.lon_deg, 0.0)
        self.home = GeoPoint(lat, lon, home.alt_m)  # PX4 sets home where it boots/arms
        self.dt = 1.0 / c.physics_hz
        self._outer_every = max(1, round(c.physics_hz / c.control_hz))
        self.dynamics = QuadDynamics(lat, lon, home.alt_m, start_yaw_rad, self.dt, c.quad, seed)
        self.battery = Battery(c.battery)
        self._rng = np.random.default_rng(seed)
        self._pos_ctl = PositionVelocityController(c.quad, c.gains)
        self._att_ctl = AttitudeRateController(c.quad, c.gains)
        self._mixer = Mixer(c.quad)
        self.params: dict[str, float] = dict(DEFAULT_PARAMS)

        self.armed = False
        self.landed = True
        self.mode = FlightMode.HOLD
        self.mode_change_count = 0
        self._status: list[StatusText] = []
        self._step_count = 0
        self._armed_since = 0.0
        self._landed_since = 0.0
        self._touchdown_timer = 0.0
        self._offboard: _OffboardSetpoint | None = None
        self._hold_position: np.ndarray | None = None
        self._yaw_sp = start_yaw_rad
        self._takeoff_target: np.ndarray | None = None
        self._rtl_phase = "climb"
        self._att_sp = None
        self._motors = np.zeros(4)
        self._gps_offset = np.zeros(3)  # fault injection: a GPS glitch shifts the estimate
        self.gps_lost = False
        self._estimate_pos = np.array(start_ned, dtype=float)
        self._estimate_vel = np.zeros(3)
        self._truth_cache: tuple[int, np.ndarray] | None = None
        self.faults = FaultSchedule(faults)
        self.fault_events: list[FaultEvent] = []  # every fault start/end so far, for logs and tests
        self.pose_snapshot: tuple[np.ndarray, np.ndarray, float] = (np.zeros(3), np.array([1.0, 0, 0, 0]), 0.0)
        self._publish_pose()

    # -- time -------------------------------------------------------------------------------
    @property
    def time_s(self) -> float:
        return self._step_count * self.dt

    def step(self, n: int = 1) -> None:
        """Advance n physics steps (the outer loops run every physics_hz/control_hz steps)."""
        for _ in range(n):
            if self._step_count % self._outer_every == 0:
                if self.faults:
                    self._apply_faults()
                self._outer_loop(self._outer_every * self.dt)
            self._inner_loop()
            self._step_count += 1
        self._publish_pose()

    def _publish_pose(self) -> None:
        rb = self.dynamics.state()
        # One tuple, replaced whole: another thread (the camera stub) reads it without a lock.
        self.pose_snapshot = (self.true_position_ned().copy(), quat_from_euler(*rb.euler_rad), self.time_s)

    def run_for(self, seconds: float) -> None:
        self.step(max(1, round(seconds / self.dt)))

    # -- parameters -------------------------------------------------------------------------
    def get_param(self, name: str) -> float | None:
        return self.params.get(name)

    def set_param(self, name: str, value: float) -> bool:
        if not name or len(name) > 16 or not math.isfinite(value):
            return False
        self.params[name] = float(value)
        return True

    # -- commands ---------------------------------------------------------------------------
    def arm(self) -> CommandResult:
        if self.armed:
            return CommandResult.ACCEPTED
        if not self.landed:
            return CommandResult.DENIED
        if self.battery.remaining <= self.params["BAT_CRIT_THR"]:
            self._announce(SEV_CRITICAL, "Arming denied: battery critical")
            return CommandResult.DENIED
        if self.gps_lost:
            self._announce(SEV_CRITICAL, "Arming denied: no global position")
            return CommandResult.DENIED
        self.armed = True
        self._armed_since = self.time_s
        self._landed_since = self.time_s
        self.home = self._current_geo()
        self._yaw_sp = self._true_yaw()
        self._announce(SEV_INFO, "Armed by external command")
        self._changed()
        return CommandResult.ACCEPTED

    def disarm(self, force: bool = False) -> CommandResult:
        if not self.armed:
            return CommandResult.ACCEPTED
        if not self.landed and not force:
            return CommandResult.DENIED
        self._disarm("external command")
        return CommandResult.ACCEPTED

    def takeoff(self, alt_m: float | None = None) -> CommandResult:
        """Climb to alt_m (default MIS_TAKEOFF_ALT) above home and hold there."""
        if not self.armed:
            return CommandResult.DENIED
        alt = self.params["MIS_TAKEOFF_ALT"] if alt_m is None or not math.isfinite(alt_m) else alt_m
        if alt <= 0:
            return CommandResult.DENIED
        pos = self._estimate_pos
        self._takeoff_target = np.array([pos[0], pos[1], -alt])
        self._set_mode(FlightMode.TAKEOFF, f"Takeoff to {alt:.1f} m")
        return CommandResult.ACCEPTED

    def land(self) -> CommandResult:
        if not self.armed:
            return CommandResult.DENIED
        self._set_mode(FlightMode.LAND, "Landing at current position")
        return CommandResult.ACCEPTED

    def hold(self) -> CommandResult:
        return self.set_mode(FlightMode.HOLD)

    def return_to_launch(self) -> CommandResult:
        return self.set_mode(FlightMode.RTL)

    def set_mode(self, mode: FlightMode, source: str = "gcs") -> CommandResult:
        """Switch flight mode with PX4's preconditions (e.g. OFFBOARD needs a live setpoint stream)."""
        if mode == self.mode:
            return CommandResult.ACCEPTED
        if mode == FlightMode.OFFBOARD:
            if self._offboard is None or self.time_s - self._offboard.time_s > 0.5:
                self._announce(SEV_CRITICAL, "Switching to Offboard is currently not possible")
                return CommandResult.DENIED
        elif mode == FlightMode.TAKEOFF:
            return self.takeoff()
        elif mode in (FlightMode.LAND, FlightMode.RTL) and not self.armed:
            return CommandResult.DENIED
        elif mode in (FlightMode.MISSION, FlightMode.MANUAL):
            return CommandResult.UNSUPPORTED
        elif mode == FlightMode.READY:
            return CommandResult.DENIED
        self._set_mode(mode, f"{source} set {mode.name}")
        return CommandResult.ACCEPTED

    def pilot_switch(self, mode: FlightMode) -> CommandResult:
        """The simulated RC pilot flips the mode switch; like real RC it overrides everything."""
        if mode not in PILOT_MODES:
            return CommandResult.UNSUPPORTED
        if mode in (FlightMode.LAND, FlightMode.RTL) and not self.armed:
            return CommandResult.DENIED
        self._set_mode(mode, f"Pilot switched to {mode.name}", force_event=True)
        return CommandResult.ACCEPTED

    def set_velocity_ned(self, vn: float, ve: float, vd: float, yaw_deg: float | None) -> None:
        """Offboard setpoint: NED velocity (m/s) and absolute heading (deg), MAV_FRAME_LOCAL_NED."""
        yaw = math.radians(yaw_deg) if yaw_deg is not None and math.isfinite(yaw_deg) else None
        self._offboard = _OffboardSetpoint(self.time_s, False, _finite3(vn, ve, vd), yaw_rad=yaw)

    def set_velocity_body(self, vx: float, vy: float, vz: float, yaw_rate_deg_s: float) -> None:
        """Offboard setpoint: body forward/right/down velocity (m/s) and yaw rate (deg/s)."""
        rate = math.radians(yaw_rate_deg_s) if math.isfinite(yaw_rate_deg_s) else 0.0
        self._offboard = _OffboardSetpoint(self.time_s, True, _finite3(vx, vy, vz), yaw_rate_rad_s=rate)

    # -- fault injection --------------------------------------------------------------------
    def inject_fault(self, fault: Fault | Mapping[str, Any]) -> Fault:
        """Schedule a fault (a Fault or its table form) with at_s counted from now; returns it with
        absolute times. Raises FaultError for a bad table. A fault due now takes effect at once."""
        f = parse_fault(fault)
        f = replace(f, at_s=self.time_s + f.at_s)
        self.faults.add(f)
        self._apply_faults()
        return f

    def clear_faults(self) -> int:
        """Drop every scheduled and active fault, restoring the knobs they held; returns how many."""
        count = len(self.faults)
        self._record_fault_events(self.faults.clear(self.time_s))
        self._apply_faults()
        return count

    def camera_fault(self) -> str | None:
        """What the camera stub should do now: None, "freeze" or "black"."""
        return self.faults.camera_state(self.time_s)

    def link_state(self) -> LinkState:
        """What the MAVLink link suffers now (down, latency_s, loss)."""
        return self.faults.link_state(self.time_s)

    def _apply_faults(self) -> None:
        self._record_fault_events(self.faults.apply(self, self.time_s))

    def _record_fault_events(self, events: list[FaultEvent]) -> None:
        for ev in events:
            self.fault_events.append(ev)
            # STATUSTEXT, so a ground station or the app's log sees every fault come and go.
            self._announce(SEV_WARNING if ev.phase == "start" else SEV_NOTICE, ev.text)

    @property
    def environment(self) -> Environment:
        return self.dynamics.environment

    def set_environment(self, env: Environment) -> None:
        self.dynamics.set_environment(env)

    def set_motor_health(self, index: int, health: float) -> None:
        self.dynamics.motor_health[index] = float(np.clip(health, 0.0, 1.0))

    def set_gps_glitch(self, offset_ned: tuple[float, float, float]) -> None:
        self._gps_offset = np.array(offset_ned, dtype=float)

    def set_battery_remaining(self, fraction: float) -> None:
        """Battery sag: the pack's charge drops to `fraction`; the battery failsafes react next tick."""
        self.battery.force_remaining(fraction)

    # -- outputs ----------------------------------------------------------------------------
    def drain_status_texts(self) -> list[StatusText]:
        out, self._status = self._status, []
        return out

    def system_status(self) -> int:
        """MAV_STATE: 3 standby (disarmed), 4 active (armed), 5 critical (battery critical)."""
        if self.battery.remaining <= self.params["BAT_CRIT_THR"]:
            return 5
        return 4 if self.armed else 3

    def true_position_ned(self) -> np.ndarray:
        """Ground-truth position in the local frame (the world's frame), metres."""
        if self._truth_cache is not None and self._truth_cache[0] == self._step_count:
            return self._truth_cache[1]
        rb = self.dynamics.state()
        n, e, d = pymap3d.geodetic2ned(
            rb.lat_deg, rb.lon_deg, rb.alt_amsl_m, self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m
        )
        pos = np.array([n, e, d])
        self._truth_cache = (self._step_count, pos)
        return pos

    def state(self) -> VehicleState:
        """Ground truth, in the shape the endpoint and the app's in-process vehicle report."""
        rb = self.dynamics.state()
        roll, pitch, yaw = rb.euler_rad
        return VehicleState(
            time_s=self.time_s,
            position_ned=self.true_position_ned().copy(),
            velocity_ned=rb.velocity_ned,
            quaternion=quat_from_euler(roll, pitch, yaw),
            euler_rad=rb.euler_rad,
            rates_body=rb.rates_body,
            geo=GeoPoint(rb.lat_deg, rb.lon_deg, rb.alt_amsl_m),
            armed=self.armed,
            landed=self.landed,
            mode=self.mode,
            battery=self.battery.state(),
            home=self.home,
            gps_fix=not self.gps_lost,
            motors=self._motors.copy(),
        )

    @property
    def last_offboard_setpoint_s(self) -> float | None:
        """Sim time of the last offboard setpoint received (tests check the app stopped sending)."""
        return None if self._offboard is None else self._offboard.time_s

    def estimated_position_ned(self) -> np.ndarray:
        """What the vehicle believes (noise and injected GPS faults included)."""
        return self._estimate_pos.copy()

    def battery_state(self) -> BatteryState:
        return self.battery.state()

    # -- internals --------------------------------------------------------------------------
    def _announce(self, severity: int, text: str) -> None:
        self._status.append(StatusText(self.time_s, severity, text))

    def _changed(self) -> None:
        self.mode_change_count += 1

    def _set_mode(self, mode: FlightMode, reason: str, force_event: bool = False) -> None:
        if mode == self.mode and not force_event:
            return
        previous = self.mode
        self.mode = mode
        if mode in (FlightMode.HOLD, FlightMode.POSCTL, FlightMode.ALTCTL):
            self._hold_position = None  # re-captured after braking
        if mode == FlightMode.LAND:
            self._hold_position = self._estimate_pos.copy()
        if mode == FlightMode.RTL:
            self._rtl_phase = "climb"
        if mode != FlightMode.TAKEOFF:
            self._takeoff_target = None
        if mode != previous:
            self._changed()
        self._announce(SEV_INFO, reason)

    def _disarm(self, why: str) -> None:
        self.armed = False
        self._motors[:] = 0.0
        self._pos_ctl.reset()
        self._att_ctl.reset()
        if self.mode in (FlightMode.TAKEOFF, FlightMode.OFFBOARD, FlightMode.RTL):
            self.mode = FlightMode.HOLD
        self._announce(SEV_INFO, f"Disarmed by {why}")
        self._changed()

    def _current_geo(self) -> GeoPoint:
        rb = self.dynamics.state()
        return GeoPoint(rb.lat_deg, rb.lon_deg, rb.alt_amsl_m)

    def _true_yaw(self) -> float:
        return float(self.dynamics.state().euler_rad[2])

    def _update_estimate(self) -> None:
        c = self.config
        truth = self.true_position_ned()
        rb = self.dynamics.state()
        if not self.gps_lost:
            noise = self._rng.normal(0.0, c.position_noise_m, 3) if c.position_noise_m > 0 else 0.0
            self._estimate_pos = truth + self._gps_offset + noise
        else:  # dead-reckon on velocity: the estimate drifts as a real EKF's would without GPS
            self._estimate_pos = self._estimate_pos + self._estimate_vel * (self._outer_every * self.dt)
        vnoise = self._rng.normal(0.0, c.velocity_noise_ms, 3) if c.velocity_noise_ms > 0 else 0.0
        self._estimate_vel = rb.velocity_ned + vnoise

    def _outer_loop(self, dt: float) -> None:
        """Mode logic, failsafes, position and velocity control at control_hz."""
        self._update_estimate()
        rb = self.dynamics.state()
        self.battery.update(rb.thrust_n, dt)
        self._battery_failsafe()
        if not self.armed:
            self._att_sp = None
            return
        vel_sp, yaw_sp, yaw_rate_ff = self._mode_setpoint(dt)
        self._land_detector(rb, vel_sp, dt)
        if not self.armed:
            self._att_sp = None
            return
        self._att_sp = self._pos_ctl.attitude_from_velocity(
            vel_sp, self._estimate_vel, yaw_sp, dt, yaw_rate_ff
        )
        if self.landed and vel_sp[2] >= -0.1:
            # Spinning at idle on the ground: don't let integrators wind up against the ground.
            self._pos_ctl.reset()
            self._att_sp = None

    def _mode_setpoint(self, dt: float) -> tuple[np.ndarray, float, float]:
        """Velocity setpoint (NED), heading and yaw-rate feed-forward for the current mode."""
        p = self.params
        pos, vel = self._estimate_pos, self._estimate_vel
        v_xy, v_up, v_dn = p["MPC_XY_VEL_MAX"], p["MPC_Z_VEL_MAX_UP"], p["MPC_Z_VEL_MAX_DN"]
        yaw_rate_ff = 0.0
        mode = self.mode
        if mode == FlightMode.OFFBOARD:
            sp = self._offboard
            if sp is None or self.time_s - sp.time_s > p["COM_OF_LOSS_T"]:
                self._announce(SEV_WARNING, "Offboard setpoints lost: switching to Hold")
                self._set_mode(FlightMode.HOLD, "Failsafe: offboard lost, holding position")
                return self._mode_setpoint(dt)
            if sp.body_frame:
                yaw = self._true_yaw()
                c, s = math.cos(yaw), math.sin(yaw)
                v = np.array([c * sp.velocity[0] - s * sp.velocity[1], s * sp.velocity[0] + c * sp.velocity[1],
                              sp.velocity[2]])
                self._yaw_sp = wrap_pi_half_open(self._yaw_sp + sp.yaw_rate_rad_s * dt)
                yaw_rate_ff = sp.yaw_rate_rad_s
            else:
                v = sp.velocity.copy()
                if sp.yaw_rad is not None:
                    self._yaw_sp = self._slew_yaw(sp.yaw_rad, dt)
            return limit_velocity(v, v_xy, v_up, v_dn), self._yaw_sp, yaw_rate_ff
        if mode == FlightMode.TAKEOFF and self._takeoff_target is not None:
            target = self._takeoff_target
            v = self._pos_ctl.velocity_from_position(target, pos, np.zeros(3), 1.0, p["MPC_TKO_SPEED"], v_dn)
            if abs(pos[2] - target[2]) < 0.3:
                self._announce(SEV_INFO, "Takeoff complete")
                self._set_mode(FlightMode.HOLD, "Holding after takeoff")
                self._hold_position = target.copy()
            return v, self._yaw_sp, 0.0
        if mode == FlightMode.LAND:
            hold = self._hold_position if self._hold_position is not None else pos
            v = self._pos_ctl.velocity_from_position(hold, pos, np.zeros(3), 2.0, v_up, v_dn)
            v[2] = p["MPC_LAND_SPEED"] if -pos[2] < 8.0 or not math.isfinite(pos[2]) else v_dn
            return v, self._yaw_sp, 0.0
        if mode == FlightMode.RTL:
            return self._rtl_setpoint(pos, vel, dt)
        # HOLD, POSCTL (sticks centred), ALTCTL, READY: brake, then hold where the vehicle stopped.
        if self.landed:
            return np.zeros(3), self._yaw_sp, 0.0
        if self._hold_position is None:
            if np.linalg.norm(vel) > 0.4:
                return np.zeros(3), self._yaw_sp, 0.0
            self._hold_position = pos.copy()
        v = self._pos_ctl.velocity_from_position(self._hold_position, pos, np.zeros(3), v_xy, v_up, v_dn)
        return v, self._yaw_sp, 0.0

    def _rtl_setpoint(self, pos: np.ndarray, vel: np.ndarray, dt: float) -> tuple[np.ndarray, float, float]:
        p = self.params
        home_ned = np.array(
            pymap3d.geodetic2ned(
                self.home.lat_deg, self.home.lon_deg, self.home.alt_m,
                self.origin.lat_deg, self.origin.lon_deg, self.origin.alt_m,
            )
        )
        ret_alt = max(p["RTL_RETURN_ALT"], -pos[2])
        if self._rtl_phase == "climb":
            target = np.array([pos[0], pos[1], -ret_alt])
            if -pos[2] >= p["RTL_RETURN_ALT"] - 0.5:
                self._rtl_phase = "return"
                self._rtl_alt = -pos[2]
            v = self._pos_ctl.velocity_from_position(target, pos, np.zeros(3), 0.5, p["MPC_Z_VEL_MAX_UP"], 1.0)
            return v, self._yaw_sp, 0.0
        if self._rtl_phase == "return":
            target = np.array([home_ned[0], home_ned[1], -getattr(self, "_rtl_alt", ret_alt)])
            to_home = target[:2] - pos[:2]
            if np.linalg.norm(to_home) > 2.0:
                self._yaw_sp = self._slew_yaw(math.atan2(to_home[1], to_home[0]), dt)
            else:
                self._rtl_phase = "land"
                self._hold_position = np.array([home_ned[0], home_ned[1], pos[2]])
                self._announce(SEV_INFO, "RTL: landing at home")
            v = self._pos_ctl.velocity_from_position(target, pos, np.zeros(3), p["MPC_XY_CRUISE"], 1.0, 1.0)
            return v, self._yaw_sp, 0.0
        hold = self._hold_position if self._hold_position is not None else pos
        v = self._pos_ctl.velocity_from_position(hold, pos, np.zeros(3), 1.0, 1.0, 1.0)
        v[2] = p["MPC_LAND_SPEED"] if -pos[2] < 8.0 else p["MPC_Z_VEL_MAX_DN"]
        return v, self._yaw_sp, 0.0

    def _slew_yaw(self, target: float, dt: float) -> float:
        """Move the heading setpoint toward target at MPC_YAWRAUTO_MAX, so big steps stay smooth."""
        step = math.radians(self.params["MPC_YAWRAUTO_MAX"]) * dt
        err = wrap_pi_half_open(target - self._yaw_sp)
        return wrap_pi_half_open(self._yaw_sp + max(-step, min(step, err)))

    def _land_detector(self, rb, vel_sp: np.ndarray, dt: float) -> None:  # type: ignore[no-untyped-def]
        """PX4-like: on the ground, not climbing, wanting to descend -> landed; auto-disarm after it."""
        wants_down = vel_sp[2] > 0.1 or self.mode == FlightMode.LAND
        if self.landed:
            if not rb.on_ground or rb.alt_agl_m > 0.3 or vel_sp[2] < -0.2:
                if rb.alt_agl_m > 0.2:
                    self.landed = False
                    self._changed()
            elif self.time_s - max(self._armed_since, self._landed_since) > self.params["COM_DISARM_PRFLT"]:
                if self.mode not in (FlightMode.TAKEOFF,):
                    self._disarm("auto preflight disarming")
            return
        if rb.on_ground and abs(rb.velocity_ned[2]) < 0.3 and wants_down:
            self._touchdown_timer += dt
        else:
            self._touchdown_timer = 0.0
        if self._touchdown_timer > 0.5:
            self.landed = True
            self._landed_since = self.time_s
            self._touchdown_timer = 0.0
            self._announce(SEV_INFO, "Landing detected")
            self._changed()
            if self.mode in (FlightMode.LAND, FlightMode.RTL):
                self._disarm("auto disarm on land")

    def _battery_failsafe(self) -> None:
        rem = self.battery.remaining
        p = self.params
        if self.armed and not self.landed and rem <= p["BAT_CRIT_THR"] and self.mode != FlightMode.LAND:
            self._announce(SEV_CRITICAL, "Battery critical: landing")
            self._set_mode(FlightMode.LAND, "Failsafe: battery critical")
        elif rem <= p["BAT_LOW_THR"] and not getattr(self, "_low_warned", False):
            self._low_warned = True
            self._announce(SEV_WARNING, f"Battery low: {rem * 100:.0f} % remaining")

    def _inner_loop(self) -> None:
        """Attitude and rate control at the physics rate, then one physics step."""
        rb = self.dynamics.state()
        if not self.armed:
            self._motors[:] = 0.0
        elif self._att_sp is None:
            self._motors[:] = 0.08  # armed on the ground: props at idle
        else:
            c = self.config
            gyro = rb.rates_body + (self._rng.normal(0.0, c.gyro_noise_rad_s, 3) if c.gyro_noise_rad_s else 0.0)
            q = quat_from_euler(*rb.euler_rad)
            rate_sp = self._att_ctl.rates_from_attitude(self._att_sp.quaternion, q, self._att_sp.yaw_rate_ff)
            torques = self._att_ctl.torques_from_rates(rate_sp, gyro, self.dt, in_air=not self.landed)
            self._motors = self._mixer.mix(self._att_sp.thrust_n, torques, armed=True)
        self.dynamics.step(self._motors)
        self._truth_cache = None


def _finite3(a: float, b: float, c: float) -> np.ndarray:
    """Offboard velocities with NaN/inf treated as zero (PX4 ignores non-finite setpoint fields)."""
    v = np.array([a, b, c], dtype=float)
    return np.where(np.isfinite(v), v, 0.0)
