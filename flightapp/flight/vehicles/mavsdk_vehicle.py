"""The vehicle over MAVLink through the `mavsdk` v4 asyncio API: a PX4 SITL, our SITL, or a real PX4.

Telemetry arrives through MAVSDK subscriptions into one latest-value record, so the runner reads
state without awaiting. Positions relative to home use pymap3d (WGS-84), not a flat-earth shortcut.
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from dataclasses import dataclass, field

import numpy as np
import pymap3d
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkConnectionError
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityBodyYawspeed
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.logging import LogLevel, log_subscribe

from flightapp.flight.vehicles.protocol import GeoPoint, Telemetry, VehicleError, WallClock, severity_level

# MAVSDK telemetry FlightMode names -> the PX4 names the app (and sim.state.FlightMode) uses.
_MODE_NAMES = {
    "RETURN_TO_LAUNCH": "RTL",
    "READY": "READY",
}


log = logging.getLogger("mavsdk")


def _route_mavsdk_logs() -> None:
    """MAVSDK prints debug lines to the console; send them to Python logging (warnings shown)."""
    levels = {LogLevel.DEBUG: logging.DEBUG, LogLevel.INFO: logging.INFO, LogLevel.WARN: logging.WARNING,
              LogLevel.ERROR: logging.ERROR}

    def handler(level, message, file, line) -> bool:  # type: ignore[no-untyped-def]
        log.log(levels.get(level, logging.INFO), "%s", message)
        return True

    log_subscribe(handler)


@dataclass
class _Latest:
    position_ned: np.ndarray = field(default_factory=lambda: np.full(3, math.nan))
    velocity_ned: np.ndarray = field(default_factory=lambda: np.zeros(3))
    quaternion: np.ndarray = field(default_factory=lambda: np.array([1.0, 0.0, 0.0, 0.0]))
    yaw_rad: float = 0.0
    lat: float = math.nan
    lon: float = math.nan
    alt_amsl: float = math.nan
    rel_alt: float = math.nan
    home: GeoPoint | None = None
    armed: bool = False
    in_air: bool = False
    flight_mode: str = "UNKNOWN"
    battery_remaining: float = math.nan
    battery_voltage: float = math.nan


class MavsdkVehicle:
    """Vehicle protocol over mavsdk v4 (`udpin://0.0.0.0:14540` for PX4 SITL and our `flightapp sim`)."""

    def __init__(self, url: str, clock: WallClock | None = None) -> None:
        self.url = url
        self.clock = clock or WallClock()
        self._latest = _Latest()
        self._status: list[tuple[str, str]] = []
        self._tasks: list[asyncio.Task] = []
        self._mavsdk = None
        self._system = None
        self._offboard_active = False

    async def connect(self, timeout_s: float = 20.0) -> None:
        _route_mavsdk_logs()
        config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkConnectionError as e:
            raise VehicleError(f"cannot open {self.url}: {e}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=timeout_s)
        if system is None:
            raise VehicleError(f"no autopilot heard on {self.url} within {timeout_s:.0f} s")
        self._system = system
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.telemetry_plugin = TelemetryAsync(system)
        self.param = ParamAsync(system)
        self._start_subscriptions()
        await self._wait_ready(timeout_s)

    async def _wait_ready(self, timeout_s: float) -> None:
        async def healthy() -> None:
            async for health in self.telemetry_plugin.subscribe_health():
                if health.is_global_position_ok and health.is_home_position_ok and health.is_local_position_ok:
                    return

        try:
            await asyncio.wait_for(healthy(), timeout_s)
        except TimeoutError:
            raise VehicleError(f"vehicle on {self.url} not healthy (position/home) within {timeout_s:.0f} s") from None
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while self._latest.home is None or math.isnan(self._latest.position_ned[0]):
            if loop.time() > deadline:
                raise VehicleError("no home position or local position received")
            await asyncio.sleep(0.05)

    def _start_subscriptions(self) -> None:
        t = self.telemetry_plugin
        latest = self._latest

        async def follow(gen, apply) -> None:  # type: ignore[no-untyped-def]
            with contextlib.suppress(asyncio.CancelledError):
                async for value in gen:
                    apply(value)

        def pv(v) -> None:  # type: ignore[no-untyped-def]
            latest.position_ned = np.array([v.position.north_m, v.position.east_m, v.position.down_m])
            latest.velocity_ned = np.array([v.velocity.north_m_s, v.velocity.east_m_s, v.velocity.down_m_s])

        def att(q) -> None:  # type: ignore[no-untyped-def]
            latest.quaternion = np.array([q.w, q.x, q.y, q.z])
            latest.yaw_rad = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y * q.y + q.z * q.z))

        def pos(p) -> None:  # type: ignore[no-untyped-def]
            latest.lat, latest.lon = p.latitude_deg, p.longitude_deg
            latest.alt_amsl, latest.rel_alt = p.absolute_altitude_m, p.relative_altitude_m

        def home(h) -> None:  # type: ignore[no-untyped-def]
            latest.home = GeoPoint(h.latitude_deg, h.longitude_deg, h.absolute_altitude_m)

        def mode(m) -> None:  # type: ignore[no-untyped-def]
            latest.flight_mode = _MODE_NAMES.get(m.name, m.name)

        def battery(b) -> None:  # type: ignore[no-untyped-def]
            latest.battery_remaining = b.remaining_percent / 100.0 if b.remaining_percent > 1.0 else b.remaining_percent
            latest.battery_voltage = b.voltage_v

        subs = [
            (t.subscribe_position_velocity_ned(), pv),
            (t.subscribe_attitude_quaternion(), att),
            (t.subscribe_position(), pos),
            (t.subscribe_home(), home),
            (t.subscribe_armed(), lambda a: setattr(latest, "armed", bool(a))),
            (t.subscribe_in_air(), lambda a: setattr(latest, "in_air", bool(a))),
            (t.subscribe_flight_mode(), mode),
            (t.subscribe_battery(), battery),
            # MAVSDK's StatusTextType counts up from DEBUG=0 to EMERGENCY=7: the reverse of MAV_SEVERITY.
            (t.subscribe_status_text(), lambda st: self._status.append((severity_level(7 - int(st.type)), st.text))),
        ]
        self._tasks = [asyncio.ensure_future(follow(gen, fn)) for gen, fn in subs]

    def status_texts(self) -> list[tuple[str, str]]:
        out, self._status = self._status, []
        return out

    def telemetry(self) -> Telemetry:
        lt = self._latest
        rel_alt = lt.rel_alt
        if lt.home is not None and not math.isnan(lt.lat):
            _, _, down = pymap3d.geodetic2ned(
                lt.lat, lt.lon, lt.alt_amsl, lt.home.lat_deg, lt.home.lon_deg, lt.home.alt_m
            )
            rel_alt = -down
        return Telemetry(
            time_s=self.clock.now(),
            position_ned=lt.position_ned.copy(),
            velocity_ned=lt.velocity_ned.copy(),
            quaternion=lt.quaternion.copy(),
            yaw_rad=lt.yaw_rad,
            lat_deg=lt.lat,
            lon_deg=lt.lon,
            alt_amsl_m=lt.alt_amsl,
            relative_alt_m=rel_alt,
            home=lt.home,
            armed=lt.armed,
            in_air=lt.in_air,
            flight_mode=lt.flight_mode,
            battery_remaining=lt.battery_remaining,
            battery_voltage_v=lt.battery_voltage,
        )

    async def _call(self, what: str, coro) -> None:  # type: ignore[no-untyped-def]
        try:
            await coro
        except Exception as e:  # MAVSDK raises ActionError/OffboardError with a result enum
            result = getattr(e, "result", None)
            detail = getattr(result, "name", None) or str(e)
            raise VehicleError(f"{what} failed: {detail}") from None

    async def arm(self) -> None:
        await self._call("arm", self.action.arm())

    async def takeoff(self, altitude_m: float) -> None:
        await self._call("set takeoff altitude", self.action.set_takeoff_altitude(float(altitude_m)))
        await self._call("takeoff", self.action.takeoff())

    async def start_offboard(self) -> None:
        await self._call("offboard setpoint", self.offboard.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0)))
        await self._call("start offboard", self.offboard.start())
        self._offboard_active = True

    async def set_velocity_body(self, forward: float, right: float, down: float, yaw_rate_deg_s: float) -> None:
        if not self._offboard_active:
            return
        await self._call(
            "velocity setpoint",
            self.offboard.set_velocity_body(VelocityBodyYawspeed(forward, right, down, yaw_rate_deg_s)),
        )

    async def stop_commanding(self) -> None:
        # MAVSDK's offboard.stop() would switch the vehicle to HOLD and fight a pilot who has taken
        # over, so we only stop sending; MAVSDK's own resend loop ends once its mode leaves OFFBOARD.
        self._offboard_active = False

    async def hold(self) -> None:
        self._offboard_active = False
        await self._call("hold", self.action.hold())

    async def land(self) -> None:
        self._offboard_active = False
        await self._call("land", self.action.land())

    async def return_to_launch(self) -> None:
        self._offboard_active = False
        await self._call("return to launch", self.action.return_to_launch())

    async def close(self) -> None:
        self._offboard_active = False
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
