"""The in-process vehicle: the same SimVehicle the MAVLink endpoint drives, called directly, in lockstep.

Sim time advances only when the runner sleeps, so a mission runs as fast as the CPU allows and
is deterministic for a seed. Used by `flightapp eval`, data collection and the fast tests.
"""

from __future__ import annotations

import asyncio

import numpy as np

from flightapp.flight.vehicles.protocol import GeoPoint, Telemetry, VehicleError, severity_level
from sim.state import CommandResult, FlightMode
from sim.vehicle import SimVehicle


class SimClock:
    """Lockstep clock: `sleep` steps the simulated vehicle instead of waiting."""

    lockstep = True

    def __init__(self, sim: SimVehicle) -> None:
        self._sim = sim

    def now(self) -> float:
        return self._sim.time_s

    async def sleep(self, seconds: float) -> None:
        if seconds > 0:
            self._sim.run_for(seconds)
        await asyncio.sleep(0)  # let other tasks (logging, monitors) run between steps


class InProcessVehicle:
    """Vehicle protocol over a SimVehicle, with PX4's command results turned into VehicleError."""

    def __init__(self, sim: SimVehicle) -> None:
        self.sim = sim
        self.clock = SimClock(sim)
        self._commanding = False

    async def connect(self, timeout_s: float = 0.0) -> None:
        self.sim.step()

    def telemetry(self) -> Telemetry:
        s = self.sim.state()
        pos = self.sim.estimated_position_ned()
        home_ned = np.zeros(3)
        return Telemetry(
            time_s=s.time_s,
            position_ned=pos,
            velocity_ned=s.velocity_ned,
            quaternion=s.quaternion,
            yaw_rad=s.yaw_rad,
            lat_deg=s.geo.lat_deg,
            lon_deg=s.geo.lon_deg,
            alt_amsl_m=s.geo.alt_m,
            relative_alt_m=float(-(pos[2] - home_ned[2])),
            home=None if s.home is None else GeoPoint(s.home.lat_deg, s.home.lon_deg, s.home.alt_m),
            armed=s.armed,
            in_air=not s.landed,
            flight_mode=s.mode.name,
            battery_remaining=s.battery.remaining,
            battery_voltage_v=s.battery.voltage_v,
        )

    def status_texts(self) -> list[tuple[str, str]]:
        return [(severity_level(st.severity), st.text) for st in self.sim.drain_status_texts()]

    async def arm(self) -> None:
        _check("arm", self.sim.arm())

    async def takeoff(self, altitude_m: float) -> None:
        _check("takeoff", self.sim.takeoff(altitude_m))

    async def start_offboard(self) -> None:
        self.sim.set_velocity_body(0.0, 0.0, 0.0, 0.0)
        _check("start offboard", self.sim.set_mode(FlightMode.OFFBOARD, source="app"))
        self._commanding = True

    async def set_velocity_body(self, forward: float, right: float, down: float, yaw_rate_deg_s: float) -> None:
        if self._commanding:
            self.sim.set_velocity_body(forward, right, down, yaw_rate_deg_s)

    async def stop_commanding(self) -> None:
        self._commanding = False

    async def hold(self) -> None:
        self._commanding = False
        _check("hold", self.sim.set_mode(FlightMode.HOLD, source="app"))

    async def land(self) -> None:
        self._commanding = False
        _check("land", self.sim.land())

    async def return_to_launch(self) -> None:
        self._commanding = False
        _check("return to launch", self.sim.return_to_launch())

    async def close(self) -> None:
        self._commanding = False


def _check(what: str, result: CommandResult) -> None:
    if result != CommandResult.ACCEPTED:
        raise VehicleError(f"{what} failed: {result.name.lower()}")
