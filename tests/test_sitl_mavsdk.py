"""The SITL flown through the real `mavsdk` package (libcmavsdk), exactly as the app talks to PX4 SITL.

Ports are picked free per test, everything is on loopback, and the sim runs faster than real time;
durations that matter are measured in sim time (from the control port), never in wall time.
"""

from __future__ import annotations

import asyncio
import json
import math
import select
import signal
import socket
import subprocess
import sys
import textwrap
import time
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any, TypeVar

import pytest
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError, OffboardResult, VelocityBodyYawspeed
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import FlightMode as MavFlightMode
from mavsdk.asyncio.plugins.telemetry import LandedState, TelemetryAsync

from mission.angles import wrap_pi_half_open
from sim.control_port import ControlClient
from sim.sitl import SitlConfig, SitlThread

pytestmark = [pytest.mark.sitl, pytest.mark.flaky(reruns=1)]  # see tests/test_mission_sitl.py

REPO = Path(__file__).resolve().parents[1]
CLI = "import sys; from flightapp.cli.sim import main; sys.exit(main(sys.argv[1:]))"
T = TypeVar("T")


class Client:
    """One MAVSDK ground station connected to the SITL."""

    def __init__(self, mavsdk: Mavsdk, system: Any) -> None:
        self.mavsdk = mavsdk
        self.telemetry = TelemetryAsync(system)
        self.action = ActionAsync(system)
        self.offboard = OffboardAsync(system)
        self.param = ParamAsync(system)

    async def wait_healthy(self, timeout_s: float = 15.0) -> None:
        await wait_for(self.telemetry.health_all_ok, bool, timeout_s, "health_all_ok")

    async def local_ned(self) -> tuple[float, float, float]:
        pv = await self.telemetry.position_velocity_ned()
        return pv.position.north_m, pv.position.east_m, pv.position.down_m

    async def yaw_rad(self) -> float:
        return math.radians((await self.telemetry.attitude_euler()).yaw_deg)


async def connect(mavlink_port: int) -> Client:
    mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
    await mavsdk.add_any_connection(f"udpin://0.0.0.0:{mavlink_port}")
    system = await mavsdk.first_autopilot(timeout_s=15.0)
    assert system is not None, "no autopilot discovered"
    return Client(mavsdk, system)


async def wait_for(get: Callable[[], Awaitable[T]], pred: Callable[[T], bool], timeout_s: float, what: str) -> T:
    deadline = time.monotonic() + timeout_s
    value: Any = None
    while time.monotonic() < deadline:
        value = await get()
        if pred(value):
            return value
        await asyncio.sleep(0.05)
    raise AssertionError(f"timed out waiting for {what}; last value {value!r}")


async def sim_sleep(ctrl: ControlClient, seconds: float, timeout_s: float = 30.0) -> None:
    """Sleep `seconds` of sim time (the SITL runs faster than the wall clock)."""
    t_end = ctrl.call({"cmd": "state"})["time_s"] + seconds
    deadline = time.monotonic() + timeout_s
    while ctrl.call({"cmd": "state"})["time_s"] < t_end:
        assert time.monotonic() < deadline, "sim time stalled"
        await asyncio.sleep(0.01)


def along_cross(d: tuple[float, float], heading: float) -> tuple[float, float]:
    c, s = math.cos(heading), math.sin(heading)
    return d[0] * c + d[1] * s, -d[0] * s + d[1] * c


async def takeoff_to(client: Client, alt_m: float | None) -> None:
    if alt_m is not None:
        await client.action.set_takeoff_altitude(alt_m)
    target = alt_m if alt_m is not None else await client.action.get_takeoff_altitude()
    await client.action.arm()
    await client.action.takeoff()
    await wait_for(client.telemetry.position, lambda p: p.relative_altitude_m > target - 0.4, 30.0, "takeoff alt")
    await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.HOLD, 10.0, "HOLD after takeoff")


def start_cli_sitl(mavlink_port: int, control_port: int, speed: float) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-c", CLI, "--speed", str(speed), "--port", str(mavlink_port), "--bind-port", "0",
         "--qgc-port", "0", "--control-port", str(control_port)],
        cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    line = read_line(proc, "SITL up", 20.0)
    assert f"udpin://0.0.0.0:{mavlink_port}" in line and f"127.0.0.1:{control_port}" in line, line
    return proc


def read_line(proc: subprocess.Popen[str], marker: str, timeout_s: float) -> str:
    assert proc.stdout is not None
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        ready, _, _ = select.select([proc.stdout], [], [], 0.1)
        if ready:
            line = proc.stdout.readline()
            if marker in line:
                return line
            if not line and proc.poll() is not None:
                break
    err = proc.stderr.read() if proc.poll() is not None and proc.stderr else ""
    raise AssertionError(f"no {marker!r} from subprocess (rc={proc.poll()}): {err}")


def stop_cli_sitl(proc: subprocess.Popen[str]) -> None:
    proc.send_signal(signal.SIGINT)  # what Ctrl-C does
    _, err = proc.communicate(timeout=10)
    assert proc.returncode == 0, err
    assert "Traceback" not in err, err


def test_full_flight_through_cli_sitl(free_port: Callable[[str], int]) -> None:
    """Arm, take off to 10 m, offboard body-velocity legs with a 90 deg yaw, land and disarm."""
    mav_port, ctl_port = free_port("udp"), free_port("tcp")
    proc = start_cli_sitl(mav_port, ctl_port, speed=3.0)
    try:
        asyncio.run(_full_flight(mav_port, ctl_port))
    finally:
        if proc.poll() is None:
            stop_cli_sitl(proc)


async def _full_flight(mav_port: int, ctl_port: int) -> None:
    client = await connect(mav_port)
    ctrl = ControlClient(ctl_port)
    try:
        await client.wait_healthy()
        health = await client.telemetry.health()
        assert health.is_home_position_ok and health.is_armable and health.is_local_position_ok
        assert await client.telemetry.landed_state() == LandedState.ON_GROUND
        await takeoff_to(client, 10.0)
        assert abs((await client.telemetry.position()).relative_altitude_m - 10.0) < 0.6
        assert await client.telemetry.in_air()

        off = client.offboard
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await off.start()
        await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.OFFBOARD, 5.0, "OFFBOARD")

        # Leg 1: 2 m/s forward for 5 s along the current heading.
        yaw0 = await client.yaw_rad()
        p0 = await client.local_ned()
        await off.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 0.0))
        await sim_sleep(ctrl, 5.0)
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await sim_sleep(ctrl, 2.0)
        p1 = await client.local_ned()
        along, cross = along_cross((p1[0] - p0[0], p1[1] - p0[1]), yaw0)
        assert abs(along - 10.0) < 2.5, (along, cross)
        assert abs(cross) < 1.5, (along, cross)
        assert abs(p1[2] - p0[2]) < 1.0, "altitude held in body-velocity offboard"

        # Yaw 90 deg right with a 30 deg/s yaw-rate setpoint for 3 s.
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 30.0))
        await sim_sleep(ctrl, 3.0)
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await sim_sleep(ctrl, 1.0)
        yaw1 = await client.yaw_rad()
        turned_deg = math.degrees(wrap_pi_half_open(yaw1 - yaw0))
        assert abs(turned_deg - 90.0) < 12.0, turned_deg

        # Leg 2: forward again, now along the new heading.
        p2 = await client.local_ned()
        await off.set_velocity_body(VelocityBodyYawspeed(2.0, 0.0, 0.0, 0.0))
        await sim_sleep(ctrl, 3.0)
        await off.set_velocity_body(VelocityBodyYawspeed(0.0, 0.0, 0.0, 0.0))
        await sim_sleep(ctrl, 2.0)
        p3 = await client.local_ned()
        d = (p3[0] - p2[0], p3[1] - p2[1])
        assert abs(math.degrees(wrap_pi_half_open(math.atan2(d[1], d[0]) - (yaw0 + math.pi / 2)))) < 15.0, d
        assert abs(math.hypot(*d) - 6.0) < 2.0, d

        await off.stop()
        await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.HOLD, 5.0, "HOLD after stop")

        await client.action.land()
        await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.LAND, 5.0, "LAND")
        await wait_for(client.telemetry.armed, lambda a: not a, 40.0, "auto-disarm after touchdown")
        await wait_for(client.telemetry.landed_state, lambda s: s == LandedState.ON_GROUND, 2.0, "ON_GROUND")
        assert abs((await client.telemetry.position()).relative_altitude_m) < 0.3
        st = ctrl.call({"cmd": "state"})
        assert st["landed"] and not st["armed"]
    finally:
        ctrl.close()
        client.mavsdk.destroy()


OFFBOARD_CLIENT = textwrap.dedent(
    """
    import asyncio, sys
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync, VelocityNedYaw
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    async def main(port):
        m = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
        await m.add_any_connection(f"udpin://0.0.0.0:{port}")
        s = await m.first_autopilot(timeout_s=15.0)
        tel, act, off = TelemetryAsync(s), ActionAsync(s), OffboardAsync(s)
        while not await tel.health_all_ok():
            await asyncio.sleep(0.05)
        await act.arm()
        await act.takeoff()
        while (await tel.position()).relative_altitude_m < 2.0:
            await asyncio.sleep(0.05)
        await off.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
        await off.start()
        print("OFFBOARD", flush=True)
        await asyncio.sleep(120)

    asyncio.run(main(int(sys.argv[1])))
    """
)


def test_offboard_loss_falls_back_to_hold(free_port: Callable[[str], int]) -> None:
    """The offboard client process dies: after COM_OF_LOSS_T the vehicle holds position."""
    mav_port = free_port("udp")
    with SitlThread(SitlConfig(speed=3.0, mavlink_port=mav_port, bind_port=0, qgc_port=None, control_port=0)) as sitl:
        client = subprocess.Popen([sys.executable, "-c", OFFBOARD_CLIENT, str(mav_port)], cwd=REPO,
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            read_line(client, "OFFBOARD", 40.0)
            with ControlClient(sitl.ports.control) as ctrl:
                assert ctrl.call({"cmd": "state"})["mode"] == "OFFBOARD"
                asyncio.run(sim_sleep(ctrl, 1.0))
                moving = ctrl.call({"cmd": "state"})
                assert moving["mode"] == "OFFBOARD" and moving["velocity_ned"][0] > 0.5, moving
                client.send_signal(signal.SIGKILL)
                client.wait(5)
                t_kill = ctrl.call({"cmd": "state"})["time_s"]
                deadline = time.monotonic() + 10.0
                while (st := ctrl.call({"cmd": "state"}))["mode"] == "OFFBOARD":
                    assert time.monotonic() < deadline, "never left OFFBOARD"
                    time.sleep(0.01)
                assert st["mode"] == "HOLD", st
                # COM_OF_LOSS_T is 1 s; allow for the last setpoint being up to one poll older.
                assert st["time_s"] - t_kill < 1.5, (t_kill, st["time_s"])
                asyncio.run(sim_sleep(ctrl, 2.0))  # brake
                a = ctrl.call({"cmd": "state"})
                asyncio.run(sim_sleep(ctrl, 3.0))
                b = ctrl.call({"cmd": "state"})
                assert b["mode"] == "HOLD" and b["armed"] and not b["landed"]
                drift = math.dist(a["position_ned"], b["position_ned"])
                assert drift < 0.3, (a["position_ned"], b["position_ned"])
                assert abs(b["relative_alt_m"] - 2.5) < 0.5
        finally:
            if client.poll() is None:
                client.kill()
                client.wait(5)


def test_pilot_takeover_offboard_denied_and_params(free_port: Callable[[str], int]) -> None:
    mav_port = free_port("udp")
    with SitlThread(SitlConfig(speed=3.0, mavlink_port=mav_port, bind_port=0, qgc_port=None, control_port=0)) as sitl:
        asyncio.run(_pilot_offboard_params(mav_port, sitl.ports.control))


async def _pilot_offboard_params(mav_port: int, ctl_port: int) -> None:
    client = await connect(mav_port)
    ctrl = ControlClient(ctl_port)
    try:
        await client.wait_healthy()

        # Params: float round trip, int round trip, and set_takeoff_altitude (MIS_TAKEOFF_ALT).
        await client.param.set_param_float("MPC_XY_CRUISE", 7.25)
        assert await client.param.get_param_float("MPC_XY_CRUISE") == pytest.approx(7.25)
        await client.param.set_param_int("COM_RC_IN_MODE", 4)
        assert await client.param.get_param_int("COM_RC_IN_MODE") == 4
        await client.action.set_takeoff_altitude(3.0)
        assert await client.action.get_takeoff_altitude() == pytest.approx(3.0)
        assert await client.param.get_param_float("MIS_TAKEOFF_ALT") == pytest.approx(3.0)

        # Offboard without any setpoint is refused and the mode does not change.
        with pytest.raises(OffboardError) as err:
            await client.offboard.start()
        # MAVSDK refuses before asking the vehicle (it has nothing to stream); the vehicle-side DENIED for
        # OFFBOARD without a live setpoint stream is covered in test_mavlink_endpoint.py.
        assert err.value.result == OffboardResult.NO_SETPOINT_SET
        assert await client.telemetry.flight_mode() != MavFlightMode.OFFBOARD

        await takeoff_to(client, None)
        assert abs((await client.telemetry.position()).relative_altitude_m - 3.0) < 0.5

        # Disarming in the air is denied by the vehicle and surfaces as ActionError.
        with pytest.raises(ActionError):
            await client.action.disarm()
        assert await client.telemetry.armed()

        # The RC pilot flips to POSCTL on the sim side: MAVSDK sees it as a mode change.
        reply = ctrl.call({"cmd": "pilot_mode", "mode": "POSCTL"})
        assert reply["ok"], reply
        await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.POSCTL, 3.0, "POSCTL")
        assert ctrl.call({"cmd": "state"})["mode"] == "POSCTL"
        # ...and MAVSDK can take it back, as a GCS can after a pilot switch.
        await client.action.hold()
        await wait_for(client.telemetry.flight_mode, lambda m: m == MavFlightMode.HOLD, 3.0, "HOLD")
    finally:
        ctrl.close()
        client.mavsdk.destroy()


def test_cli_rejects_busy_port_cleanly(free_port: Callable[[str], int]) -> None:
    """A port already taken is an error message and exit code 1, not a traceback."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen(1)
        port = busy.getsockname()[1]
        out = subprocess.run(
            [sys.executable, "-c", CLI, "--port", str(free_port("udp")), "--bind-port", "0", "--qgc-port", "0",
             "--control-port", str(port)],
            cwd=REPO, capture_output=True, text=True, timeout=30,
        )
    assert out.returncode == 1 and "error" in out.stderr and "Traceback" not in out.stderr, out.stderr


def test_scenario_start_pose_reaches_the_vehicle(tmp_path: Path, free_port: Callable[[str], int]) -> None:
    data = json.loads((REPO / "sim" / "scenarios" / "red_truck.json").read_text())
    data["start"] = {"north_m": 12.0, "east_m": -7.0, "yaw_deg": 90.0}
    path = tmp_path / "start.json"
    path.write_text(json.dumps(data))
    config = SitlConfig(scenario=path, mavlink_port=free_port("udp"), bind_port=0, qgc_port=None, control_port=0)
    with SitlThread(config) as sitl, ControlClient(sitl.ports.control) as ctrl:
        st = ctrl.call({"cmd": "state"})
    assert st["position_ned"][:2] == pytest.approx([12.0, -7.0], abs=0.05)
    assert st["yaw_deg"] == pytest.approx(90.0, abs=1.0)
