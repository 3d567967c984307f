"""Quadrotor flight dynamics: JSBSim's 6-DoF rigid body driven by our rotor model.

JSBSim integrates the equations of motion, gravity, ground contact, the atmosphere, wind and
turbulence. It knows nothing of rotors: every physics step we turn the four motor commands into
forces and moments (thrust ~ k * w^2 after a first-order motor lag, the props' reaction torque,
linear rotor drag plus quadratic body drag on the air-relative velocity) and hand them to the
model's <external_reactions>. The stock F450 is not used: it hovers only under closed-loop
control and has unrealistic drag; this model has physically sized parameters.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

FT = 0.3048  # metres per foot
LBF = 4.4482216152605  # newtons per pound-force
LBF_FT = LBF * FT  # newton-metres per pound-force-foot
GRAVITY = 9.80665
MODEL_ROOT = Path(__file__).parent / "models"


@dataclass(frozen=True)
class QuadParams:
    """Physical parameters of the airframe (they mirror sim/models/aircraft/quad/quad.xml)."""

    mass_kg: float = 1.5
    arm_m: float = 0.25  # centre to motor; motors sit at +-arm/sqrt(2) on x and y
    max_thrust_per_motor_n: float = 8.0  # thrust/weight ~2.2, hover at ~46 % thrust
    yaw_torque_per_thrust_m: float = 0.016  # prop reaction torque / thrust
    motor_tau_up_s: float = 0.030
    motor_tau_down_s: float = 0.050  # props spin down slower than they spin up
    rotor_drag_xy: float = 0.25  # N per m/s of air-relative velocity, in the rotor plane
    rotor_drag_z: float = 0.10
    body_cda_m2: float = 0.02  # quadratic drag area of the frame and payload
    gear_height_m: float = 0.15  # CG above the skids (the model's contact points)

# PX4 quad-X motor order: 0 front-right (CCW), 1 rear-left (CCW), 2 front-left (CW), 3 rear-right (CW).
# A CCW prop's reaction torque yaws the body clockwise from above, i.e. positive NED yaw.
MOTOR_YAW_SIGN = np.array([1.0, 1.0, -1.0, -1.0])


@dataclass
class Environment:
    """Wind and turbulence applied through JSBSim's atmosphere (NED, m/s)."""

    wind_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    turbulence_severity: float = 0.0  # 0 none .. 1 light .. 3 severe (MIL-F-8785C)


@dataclass
class RigidBodyState:
    """What the dynamics knows: geodetic position, NED velocity, attitude, rates, contact."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    alt_agl_m: float
    velocity_ned: np.ndarray
    euler_rad: np.ndarray
    rates_body: np.ndarray
    on_ground: bool
    motor_speed: np.ndarray = field(default_factory=lambda: np.zeros(4))
    thrust_n: np.ndarray = field(default_factory=lambda: np.zeros(4))


class QuadDynamics:
    """One quadrotor in JSBSim. `step(u)` advances one physics step with motor commands u in [0, 1]."""

    def __init__(
        self,
        lat_deg: float,
        lon_deg: float,
        ground_alt_amsl_m: float,
        yaw_rad: float = 0.0,
        dt: float = 1.0 / 250.0,
        params: QuadParams | None = None,
        seed: int = 0,
    ) -> None:
        import jsbsim  # deferred: jsbsim, the [sim] extra

        self.params = params or QuadParams()
        self.dt = dt
        self.motor_health = np.ones(4)
        self._motor_speed = np.zeros(4)
        self._thrust = np.zeros(4)  # per motor (N), as of the last step
        self._env = Environment()
        with _stdout_silenced():
            self._fdm = jsbsim.FGFDMExec(str(MODEL_ROOT), None)
            self._fdm.set_debug_level(0)
            loaded = self._fdm.load_model("quad")
        if not loaded:
            raise RuntimeError(f"JSBSim could not load the quad model from {MODEL_ROOT}")
        self._fdm.set_dt(dt)
        self._fdm["simulation/randomseed"] = float(seed)
        self._fdm["ic/lat-geod-deg"] = lat_deg
        self._fdm["ic/long-gc-deg"] = lon_deg
        self._fdm["ic/terrain-elevation-ft"] = ground_alt_amsl_m / FT
        self._fdm["ic/h-agl-ft"] = self.params.gear_height_m / FT
        self._fdm["ic/psi-true-deg"] = math.degrees(yaw_rad)
        for name in ("u", "v", "w", "p", "q", "r"):
            self._fdm[f"ic/{name}-fps" if name in "uvw" else f"ic/{name}-rad_sec"] = 0.0
        with _stdout_silenced():
            initialised = self._fdm.run_ic()
        if not initialised:
            raise RuntimeError("JSBSim failed to initialise the quad model")
        # Property nodes looked up once: by name, every access walks the property tree, and step()
        # and state() run at the physics rate.
        pm = self._fdm.get_property_manager()
        self._motor_nodes = [_node(pm, f"external_reactions/motor{i}/magnitude") for i in range(4)]
        self._yaw_node = _node(pm, "external_reactions/yaw_torque/magnitude-lbsft")
        self._drag_nodes = [_node(pm, f"external_reactions/drag_{a}/magnitude") for a in "xyz"]
        self._air_nodes = [_node(pm, f"velocities/{a}-aero-fps") for a in "uvw"]
        self._rho_node = _node(pm, "atmosphere/rho-slugs_ft3")
        self._state_nodes = [_node(pm, name) for name in _STATE_PROPERTIES]
        self.time_s = 0.0

    # -- environment ------------------------------------------------------------------------
    def set_environment(self, env: Environment) -> None:
        """Apply wind (m/s NED) and turbulence severity through JSBSim's atmosphere model."""
        self._env = env
        n, e, d = env.wind_ned
        self._fdm["atmosphere/wind-north-fps"] = n / FT
        self._fdm["atmosphere/wind-east-fps"] = e / FT
        self._fdm["atmosphere/wind-down-fps"] = d / FT
        if env.turbulence_severity > 0:
            self._fdm["atmosphere/turb-type"] = 3  # MIL-F-8785C Tustin
            self._fdm["atmosphere/turbulence/milspec/windspeed_at_20ft_AGL-fps"] = (
                max(1.0, math.hypot(n, e)) / FT
            )
            self._fdm["atmosphere/turbulence/milspec/severity"] = env.turbulence_severity
        else:
            self._fdm["atmosphere/turb-type"] = 0

    @property
    def environment(self) -> Environment:
        return self._env

    # -- stepping -----------------------------------------------------------------------------
    def step(self, u: np.ndarray) -> None:
        """Advance one physics step with normalised motor commands u (4,) in [0, 1]."""
        p = self.params
        u = np.asarray(u, dtype=float)
        if not np.isfinite(u).all():  # nan_to_num only when needed: its wrapper is slow at this rate
            u = np.nan_to_num(u)
        u = clip(u, 0.0, 1.0)
        tau = np.where(u > self._motor_speed, p.motor_tau_up_s, p.motor_tau_down_s)
        self._motor_speed += (u - self._motor_speed) * (self.dt / (tau + self.dt))
        thrust = p.max_thrust_per_motor_n * self.motor_health * self._motor_speed**2
        self._thrust = thrust
        for i, node in enumerate(self._motor_nodes):
            node.set_double_value(thrust[i] / LBF)
        self._yaw_node.set_double_value(float(np.dot(MOTOR_YAW_SIGN, thrust)) * p.yaw_torque_per_thrust_m / LBF_FT)
        # Drag acts on the velocity relative to the air, which is how wind pushes the vehicle.
        v_air = np.array([n.get_double_value() for n in self._air_nodes]) * FT
        rho = self._rho_node.get_double_value() * 515.378818
        quad = 0.5 * rho * p.body_cda_m2 * math.sqrt(v_air.dot(v_air)) * v_air  # = np.linalg.norm, cheaper
        drag = -np.array([p.rotor_drag_xy, p.rotor_drag_xy, p.rotor_drag_z]) * v_air - quad
        for i, node in enumerate(self._drag_nodes):
            node.set_double_value(drag[i] / LBF)
        self._fdm.run()
        self.time_s += self.dt

    def state(self) -> RigidBodyState:
        """Read the rigid-body state out of JSBSim in SI units."""
        (agl_ft, lat, lon, h_sl_ft, vn, ve, vd, phi, theta, psi, p_rate, q_rate, r_rate) = [
            n.get_double_value() for n in self._state_nodes]
        agl = agl_ft * FT
        on_ground = agl < self.params.gear_height_m + 0.03
        return RigidBodyState(
            lat_deg=lat,
            lon_deg=lon,
            alt_amsl_m=h_sl_ft * FT - self.params.gear_height_m,
            alt_agl_m=agl - self.params.gear_height_m,
            velocity_ned=np.array([vn, ve, vd]) * FT,
            euler_rad=np.array([phi, theta, psi]),
            rates_body=np.array([p_rate, q_rate, r_rate]),
            on_ground=on_ground,
            motor_speed=self._motor_speed.copy(),
            thrust_n=self._thrust.copy(),
        )


# The order state() unpacks them in.
_STATE_PROPERTIES = (
    "position/h-agl-ft", "position/lat-geod-deg", "position/long-gc-deg", "position/h-sl-ft",
    "velocities/v-north-fps", "velocities/v-east-fps", "velocities/v-down-fps",
    "attitude/phi-rad", "attitude/theta-rad", "attitude/psi-rad",
    "velocities/p-rad_sec", "velocities/q-rad_sec", "velocities/r-rad_sec",
)


def clip(x: Any, lo: float, hi: float) -> Any:
    """np.clip's values (NaN stays NaN) without its Python wrapper, which costs more than the physics
    at the 250 Hz rate the dynamics and the rate loop run at."""
    return np.minimum(np.maximum(x, lo), hi)


def _node(pm: Any, name: str) -> Any:
    node = pm.get_node(name)
    if node is None:
        raise RuntimeError(f"the JSBSim quad model has no property {name}")
    return node


def _libc_fflush() -> None:
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):
        pass


@contextlib.contextmanager
def _stdout_silenced() -> Iterator[None]:
    """JSBSim prints a banner and notes on the C-level stdout; keep the CLI's output clean."""
    sys.stdout.flush()
    devnull = os.open(os.devnull, os.O_WRONLY)
    saved = os.dup(1)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        _libc_fflush()  # JSBSim writes through C stdio: flush its buffer while it still goes to null
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
