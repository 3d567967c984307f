"""Messages shared by the simulated vehicle, its MAVLink endpoint and the in-process vehicle."""

from __future__ import annotations

import enum
from dataclasses import dataclass, field

import numpy as np


class FlightMode(enum.Enum):
    """PX4 multirotor flight modes the sim implements, with PX4's (main, sub) custom-mode numbers."""

    MANUAL = (1, 0)
    ALTCTL = (2, 0)
    POSCTL = (3, 0)
    READY = (4, 1)  # AUTO_READY: PX4 reports this while disarmed on the ground
    TAKEOFF = (4, 2)
    HOLD = (4, 3)  # AUTO_LOITER
    MISSION = (4, 4)
    RTL = (4, 5)
    LAND = (4, 6)
    OFFBOARD = (6, 0)

    @property
    def custom_mode(self) -> int:
        """The 32-bit custom_mode PX4 puts in HEARTBEAT: main << 16 | sub << 24."""
        main, sub = self.value
        return (main << 16) | (sub << 24)

    @classmethod
    def from_custom_mode(cls, custom_mode: int) -> FlightMode | None:
        main = (custom_mode >> 16) & 0xFF
        sub = (custom_mode >> 24) & 0xFF
        for mode in cls:
            if mode.value == (main, sub):
                return mode
        if main == 4 and sub == 0:
            return cls.HOLD
        return None


class CommandResult(enum.Enum):
    """Outcome of a command, mapped 1:1 onto MAV_RESULT by the MAVLink endpoint."""

    ACCEPTED = 0
    TEMPORARILY_REJECTED = 1
    DENIED = 2
    UNSUPPORTED = 3
    FAILED = 4


@dataclass(frozen=True)
class GeoPoint:
    """WGS-84 position; alt is metres above mean sea level."""

    lat_deg: float
    lon_deg: float
    alt_m: float


@dataclass
class BatteryState:
    voltage_v: float
    current_a: float
    remaining: float  # 0..1
    consumed_mah: float


@dataclass
class VehicleState:
    """Ground truth of the simulated vehicle at one instant (NED frame relative to home)."""

    time_s: float
    position_ned: np.ndarray  # m, relative to home
    velocity_ned: np.ndarray  # m/s
    quaternion: np.ndarray  # w, x, y, z body->NED
    euler_rad: np.ndarray  # roll, pitch, yaw
    rates_body: np.ndarray  # p, q, r rad/s
    geo: GeoPoint
    armed: bool
    landed: bool
    mode: FlightMode
    battery: BatteryState
    home: GeoPoint
    gps_fix: bool = True
    motors: np.ndarray = field(default_factory=lambda: np.zeros(4))

    @property
    def yaw_rad(self) -> float:
        return float(self.euler_rad[2])

    @property
    def relative_alt_m(self) -> float:
        return float(-self.position_ned[2])


@dataclass(frozen=True)
class StatusText:
    """An event the vehicle announces (MAVLink STATUSTEXT)."""

    time_s: float
    severity: int  # MAV_SEVERITY: 0 emergency .. 6 info
    text: str
