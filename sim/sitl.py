"""Standalone SITL: a `SimVehicle` paced against the wall clock, reachable like PX4 SITL.

    flightapp sim [--scenario FILE] [--speed N] [--port 14540] [--control-port 14600] [--seed S]

MAVSDK connects with ``udpin://0.0.0.0:14540``, QGroundControl picks it up on UDP 14550, and the
simulated RC pilot / test harness talks JSON lines on TCP 127.0.0.1:14600 (sim/control_port.py).
One thread owns the vehicle: it steps physics, then polls the MAVLink endpoint and the control port.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sim.control_port import ControlPort
from sim.mavlink_endpoint import MavlinkEndpoint
from sim.scenario import Scenario, default_scenario, load_scenario
from sim.state import GeoPoint
from sim.vehicle import SimVehicle

log = logging.getLogger(__name__)

POLL_INTERVAL_S = 0.003  # wall time between endpoint/control polls
MAX_BATCH_SIM_S = 0.05  # physics done in one go before polling again, so I/O never starves
MAX_LAG_SIM_S = 0.5  # further behind than this and the clock is re-anchored instead of caught up


@dataclass
class SitlConfig:
    """How to run the SITL. Port 0 for bind_port/control_port picks a free one (see SitlPorts)."""

    scenario: str | Path | None = None
    speed: float = 1.0  # sim seconds per wall second
    mavlink_host: str = "127.0.0.1"  # where MAVSDK listens (PX4 SITL: 127.0.0.1:14540)
    mavlink_port: int = 14540
    bind_port: int = 18570  # our own UDP port, as PX4 SITL instance 0
    qgc_port: int | None = 14550  # extra target for QGroundControl; None to disable
    control_port: int = 14600
    seed: int = 0


@dataclass(frozen=True)
class SitlPorts:
    """The ports actually in use once the SITL is up."""

    mavlink_target: tuple[str, int]
    mavlink_bind: int
    control: int

    @property
    def mavsdk_url(self) -> str:
        return f"udpin://0.0.0.0:{self.mavlink_target[1]}"


def scenario_vehicle_kwargs(scenario: Scenario) -> dict[str, Any]:
    """A scenario's home, start pose and faults as SimVehicle keyword arguments."""
    home, start = scenario.home, scenario.start
    return {
        "home": GeoPoint(home.lat_deg, home.lon_deg, home.alt_m),
        "start_ned": (float(start.north_m), float(start.east_m), 0.0),
        "start_yaw_rad": float(start.yaw_rad),
        "faults": scenario.faults,
    }


def build_vehicle(config: SitlConfig) -> SimVehicle:
    """The vehicle at the scenario's start pose, with its faults (the default scenario's without one)."""
    scenario = load_scenario(config.scenario) if config.scenario is not None else default_scenario()
    return SimVehicle(seed=config.seed, **scenario_vehicle_kwargs(scenario))


def run_sitl(
    config: SitlConfig,
    stop_event: threading.Event | None = None,
    ready_callback: Callable[[SitlPorts], None] | None = None,
    vehicle: SimVehicle | None = None,
) -> None:
    """Run until `stop_event` is set (forever without one). Blocks; owns the vehicle while running."""
    if not config.speed > 0:
        raise ValueError(f"speed must be > 0, got {config.speed}")
    stop = stop_event or threading.Event()
    vehicle = vehicle or build_vehicle(config)
    extra = ((config.mavlink_host, config.qgc_port),) if config.qgc_port else ()
    endpoint = MavlinkEndpoint(
        vehicle,
        target=(config.mavlink_host, config.mavlink_port),
        # Loopback-only unless the client is elsewhere: a test SITL should not be reachable from outside.
        bind=("127.0.0.1" if config.mavlink_host.startswith("127.") else "0.0.0.0", config.bind_port),
        extra_targets=extra,
        fault_seed=config.seed,
    )
    try:
        control = ControlPort(vehicle, port=config.control_port)
    except OSError:
        endpoint.close()
        raise
    try:
        if ready_callback is not None:
            ready_callback(SitlPorts((config.mavlink_host, config.mavlink_port), endpoint.local_port, control.port))
        _loop(vehicle, endpoint, control, config.speed, stop)
    finally:
        control.close()
        endpoint.close()


def _loop(vehicle: SimVehicle, endpoint: MavlinkEndpoint, control: ControlPort, speed: float,
          stop: threading.Event) -> None:
    dt = vehicle.dt
    max_batch = max(1, int(MAX_BATCH_SIM_S / dt))
    wall0, sim0 = time.monotonic(), vehicle.time_s
    next_poll = wall0
    while not stop.is_set():
        behind = sim0 + (time.monotonic() - wall0) * speed - vehicle.time_s
        if behind > MAX_LAG_SIM_S:
            # Too slow for this speed (or the process was suspended): slip the clock, don't sprint.
            log.warning("SITL %.2f s behind real time x%.1f; slipping", behind, speed)
            wall0, sim0 = time.monotonic(), vehicle.time_s
            behind = 0.0
        steps = min(max_batch, int(behind / dt))
        if steps > 0:
            vehicle.step(steps)
        endpoint.poll(vehicle.time_s)
        control.poll()
        next_poll += POLL_INTERVAL_S
        pause = next_poll - time.monotonic()
        if pause > 0:
            stop.wait(pause)
        elif pause < -POLL_INTERVAL_S:
            next_poll = time.monotonic()  # overran: start a fresh cadence instead of bursting


class SitlThread:
    """The SITL on a background thread of this process (embedded mode, tests)."""

    def __init__(self, config: SitlConfig, vehicle: SimVehicle | None = None) -> None:
        self.config = config
        self._vehicle = vehicle
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._ports: SitlPorts | None = None
        self._error: BaseException | None = None
        self._thread: threading.Thread | None = None

    @property
    def ports(self) -> SitlPorts:
        if self._ports is None:
            raise RuntimeError("SITL not started")
        return self._ports

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    def start(self, timeout_s: float = 10.0) -> SitlPorts:
        if self._thread is not None:
            raise RuntimeError("SitlThread can only be started once")
        self._thread = threading.Thread(target=self._run, name="sitl", daemon=True)
        self._thread.start()
        if not self._ready.wait(timeout_s):
            self.stop()
            raise TimeoutError("SITL did not come up")
        if self._error is not None:
            raise RuntimeError(f"SITL failed to start: {self._error}") from self._error
        return self.ports

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout_s)

    def _run(self) -> None:
        def ready(ports: SitlPorts) -> None:
            self._ports = ports
            self._ready.set()

        try:
            run_sitl(self.config, self._stop, ready, vehicle=self._vehicle)
        except BaseException as exc:  # reported to start() / visible in the log
            self._error = exc
            log.exception("SITL thread died")
        finally:
            self._ready.set()

    def __enter__(self) -> SitlThread:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()
