"""MavlinkEndpoint and ControlPort against a real SimVehicle, with pymavlink as the client (no threads)."""

from __future__ import annotations

import json
import math
import socket
import struct
import threading
import time
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from sim.control_port import ControlClient, ControlPort
from sim.mavlink_endpoint import MavlinkEndpoint
from sim.state import FlightMode
from sim.vehicle import SimVehicle

GCS_SYSID, GCS_COMPID = 255, 190
BODY_VEL_YAWRATE_MASK = 0b0000_0101_1100_0111  # what MAVSDK's set_velocity_body sends (1479)
NED_VEL_YAW_MASK = 0b0000_1001_1100_0111  # what MAVSDK's set_velocity_ned sends (2503)


class Harness:
    """A vehicle, its endpoint, and a pymavlink 'GCS' on a loopback UDP socket; time is stepped by hand."""

    def __init__(self) -> None:
        self.vehicle = SimVehicle(seed=1)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.setblocking(False)
        self.endpoint = MavlinkEndpoint(self.vehicle, target=self.sock.getsockname(), bind=("127.0.0.1", 0))
        self.dest = ("127.0.0.1", self.endpoint.local_port)
        self.mav = mavlink.MAVLink(None, srcSystem=GCS_SYSID, srcComponent=GCS_COMPID)
        self.parser = mavlink.MAVLink(None)
        self.parser.robust_parsing = True
        self.received: list[Any] = []

    def close(self) -> None:
        self.endpoint.close()
        self.sock.close()

    def send(self, msg: Any) -> None:
        self.sock.sendto(msg.pack(self.mav), self.dest)

    def send_raw(self, data: bytes) -> None:
        self.sock.sendto(data, self.dest)

    def _drain(self) -> list[Any]:
        out = []
        while True:
            try:
                data = self.sock.recv(65535)
            except BlockingIOError:
                break
            out.extend(m for m in self.parser.parse_buffer(data) or [] if m.get_type() != "BAD_DATA")
        self.received.extend(out)
        return out

    def pump(self, seconds: float = 0.0, poll_every_s: float = 0.02) -> list[Any]:
        """Poll once (after a moment for loopback delivery), then step `seconds` of sim time, polling."""
        t_end = self.vehicle.time_s + seconds - 1e-9
        n = max(1, round(poll_every_s / self.vehicle.dt))
        time.sleep(0.002)
        self.endpoint.poll(self.vehicle.time_s)
        while self.vehicle.time_s < t_end:
            self.vehicle.step(n)
            self.endpoint.poll(self.vehicle.time_s)
        time.sleep(0.002)
        return self._drain()

    def request(self, msg: Any, kind: str, timeout_s: float = 1.0) -> Any:
        """Send msg, keep polling (no sim time) until a message of `kind` comes back."""
        self.send(msg)
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            for m in self.pump():
                if m.get_type() == kind:
                    return m
        raise AssertionError(f"no {kind} in reply to {msg.get_type()}")

    def command(self, command: int, *params: float) -> int:
        p = list(params) + [0.0] * (7 - len(params))
        msg = self.mav.command_long_encode(1, 1, command, 0, *p)
        ack = self.request(msg, "COMMAND_ACK")
        assert ack.command == command
        assert (ack.target_system, ack.target_component) == (GCS_SYSID, GCS_COMPID)
        return ack.result

    def of(self, kind: str, msgs: list[Any] | None = None) -> list[Any]:
        return [m for m in (self.received if msgs is None else msgs) if m.get_type() == kind]

    def stream_body_velocity(self, vx: float, yaw_rate: float = 0.0) -> Any:
        return self.mav.set_position_target_local_ned_encode(
            0, 1, 1, mavlink.MAV_FRAME_BODY_NED, BODY_VEL_YAWRATE_MASK,
            0, 0, 0, vx, 0, 0, 0, 0, 0, 0, yaw_rate,
        )


@pytest.fixture
def h() -> Harness:
    harness = Harness()
    yield harness
    harness.close()


def _set_mode_params(mode: FlightMode) -> tuple[float, float, float]:
    main, sub = mode.value
    return float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(main), float(sub)


def test_heartbeat_and_streams_on_first_poll(h: Harness) -> None:
    msgs = h.pump(1.0)
    hb = h.of("HEARTBEAT", msgs)
    assert hb, "no heartbeat"
    m = hb[0]
    assert (m.get_srcSystem(), m.get_srcComponent()) == (1, 1)
    assert m.type == mavlink.MAV_TYPE_QUADROTOR and m.autopilot == mavlink.MAV_AUTOPILOT_PX4
    assert m.base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    assert not m.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert m.custom_mode == h.vehicle.mode.custom_mode
    assert m.system_status == mavlink.MAV_STATE_STANDBY
    assert msgs[0].get_msgbuf()[0] == 0xFD, "must be MAVLink 2"
    for kind in ("SYS_STATUS", "EXTENDED_SYS_STATE", "ATTITUDE", "ATTITUDE_QUATERNION", "GLOBAL_POSITION_INT",
                 "LOCAL_POSITION_NED", "HOME_POSITION", "BATTERY_STATUS", "GPS_RAW_INT"):
        assert h.of(kind, msgs), f"no {kind}"
    # ~50 Hz attitude quaternion, ~30 Hz positions over one sim second.
    assert 40 <= len(h.of("ATTITUDE_QUATERNION", msgs)) <= 55
    assert 25 <= len(h.of("LOCAL_POSITION_NED", msgs)) <= 35
    sys_status = h.of("SYS_STATUS", msgs)[-1]
    need = (mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
            | mavlink.MAV_SYS_STATUS_SENSOR_GPS | mavlink.MAV_SYS_STATUS_PREARM_CHECK)
    for field in ("onboard_control_sensors_present", "onboard_control_sensors_enabled",
                  "onboard_control_sensors_health"):
        assert getattr(sys_status, field) & need == need, field
    assert h.of("EXTENDED_SYS_STATE", msgs)[-1].landed_state == mavlink.MAV_LANDED_STATE_ON_GROUND
    gps = h.of("GPS_RAW_INT", msgs)[-1]
    assert gps.fix_type == mavlink.GPS_FIX_TYPE_3D_FIX and gps.satellites_visible >= 6
    home = h.of("HOME_POSITION", msgs)[-1]
    assert home.latitude == round(h.vehicle.home.lat_deg * 1e7)
    gpi = h.of("GLOBAL_POSITION_INT", msgs)[-1]
    assert abs(gpi.lat - home.latitude) < 50 and abs(gpi.relative_alt) < 200


def test_arm_sets_armed_flag_with_immediate_heartbeat_and_statustext(h: Harness) -> None:
    h.pump()
    h.received.clear()
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    h.pump()  # same sim instant: no stream is due, so this heartbeat is the change-triggered one
    hb = h.of("HEARTBEAT")
    assert hb and hb[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert hb[-1].system_status == mavlink.MAV_STATE_ACTIVE
    texts = [m.text for m in h.of("STATUSTEXT")]
    assert any("Armed" in t for t in texts), texts
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mavlink.MAV_RESULT_ACCEPTED
    h.pump()
    assert not h.of("HEARTBEAT")[-1].base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED


def test_custom_mode_encoding_via_do_set_mode(h: Harness) -> None:
    h.pump()
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, *_set_mode_params(FlightMode.POSCTL)) == 0
    h.pump()
    hb = h.of("HEARTBEAT")[-1]
    assert hb.custom_mode == 3 << 16 == FlightMode.POSCTL.custom_mode
    assert FlightMode.from_custom_mode(hb.custom_mode) == FlightMode.POSCTL
    # The same through COMMAND_INT, as newer GCSs send it.
    msg = h.mav.command_int_encode(1, 1, 0, mavlink.MAV_CMD_DO_SET_MODE, 0, 0,
                                   *_set_mode_params(FlightMode.HOLD), 0, 0, 0, 0)
    assert h.request(msg, "COMMAND_ACK").result == mavlink.MAV_RESULT_ACCEPTED
    h.pump()
    hb = h.of("HEARTBEAT")[-1]
    assert hb.custom_mode == (4 << 16) | (3 << 24) and FlightMode.from_custom_mode(hb.custom_mode) == FlightMode.HOLD
    # Unknown main mode, and a DO_SET_MODE without the custom flag.
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, 1.0, 42.0, 0.0) == mavlink.MAV_RESULT_UNSUPPORTED
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, 0.0, 3.0, 0.0) == mavlink.MAV_RESULT_UNSUPPORTED


def test_command_ack_results(h: Harness) -> None:
    h.pump()
    assert h.command(31999) == mavlink.MAV_RESULT_UNSUPPORTED
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == mavlink.MAV_RESULT_DENIED  # disarmed
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, *_set_mode_params(FlightMode.OFFBOARD)) == mavlink.MAV_RESULT_DENIED
    assert h.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 9999.0) == mavlink.MAV_RESULT_UNSUPPORTED
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == mavlink.MAV_RESULT_ACCEPTED
    h.pump(3.0)
    assert not h.vehicle.landed
    assert h.of("EXTENDED_SYS_STATE")[-1].landed_state in (mavlink.MAV_LANDED_STATE_TAKEOFF,
                                                           mavlink.MAV_LANDED_STATE_IN_AIR)
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0.0) == mavlink.MAV_RESULT_DENIED  # in air
    assert h.vehicle.armed


def test_takeoff_uses_mis_takeoff_alt_and_offboard_needs_setpoints(h: Harness) -> None:
    h.pump()
    reply = h.request(h.mav.param_set_encode(1, 1, b"MIS_TAKEOFF_ALT", 4.0, mavlink.MAV_PARAM_TYPE_REAL32),
                      "PARAM_VALUE")
    assert reply.param_id == "MIS_TAKEOFF_ALT" and reply.param_value == 4.0
    assert reply.param_type == mavlink.MAV_PARAM_TYPE_REAL32
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == 0
    assert h.command(mavlink.MAV_CMD_NAV_TAKEOFF, *[math.nan] * 7) == 0
    h.pump(6.0)
    assert h.vehicle.mode == FlightMode.HOLD
    assert abs(h.vehicle.state().relative_alt_m - 4.0) < 0.4
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, *_set_mode_params(FlightMode.OFFBOARD)) == mavlink.MAV_RESULT_DENIED
    # Stream body-frame forward velocity like MAVSDK (20 Hz), then OFFBOARD is accepted.
    y0 = h.vehicle.state().yaw_rad
    p0 = h.vehicle.state().position_ned.copy()
    for _ in range(5):
        h.send(h.stream_body_velocity(2.0))
        h.pump(0.05)
    assert h.command(mavlink.MAV_CMD_DO_SET_MODE, *_set_mode_params(FlightMode.OFFBOARD)) == 0
    for _ in range(60):  # 3 s
        h.send(h.stream_body_velocity(2.0))
        h.pump(0.05)
    assert h.vehicle.mode == FlightMode.OFFBOARD
    d = h.vehicle.state().position_ned - p0
    along = d[0] * math.cos(y0) + d[1] * math.sin(y0)
    assert along > 3.0, d
    # The stream stops: after COM_OF_LOSS_T the vehicle falls back to HOLD.
    h.pump(2.0)
    assert h.vehicle.mode == FlightMode.HOLD
    assert FlightMode.from_custom_mode(h.of("HEARTBEAT")[-1].custom_mode) == FlightMode.HOLD


class RecordingVehicle(SimVehicle):
    def __init__(self) -> None:
        super().__init__(seed=2)
        self.calls: list[tuple[str, tuple[Any, ...]]] = []

    def set_velocity_ned(self, *args: Any) -> None:
        self.calls.append(("ned", args))
        super().set_velocity_ned(*args)

    def set_velocity_body(self, *args: Any) -> None:
        self.calls.append(("body", args))
        super().set_velocity_body(*args)


def test_set_position_target_type_mask_decoding(h: Harness) -> None:
    h.endpoint.vehicle = v = RecordingVehicle()
    enc = h.mav.set_position_target_local_ned_encode
    h.send(enc(0, 1, 1, mavlink.MAV_FRAME_BODY_NED, BODY_VEL_YAWRATE_MASK, 0, 0, 0, 1.5, -0.5, 0.2, 0, 0, 0, 0,
               math.radians(30)))
    h.send(enc(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, NED_VEL_YAW_MASK, 0, 0, 0, 1.0, 2.0, -0.5, 0, 0, 0,
               math.radians(90), 0))
    h.send(enc(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, NED_VEL_YAW_MASK | (1 << 10), 0, 0, 0, 1.0, 0, 0, 0, 0, 0,
               0, 0))
    # Position-only setpoint and a setpoint for another system: ignored.
    h.send(enc(0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b0000_1101_1111_1000, 5, 5, -5, 0, 0, 0, 0, 0, 0, 0, 0))
    h.send(enc(0, 7, 1, mavlink.MAV_FRAME_LOCAL_NED, NED_VEL_YAW_MASK, 0, 0, 0, 9, 9, 9, 0, 0, 0, 0, 0))
    h.pump()
    assert [c[0] for c in v.calls] == ["body", "ned", "ned"]
    body = v.calls[0][1]
    assert body[:3] == pytest.approx((1.5, -0.5, 0.2), abs=1e-6) and body[3] == pytest.approx(30.0, abs=1e-4)
    ned = v.calls[1][1]
    assert ned[:3] == pytest.approx((1.0, 2.0, -0.5), abs=1e-6) and ned[3] == pytest.approx(90.0, abs=1e-4)
    assert v.calls[2][1][3] is None


def test_request_message_autopilot_version_home_and_intervals(h: Harness) -> None:
    h.pump()
    h.send(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                     mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION, 0, 0, 0, 0, 0, 0))
    av = h.request(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0,
                                             1, 0, 0, 0, 0, 0, 0), "AUTOPILOT_VERSION")
    for cap in ("MAVLINK2", "MISSION_INT", "PARAM_FLOAT", "SET_POSITION_TARGET_LOCAL_NED", "COMMAND_INT"):
        assert av.capabilities & getattr(mavlink, f"MAV_PROTOCOL_CAPABILITY_{cap}"), cap
    assert h.of("COMMAND_ACK")[0].result == mavlink.MAV_RESULT_ACCEPTED
    home = h.request(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0,
                                               mavlink.MAVLINK_MSG_ID_HOME_POSITION, 0, 0, 0, 0, 0, 0),
                     "HOME_POSITION")
    assert home.altitude == round(h.vehicle.home.alt_m * 1000)
    # SET_MESSAGE_INTERVAL: ATTITUDE to 10 Hz, LOCAL_POSITION_NED off.
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_ATTITUDE, 100_000) == 0
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, -1) == 0
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 9999, 100_000) == mavlink.MAV_RESULT_UNSUPPORTED
    msgs = h.pump(2.0)
    assert 18 <= len(h.of("ATTITUDE", msgs)) <= 22
    assert not h.of("LOCAL_POSITION_NED", msgs)
    assert h.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, 0) == 0
    assert h.of("LOCAL_POSITION_NED", h.pump(1.0))


def test_param_protocol(h: Harness) -> None:
    h.pump()
    h.send(h.mav.param_request_list_encode(1, 1))
    values = h.of("PARAM_VALUE", h.pump())
    names = {m.param_id for m in values}
    assert "MIS_TAKEOFF_ALT" in names and "COM_OF_LOSS_T" in names
    assert len(values) == values[0].param_count == len(h.vehicle.params)
    assert sorted(m.param_index for m in values) == list(range(len(values)))
    by_name = h.request(h.mav.param_request_read_encode(1, 1, b"MPC_XY_CRUISE", -1), "PARAM_VALUE")
    assert by_name.param_value == pytest.approx(h.vehicle.params["MPC_XY_CRUISE"])
    by_index = h.request(h.mav.param_request_read_encode(1, 1, b"", by_name.param_index), "PARAM_VALUE")
    assert by_index.param_id == "MPC_XY_CRUISE"
    # INT32 the PX4 way: the integer's bytes travel in the float field.
    wire = struct.unpack("<f", struct.pack("<i", 4))[0]
    reply = h.request(h.mav.param_set_encode(1, 1, b"COM_RC_IN_MODE", wire, mavlink.MAV_PARAM_TYPE_INT32),
                      "PARAM_VALUE")
    assert reply.param_type == mavlink.MAV_PARAM_TYPE_INT32
    assert struct.unpack("<i", struct.pack("<f", reply.param_value))[0] == 4
    assert h.vehicle.get_param("COM_RC_IN_MODE") == 4.0


def test_timesync_ping_and_mission_list(h: Harness) -> None:
    h.pump(0.5)
    ts = h.request(h.mav.timesync_encode(0, 123456789), "TIMESYNC")
    assert ts.ts1 == 123456789 and ts.tc1 > 0
    ping = h.request(h.mav.ping_encode(42, 7, 0, 0), "PING")
    assert (ping.seq, ping.target_system, ping.target_component) == (7, GCS_SYSID, GCS_COMPID)
    count = h.request(h.mav.mission_request_list_encode(1, 1, 0), "MISSION_COUNT")
    assert count.count == 0 and count.target_system == GCS_SYSID


def test_malformed_packets_do_not_crash(h: Harness) -> None:
    h.pump()
    good = h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0).pack(h.mav)
    h.send_raw(b"")
    h.send_raw(b"\xfd")
    h.send_raw(b"\xfd\xff" + bytes(range(256)) * 4)
    h.send_raw(good[:-3])  # truncated
    h.send_raw(good[:-2] + b"\x00\x00")  # bad CRC
    h.send_raw(b"\xfe\x09garbage-mavlink1-ish")
    h.send_raw(bytes(300))
    # Valid framing but nonsense values: NaN params, huge indices, absurd intervals.
    h.send(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, math.nan, math.inf, 0, 0, 0, 0, 0))
    h.send(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, math.nan, math.nan, math.nan, 0, 0, 0, 0))
    h.send(h.mav.command_long_encode(1, 1, mavlink.MAV_CMD_REQUEST_MESSAGE, 0, -5e20, 0, 0, 0, 0, 0, 0))
    h.send(h.mav.param_request_read_encode(1, 1, b"", 30000))
    h.send(h.mav.param_set_encode(1, 1, b"X", math.nan, mavlink.MAV_PARAM_TYPE_REAL32))
    h.send(h.mav.set_position_target_local_ned_encode(0, 1, 1, 1, NED_VEL_YAW_MASK, 0, 0, 0, math.nan, 0, 0, 0, 0,
                                                      0, 0, 0))
    h.pump(0.2)
    assert h.endpoint.bad_count > 0
    assert h.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0) == mavlink.MAV_RESULT_ACCEPTED
    assert h.vehicle.armed


def test_replies_to_a_second_gcs_that_talks_to_us(h: Harness) -> None:
    """QGC on another port joins just by sending a heartbeat, and commands are acked to it."""
    qgc = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    qgc.bind(("127.0.0.1", 0))
    qgc.settimeout(1.0)
    try:
        mav = mavlink.MAVLink(None, srcSystem=254, srcComponent=190)
        qgc.sendto(mav.heartbeat_encode(mavlink.MAV_TYPE_GCS, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, 0).pack(mav),
                   h.dest)
        qgc.sendto(mav.command_long_encode(1, 1, 31999, 0, 0, 0, 0, 0, 0, 0, 0).pack(mav), h.dest)
        h.pump(0.1)
        parser = mavlink.MAVLink(None)
        kinds: dict[str, Any] = {}
        deadline = time.monotonic() + 1.0
        while ("HEARTBEAT" not in kinds or "COMMAND_ACK" not in kinds) and time.monotonic() < deadline:
            for m in parser.parse_buffer(qgc.recv(65535)) or []:
                kinds[m.get_type()] = m
            h.pump(0.1)
        assert kinds["COMMAND_ACK"].target_system == 254
        assert kinds["COMMAND_ACK"].result == mavlink.MAV_RESULT_UNSUPPORTED
        assert h.of("HEARTBEAT"), "the original target keeps its stream"
    finally:
        qgc.close()


# ---------------------------------------------------------------- control port


class ControlHarness:
    def __init__(self) -> None:
        self.vehicle = SimVehicle(seed=3)
        self.port = ControlPort(self.vehicle, port=0)

    def call(self, client: ControlClient, req: dict[str, Any]) -> dict[str, Any]:
        # The client blocks, so it runs on a helper thread while this one serves the port.
        out: dict[str, Any] = {}
        t = threading.Thread(target=lambda: out.update(client.call(req)))
        t.start()
        while t.is_alive():
            self.port.poll()
            t.join(0.001)
        return out


def test_control_port_commands_and_bad_input() -> None:
    ch = ControlHarness()
    try:
        with ControlClient(ch.port.port) as c:
            assert ch.call(c, {"cmd": "ping"})["ok"] is True
            st = ch.call(c, {"cmd": "state"})
            assert st["ok"] and st["mode"] == ch.vehicle.mode.name and st["armed"] is False
            assert len(st["position_ned"]) == 3 and "yaw_deg" in st and "time_s" in st
            bad = ch.call(c, {"cmd": "pilot_mode", "mode": "WARP"})
            assert bad["ok"] is False and "error" in bad
            assert ch.call(c, {"cmd": "nope"})["ok"] is False
            count0 = ch.vehicle.mode_change_count
            r = ch.call(c, {"cmd": "pilot_mode", "mode": "posctl"})
            assert r["ok"] is True and ch.vehicle.mode == FlightMode.POSCTL
            assert ch.vehicle.mode_change_count > count0
        # Raw socket: garbage, a non-object, and several requests in one segment.
        raw = socket.create_connection(("127.0.0.1", ch.port.port), timeout=2.0)
        raw.sendall(b"{not json\n[1,2]\n\xff\xfe\n{\"cmd\": \"ping\"}\n")
        buf = b""
        deadline = time.monotonic() + 2.0
        while buf.count(b"\n") < 4 and time.monotonic() < deadline:
            ch.port.poll()
            try:
                raw.settimeout(0.01)
                buf += raw.recv(65536)
            except TimeoutError:
                pass
        replies = [json.loads(line) for line in buf.splitlines()]
        assert [r["ok"] for r in replies] == [False, False, False, True]
        assert all("error" in r for r in replies[:3])
        raw.close()
        ch.port.poll()
        with ControlClient(ch.port.port) as c:  # still serving
            assert ch.call(c, {"cmd": "ping"})["ok"]
    finally:
        ch.port.close()
