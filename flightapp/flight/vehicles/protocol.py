"""What the mission runner needs from a vehicle, whichever one it is (MAVSDK link or in-process sim)."""

from __future__ import annotations

import asyncio
import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass(frozen=True)
class GeoPoint:
    """WGS-84 position; alt is metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float


class VehicleError(RuntimeError):
    """A vehicle command failed or the vehicle could not be reached; the message says which and why."""


@dataclass(frozen=True)
class Telemetry:
    """The latest vehicle state the app knows, in the local NED frame (origin: the EKF origin)."""

    time_s: float  # on the vehicle clock the runner uses (monotonic, or sim time in lockstep)
    position_ned: np.ndarray
    velocity_ned: np.ndarray
    quaternion: np.ndarray  # w, x, y, z
    yaw_rad: float
    lat_deg: float
    lon_deg: float
    alt_amsl_m: float
    relative_alt_m: float  # above home
    home: GeoPoint | None
    armed: bool
    in_air: bool
    flight_mode: str  # PX4 mode names: HOLD, OFFBOARD, POSCTL, LAND, ...
    battery_remaining: float  # 0..1
    battery_voltage_v: float

class Clock(Protocol):
    """The runner's time source: wall-clock monotonic on a real link, sim time in lockstep."""

    lockstep: bool

    def now(self) -> float: ...

    async def sleep(self, seconds: float) -> None: ...


class WallClock:
    lockstep = False

    def now(self) -> float:
        return time.monotonic()

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds))


class ScaledWallClock(WallClock):
    """The clock of a SITL running ``speed`` times faster than real time: the mission's seconds
    (replanning period, deadlines, timeouts) are the vehicle's seconds, so a waypoint meant for one
    second is flown for one simulated second, not ``speed`` of them."""

    def __init__(self, speed: float) -> None:
        self.speed = float(speed)
        self._t0 = time.monotonic()

    def now(self) -> float:
        return self._t0 + (time.monotonic() - self._t0) * self.speed

    async def sleep(self, seconds: float) -> None:
        await asyncio.sleep(max(0.0, seconds) / self.speed)


class Vehicle(Protocol):
    """A multirotor the app flies with offboard body-velocity + yaw-rate setpoints."""

    clock: Clock

    async def connect(self, timeout_s: float) -> None:
        """Reach the vehicle and wait until it is healthy, has a home position and is armable."""

    def telemetry(self) -> Telemetry:
        """Latest telemetry (non-blocking)."""

    def status_texts(self) -> list[tuple[str, str]]:
        """(level, text) the autopilot announced (STATUSTEXT) since the last call: failsafes, faults."""

    async def arm(self) -> None: ...

    async def takeoff(self, altitude_m: float) -> None: ...

    async def start_offboard(self) -> None:
        """Stream a zero setpoint, then switch to OFFBOARD (PX4 denies OFFBOARD without a stream)."""

    async def set_velocity_body(self, forward: float, right: float, down: float, yaw_rate_deg_s: float) -> None: ...

    async def stop_commanding(self) -> None:
        """Stop every offboard setpoint at once WITHOUT changing the flight mode (the pilot has it)."""

    async def hold(self) -> None: ...

    async def land(self) -> None: ...

    async def return_to_launch(self) -> None: ...

    async def close(self) -> None: ...


def severity_level(mav_severity: int) -> str:
    """MAV_SEVERITY (0 emergency .. 7 debug) as a log level."""
    return "ERROR" if mav_severity <= 3 else "WARN" if mav_severity == 4 else "INFO"
