"""A PX4-like multirotor control cascade: position -> velocity -> attitude -> body rates -> mixer.

The structure and default gains follow PX4's mc_pos_control / mc_att_control / mc_rate_control
(MPC_XY_P, MPC_XY_VEL_*_ACC, MC_*_P, ...), expressed in physical units because the plant is ours.
The rate loop runs at the physics rate; the position and attitude loops run slower (~50 Hz),
as on a flight controller.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from sim.dynamics import GRAVITY, MOTOR_YAW_SIGN, QuadParams, clip
from sim.rotations import quat_conjugate, quat_from_matrix, quat_multiply


@dataclass(frozen=True)
class ControllerGains:
    """Cascade gains and limits; names follow the PX4 parameters they stand for."""

    pos_p_xy: float = 0.95  # MPC_XY_P
    pos_p_z: float = 1.0  # MPC_Z_P
    vel_p_xy: float = 1.8  # MPC_XY_VEL_P_ACC
    vel_i_xy: float = 0.4  # MPC_XY_VEL_I_ACC
    vel_d_xy: float = 0.2  # MPC_XY_VEL_D_ACC
    vel_p_z: float = 4.0  # MPC_Z_VEL_P_ACC
    vel_i_z: float = 2.0  # MPC_Z_VEL_I_ACC
    tilt_max_rad: float = math.radians(35.0)  # MPC_TILTMAX_AIR
    acc_max_xy: float = 5.0  # MPC_ACC_HOR_MAX
    att_p_rp: float = 6.5  # MC_ROLL_P / MC_PITCH_P
    att_p_yaw: float = 2.8  # MC_YAW_P
    rate_max_rp: float = math.radians(220.0)  # MC_ROLLRATE_MAX
    rate_max_yaw: float = math.radians(200.0)  # MC_YAWRATE_MAX
    rate_p_rp: float = 22.0  # angular-acceleration per rad/s of rate error
    rate_i_rp: float = 8.0
    rate_d_rp: float = 0.25
    rate_p_yaw: float = 10.0
    rate_i_yaw: float = 2.0
    hover_thrust_margin: float = 0.05  # minimum collective, fraction of max, so props never stop in air


@dataclass
class AttitudeSetpoint:
    """What the position loop hands the attitude loop: a body-z direction, a heading, a thrust."""

    quaternion: np.ndarray  # w, x, y, z body->NED
    thrust_n: float
    yaw_rate_ff: float = 0.0


class PositionVelocityController:
    """Position P and velocity PID to an acceleration, then to a thrust vector and attitude setpoint."""

    def __init__(self, params: QuadParams, gains: ControllerGains) -> None:
        self.params = params
        self.gains = gains
        self._i = np.zeros(3)
        self._prev_vel_err = np.zeros(3)

    def reset(self) -> None:
        self._i[:] = 0.0
        self._prev_vel_err[:] = 0.0

    def velocity_from_position(
        self, pos_sp: np.ndarray, pos: np.ndarray, vel_ff: np.ndarray, v_max_xy: float, v_up: float, v_down: float
    ) -> np.ndarray:
        """Position error -> velocity setpoint, limited like PX4 (horizontal norm, separate up/down)."""
        g = self.gains
        err = pos_sp - pos
        v = vel_ff + np.array([g.pos_p_xy * err[0], g.pos_p_xy * err[1], g.pos_p_z * err[2]])
        return limit_velocity(v, v_max_xy, v_up, v_down)

    def attitude_from_velocity(
        self, vel_sp: np.ndarray, vel: np.ndarray, yaw_sp: float, dt: float, yaw_rate_ff: float = 0.0
    ) -> AttitudeSetpoint:
        """Velocity PID -> acceleration -> thrust vector, tilt-limited, with anti-windup."""
        g, p = self.gains, self.params
        err = vel_sp - vel
        d_err = (err - self._prev_vel_err) / dt
        self._prev_vel_err = err
        acc = np.array(
            [
                g.vel_p_xy * err[0] + g.vel_i_xy * self._i[0] + g.vel_d_xy * d_err[0],
                g.vel_p_xy * err[1] + g.vel_i_xy * self._i[1] + g.vel_d_xy * d_err[1],
                g.vel_p_z * err[2] + g.vel_i_z * self._i[2],
            ]
        )
        horiz = math.hypot(acc[0], acc[1])
        if horiz > g.acc_max_xy:
            acc[:2] *= g.acc_max_xy / horiz
        # Specific force the rotors must produce (NED, so gravity is +z).
        f = acc - np.array([0.0, 0.0, GRAVITY])
        # Keep at least a little lift so the tilt limit has a vertical component to act on.
        f[2] = min(f[2], -0.3 * GRAVITY)
        tilt_limited = _limit_tilt(f, g.tilt_max_rad)
        # _limit_tilt hands back f itself when it did not limit it (allclose, which is slow, would say so)
        unchanged = tilt_limited is f and math.isfinite(f[0] + f[1] + f[2])
        saturated = not unchanged and not np.allclose(tilt_limited, f)
        f = tilt_limited
        f_norm = math.sqrt(f.dot(f))  # = np.linalg.norm(f)
        thrust = float(f_norm * p.mass_kg)
        max_total = 4 * p.max_thrust_per_motor_n
        if thrust > max_total:
            saturated = True
            thrust = max_total
        if not saturated:
            self._i += err * dt
        self._i = clip(self._i, -5.0, 5.0)
        body_z = f / f_norm * -1.0
        return AttitudeSetpoint(_quat_from_z_and_yaw(body_z, yaw_sp), thrust, yaw_rate_ff)


class AttitudeRateController:
    """Attitude P (quaternion error, PX4's reduced-attitude split) and body-rate PID to torques."""

    def __init__(self, params: QuadParams, gains: ControllerGains) -> None:
        self.params = params
        self.gains = gains
        self._i = np.zeros(3)
        self._prev_rate = np.zeros(3)
        self._inertia = np.array([0.029, 0.029, 0.055])

    def reset(self) -> None:
        self._i[:] = 0.0

    def rates_from_attitude(self, q_sp: np.ndarray, q: np.ndarray, yaw_rate_ff: float) -> np.ndarray:
        """Quaternion attitude error -> body-rate setpoint (roll/pitch prioritised over yaw)."""
        g = self.gains
        q_err = quat_multiply(quat_conjugate(q), q_sp)
        if q_err[0] < 0:
            q_err = -q_err
        rate_sp = 2.0 * q_err[1:] * np.array([g.att_p_rp, g.att_p_rp, g.att_p_yaw])
        rate_sp[2] += yaw_rate_ff
        rate_sp[:2] = clip(rate_sp[:2], -g.rate_max_rp, g.rate_max_rp)
        rate_sp[2] = clip(rate_sp[2], -g.rate_max_yaw, g.rate_max_yaw)
        return rate_sp

    def torques_from_rates(self, rate_sp: np.ndarray, rates: np.ndarray, dt: float, in_air: bool) -> np.ndarray:
        """Body-rate PID -> torques (N m); integrators only run in the air, as PX4's do."""
        g = self.gains
        err = rate_sp - rates
        if in_air:
            self._i += err * dt
            self._i = clip(self._i, -0.5, 0.5)
        else:
            self._i[:] = 0.0
        d_rate = (rates - self._prev_rate) / dt
        self._prev_rate = rates.copy()
        kp = np.array([g.rate_p_rp, g.rate_p_rp, g.rate_p_yaw])
        ki = np.array([g.rate_i_rp, g.rate_i_rp, g.rate_i_yaw])
        kd = np.array([g.rate_d_rp, g.rate_d_rp, 0.0])
        ang_acc = kp * err + ki * self._i - kd * d_rate
        return ang_acc * self._inertia


class Mixer:
    """Quad-X allocation of collective thrust and torques to motor commands (inverse of thrust ~ u^2)."""

    def __init__(self, params: QuadParams) -> None:
        self.params = params
        d = params.arm_m / math.sqrt(2.0)
        km = params.yaw_torque_per_thrust_m
        # Rows: total thrust, roll, pitch, yaw torque; columns: motors 0..3 (see QuadDynamics).
        alloc = np.array(
            [
                [1.0, 1.0, 1.0, 1.0],
                [-d, d, d, -d],
                [d, -d, d, -d],
                km * MOTOR_YAW_SIGN,
            ]
        )
        self._inv = np.linalg.inv(alloc)

    def mix(self, thrust_n: float, torques: np.ndarray, armed: bool, idle: float = 0.08) -> np.ndarray:
        """Motor commands in [0, 1]; yaw is given up first when the motors saturate (as PX4 does)."""
        if not armed:
            return np.zeros(4)
        p = self.params
        f_max = p.max_thrust_per_motor_n
        per_motor = self._inv @ np.array([thrust_n, torques[0], torques[1], torques[2]])
        if per_motor.min() < 0.0 or per_motor.max() > f_max:
            no_yaw = self._inv @ np.array([thrust_n, torques[0], torques[1], 0.0])
            yaw_part = per_motor - no_yaw
            headroom = min(no_yaw.min(), f_max - no_yaw.max())
            yaw_max = np.abs(yaw_part).max()
            scale = max(0.0, min(1.0, headroom / yaw_max)) if yaw_max > 1e-9 else 0.0
            per_motor = no_yaw + scale * yaw_part
            # Still saturated: shift the collective to keep the roll/pitch differential.
            if per_motor.max() > f_max:
                per_motor -= per_motor.max() - f_max
            if per_motor.min() < 0.0:
                per_motor -= per_motor.min()
        per_motor = clip(per_motor, 0.0, f_max)
        return np.maximum(np.sqrt(per_motor / f_max), idle)


def limit_velocity(v: np.ndarray, v_max_xy: float, v_up: float, v_down: float) -> np.ndarray:
    """Limit horizontal speed by norm (direction kept) and vertical speed separately up and down."""
    out = v.astype(float).copy()
    h = math.hypot(out[0], out[1])
    if h > v_max_xy > 0:
        out[:2] *= v_max_xy / h
    out[2] = min(max(out[2], -v_up), v_down)
    return out


def _limit_tilt(f: np.ndarray, tilt_max: float) -> np.ndarray:
    """Keep the thrust direction within tilt_max of vertical, keeping its vertical component."""
    vertical = -f[2]
    horiz = math.hypot(f[0], f[1])
    max_h = vertical * math.tan(tilt_max)
    if horiz > max_h:
        out = f.copy()
        out[:2] *= max_h / horiz
        return out
    return f


def _quat_from_z_and_yaw(body_z: np.ndarray, yaw: float) -> np.ndarray:
    """Attitude whose body z axis is body_z (NED) and whose heading is yaw (PX4's bodyzToAttitude)."""
    z = body_z / math.sqrt(body_z.dot(body_z))  # = np.linalg.norm; this runs at 50 Hz in lockstep evals
    y_c = np.array([-math.sin(yaw), math.cos(yaw), 0.0])
    x = _cross(y_c, z)
    if z[2] < 0:
        x = -x
    x /= math.sqrt(x.dot(x))
    y = _cross(z, x)
    return quat_from_matrix(np.column_stack([x, y, z]))


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """np.cross of two 3-vectors, term for term as numpy computes it, without its axis handling."""
    a0, a1, a2 = float(a[0]), float(a[1]), float(a[2])
    b0, b1, b2 = float(b[0]), float(b[1]), float(b[2])
    return np.array([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])
