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

    @property
    def hover_thrust_n(self) -> float:
        return self.mass_kg * GRAVITY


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
        import jsbsim

        self.params = params or QuadParams()
        self.dt = dt
        self.motor_health = np.ones(4)
        self._motor_speed = np.zeros(4)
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
        u = np.clip(np.nan_to_num(np.asarray(u, dtype=float)), 0.0, 1.0)
        tau = np.where(u > self._motor_speed, p.motor_tau_up_s, p.motor_tau_down_s)
        self._motor_speed += (u - self._motor_speed) * (self.dt / (tau + self.dt))
        thrust = p.max_thrust_per_motor_n * self.motor_health * self._motor_speed**2
        self._thrust = thrust
        fdm = self._fdm
        for i in range(4):
            fdm[f"external_reactions/motor{i}/magnitude"] = thrust[i] / LBF
        fdm["external_reactions/yaw_torque/magnitude-lbsft"] = (
            float(np.dot(MOTOR_YAW_SIGN, thrust)) * p.yaw_torque_per_thrust_m / LBF_FT
        )
        # Drag acts on the velocity relative to the air, which is how wind pushes the vehicle.
        v_air = np.array(
            [fdm["velocities/u-aero-fps"], fdm["velocities/v-aero-fps"], fdm["velocities/w-aero-fps"]]
        ) * FT
        rho = fdm["atmosphere/rho-slugs_ft3"] * 515.378818
        quad = 0.5 * rho * p.body_cda_m2 * np.linalg.norm(v_air) * v_air
        drag = -np.array([p.rotor_drag_xy, p.rotor_drag_xy, p.rotor_drag_z]) * v_air - quad
        fdm["external_reactions/drag_x/magnitude"] = drag[0] / LBF
        fdm["external_reactions/drag_y/magnitude"] = drag[1] / LBF
        fdm["external_reactions/drag_z/magnitude"] = drag[2] / LBF
        fdm.run()
        self.time_s += self.dt

    def state(self) -> RigidBodyState:
        """Read the rigid-body state out of JSBSim in SI units."""
        fdm = self._fdm
        agl = fdm["position/h-agl-ft"] * FT
        on_ground = agl < self.params.gear_height_m + 0.03
        return RigidBodyState(
            lat_deg=fdm["position/lat-geod-deg"],
            lon_deg=fdm["position/long-gc-deg"],
            alt_amsl_m=fdm["position/h-sl-ft"] * FT - self.params.gear_height_m,
            alt_agl_m=agl - self.params.gear_height_m,
            velocity_ned=np.array(
                [fdm["velocities/v-north-fps"], fdm["velocities/v-east-fps"], fdm["velocities/v-down-fps"]]
            ) * FT,
            euler_rad=np.array([fdm["attitude/phi-rad"], fdm["attitude/theta-rad"], fdm["attitude/psi-rad"]]),
            rates_body=np.array(
                [fdm["velocities/p-rad_sec"], fdm["velocities/q-rad_sec"], fdm["velocities/r-rad_sec"]]
            ),
            on_ground=on_ground,
            motor_speed=self._motor_speed.copy(),
            thrust_n=getattr(self, "_thrust", np.zeros(4)).copy(),
        )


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
