"""MAVLink 2 over UDP, speaking for a `SimVehicle` the way PX4 SITL does.

PX4 SITL binds a local UDP port (18570 for instance 0) and sends to 127.0.0.1:14540, where a MAVSDK
client listens with ``udpin://0.0.0.0:14540``. Like PX4 we also answer whoever sends us packets, so a
second ground station (QGC on 14550) can join. Everything is driven by `MavlinkEndpoint.poll`, called
from the single sim thread that owns the vehicle; nothing here blocks or spawns threads.

Link faults (sim/faults.py) act here, on whole datagrams in both directions: while the vehicle's
fault schedule says the link is down nothing gets through; latency holds datagrams back for that
many sim seconds; loss drops each one with that probability (a seeded RNG, so lockstep runs repeat).
"""

from __future__ import annotations

import heapq
import itertools
import logging
import math
import random
import socket
import struct
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import pymap3d
from pymavlink.dialects.v20 import common as mavlink

from sim.faults import LinkState
from sim.state import CommandResult, FlightMode, VehicleState

log = logging.getLogger(__name__)

Address = tuple[str, int]

SYSID = 1
COMPID = 1  # MAV_COMP_ID_AUTOPILOT1

# PX4 v1.15.0 release, encoded like PX4: major << 24 | minor << 16 | patch << 8 | FIRMWARE_VERSION_TYPE_OFFICIAL.
FLIGHT_SW_VERSION = (1 << 24) | (15 << 16) | (0 << 8) | 255

# What PX4 advertises in AUTOPILOT_VERSION, minus FTP, TERRAIN and FLIGHT_TERMINATION, not simulated
# (MAVSDK would otherwise try to fetch component metadata over FTP).
CAPABILITIES = (
    mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_ATTITUDE_TARGET
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
    | mavlink.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_GLOBAL_INT
    | mavlink.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_FENCE
    | mavlink.MAV_PROTOCOL_CAPABILITY_MISSION_RALLY
)

# Sensors PX4 SITL reports present, enabled and healthy. MAVSDK derives telemetry.health() from these:
# gyro/accel/mag calibration, GPS -> global and local position ok, PREARM_CHECK -> is_armable.
SENSORS = (
    mavlink.MAV_SYS_STATUS_SENSOR_3D_GYRO
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_ACCEL
    | mavlink.MAV_SYS_STATUS_SENSOR_3D_MAG
    | mavlink.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
    | mavlink.MAV_SYS_STATUS_SENSOR_GPS
    | mavlink.MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
    | mavlink.MAV_SYS_STATUS_SENSOR_YAW_POSITION
    | mavlink.MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
    | mavlink.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
    | mavlink.MAV_SYS_STATUS_AHRS
    | mavlink.MAV_SYS_STATUS_SENSOR_BATTERY
    | mavlink.MAV_SYS_STATUS_PREARM_CHECK
)

# PX4 parameters that are INT32 on the wire; everything else is REAL32. The vehicle stores floats.
INT_PARAMS = frozenset(
    {
        "COM_RC_IN_MODE",
        "NAV_DLL_ACT",
        "NAV_RCL_ACT",
        "COM_OBL_RC_ACT",
        "COM_ARM_WO_GPS",
        "COM_RCL_EXCEPT",
        "MAV_SYS_ID",
        "MAV_COMP_ID",
        "MAV_TYPE",
        "SYS_AUTOSTART",
        "SYS_HITL",
        "GF_ACTION",
        "RTL_TYPE",
    }
)

FORCE_DISARM_MAGIC = 21196.0

# POSITION_TARGET_TYPEMASK bits.
_POS_IGNORE = 0b111
_VEL_IGNORE = 0b111 << 3
_ACC_IGNORE = 0b111 << 6
_YAW_IGNORE = 1 << 10
_YAW_RATE_IGNORE = 1 << 11
_BODY_FRAMES = (mavlink.MAV_FRAME_BODY_NED, mavlink.MAV_FRAME_BODY_OFFSET_NED, mavlink.MAV_FRAME_BODY_FRD)
_LOCAL_FRAMES = (mavlink.MAV_FRAME_LOCAL_NED,)

# Default stream rates in Hz of sim time, close to PX4's "onboard"/"normal" MAVLink modes.
DEFAULT_RATES_HZ: dict[int, float] = {
    mavlink.MAVLINK_MSG_ID_HEARTBEAT: 1.0,
    mavlink.MAVLINK_MSG_ID_SYS_STATUS: 5.0,
    mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 5.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE: 20.0,
    mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: 50.0,
    mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 30.0,
    mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 30.0,
    mavlink.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: 1.0,
    mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: 5.0,
    mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: 1.0,
    mavlink.MAVLINK_MSG_ID_VFR_HUD: 4.0,
    mavlink.MAVLINK_MSG_ID_ALTITUDE: 10.0,
}

PEER_TIMEOUT_S = 10.0  # wall seconds after which a peer that went quiet stops getting our stream
MAX_PEERS = 8
MAX_DATAGRAMS_PER_POLL = 256
LINK_OK = LinkState(down=False, latency_s=0.0, loss=0.0)


@dataclass
class _Peer:
    last_rx_wall: float
    parser: mavlink.MAVLink


def _mode_flags(mode: FlightMode, armed: bool) -> int:
    """HEARTBEAT base_mode the way PX4's commander builds it."""
    flags = mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if armed:
        flags |= mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    if mode in (FlightMode.MANUAL, FlightMode.ALTCTL, FlightMode.POSCTL):
        flags |= mavlink.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
        if mode == FlightMode.POSCTL:
            flags |= mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
    else:
        flags |= (
            mavlink.MAV_MODE_FLAG_AUTO_ENABLED
            | mavlink.MAV_MODE_FLAG_STABILIZE_ENABLED
            | mavlink.MAV_MODE_FLAG_GUIDED_ENABLED
        )
    return flags


def _landed_state(state: VehicleState) -> int:
    if state.armed and state.mode == FlightMode.TAKEOFF:
        return mavlink.MAV_LANDED_STATE_TAKEOFF
    if state.landed:
        return mavlink.MAV_LANDED_STATE_ON_GROUND
    if state.mode == FlightMode.LAND:
        return mavlink.MAV_LANDED_STATE_LANDING
    return mavlink.MAV_LANDED_STATE_IN_AIR


def _float_bits_to_int(value: float) -> int:
    """PX4's bytewise param encoding: the int32 travels in the float's four bytes."""
    return struct.unpack("<i", struct.pack("<f", value))[0]


def _int_to_float_bits(value: int) -> float:
    return struct.unpack("<f", struct.pack("<i", int(value)))[0]


def _clamp_int(value: float, lo: int, hi: int) -> int:
    if not math.isfinite(value):
        return 0
    return max(lo, min(hi, int(round(value))))


class MavlinkEndpoint:
    """The vehicle's MAVLink face: telemetry streams out, commands/params/setpoints in."""

    def __init__(
        self,
        vehicle: Any,
        target: Address | None = ("127.0.0.1", 14540),
        bind: Address = ("127.0.0.1", 0),
        extra_targets: tuple[Address, ...] = (),
        fault_seed: int = 0,
    ) -> None:
        """`fault_seed` seeds the packet-loss RNG of link faults."""
        self.vehicle = vehicle
        self._targets: list[Address] = [t for t in (target, *extra_targets) if t is not None]
        self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._sock.bind(bind)
        self._sock.setblocking(False)
        self._mav = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
        self._peers: dict[Address, _Peer] = {}
        self._intervals: dict[int, float] = {mid: 1.0 / hz for mid, hz in DEFAULT_RATES_HZ.items()}
        self._next_due: dict[int, float] = {}
        self._producers: dict[int, Callable[[VehicleState, float], Any]] = {
            mavlink.MAVLINK_MSG_ID_HEARTBEAT: self._heartbeat,
            mavlink.MAVLINK_MSG_ID_SYS_STATUS: self._sys_status,
            mavlink.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: self._extended_sys_state,
            mavlink.MAVLINK_MSG_ID_ATTITUDE: self._attitude,
            mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION: self._attitude_quaternion,
            mavlink.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: self._global_position_int,
            mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED: self._local_position_ned,
            mavlink.MAVLINK_MSG_ID_HOME_POSITION: self._home_position,
            mavlink.MAVLINK_MSG_ID_BATTERY_STATUS: self._battery_status,
            mavlink.MAVLINK_MSG_ID_GPS_RAW_INT: self._gps_raw_int,
            mavlink.MAVLINK_MSG_ID_SYSTEM_TIME: self._system_time,
            mavlink.MAVLINK_MSG_ID_VFR_HUD: self._vfr_hud,
            mavlink.MAVLINK_MSG_ID_ALTITUDE: self._altitude,
            mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION: self._autopilot_version,
        }
        self._param_types: dict[str, int] = {}
        self._last_mode_count = -1
        self._last_landed_state = -1
        self._statustext_id = 0
        self._now_s = 0.0
        self._state: VehicleState | None = None
        self.rx_count = 0  # messages decoded, for diagnostics
        self.bad_count = 0  # undecodable bytes or messages that raised while handled
        self.link_dropped = 0  # datagrams (either way) a link fault threw away
        self._link = LINK_OK
        self._loss_rng = random.Random(fault_seed)
        # Datagrams held back by link latency: (due sim time, sequence, bytes, address) heaps.
        self._delayed_in: list[tuple[float, int, bytes, Address]] = []
        self._delayed_out: list[tuple[float, int, bytes, Address]] = []
        self._delay_seq = itertools.count()

    # ------------------------------------------------------------------ public

    @property
    def local_port(self) -> int:
        return self._sock.getsockname()[1]

    def close(self) -> None:
        self._sock.close()

    def poll(self, now_s: float) -> None:
        """Handle every pending datagram, then send whatever is due at sim time `now_s`."""
        self._now_s = now_s
        self._state = None
        faults = getattr(self.vehicle, "faults", None)
        self._link = faults.link_state(now_s) if faults is not None else LINK_OK
        self._receive_all()
        self._deliver_delayed_in()
        self._expire_peers()
        for text in self.vehicle.drain_status_texts():
            self._send_statustext(text.severity, text.text)
        if self.vehicle.mode_change_count != self._last_mode_count:
            # PX4 sends a heartbeat right away on a mode or arming change, so GCSs see it at once.
            self._last_mode_count = self.vehicle.mode_change_count
            self._send(self._heartbeat(self._get_state(), now_s))
            self._next_due[mavlink.MAVLINK_MSG_ID_HEARTBEAT] = now_s + self._intervals.get(
                mavlink.MAVLINK_MSG_ID_HEARTBEAT, 1.0
            )
        landed = _landed_state(self._get_state())
        if landed != self._last_landed_state:
            # Likewise for the landed state, so "disarmed" is never seen together with a stale "landing".
            self._last_landed_state = landed
            self._send(self._extended_sys_state(self._get_state(), now_s))
        for msg_id, interval in self._intervals.items():
            due = self._next_due.get(msg_id, now_s)
            if due > now_s:
                continue
            # Keep the phase but never burst to catch up after a stall.
            self._next_due[msg_id] = due + interval if due + interval > now_s else now_s + interval
            self._send(self._producers[msg_id](self._get_state(), now_s))
        self._flush_delayed_out()

    # ------------------------------------------------------------------ I/O

    def _get_state(self) -> VehicleState:
        if self._state is None:
            self._state = self.vehicle.state()
        return self._state

    def _destinations(self) -> list[Address]:
        dests = list(self._targets)
        dests.extend(a for a in self._peers if a not in dests)
        return dests

    def _send(self, msg: Any, only_to: Address | None = None) -> None:
        try:
            buf = msg.pack(self._mav)
        except Exception:  # a bug in a producer must not take the sim down
            log.exception("could not pack %s", type(msg).__name__)
            return
        for dest in (only_to,) if only_to is not None else self._destinations():
            if self._link_drops():
                continue
            if self._link.latency_s > 0:
                due = self._now_s + self._link.latency_s
                heapq.heappush(self._delayed_out, (due, next(self._delay_seq), buf, dest))
                continue
            self._sendto(buf, dest)

    def _sendto(self, buf: bytes, dest: Address) -> None:
        try:
            self._sock.sendto(buf, dest)
        except OSError:
            # ICMP port unreachable, buffer full, ...: UDP is lossy anyway.
            pass

    def _link_drops(self) -> bool:
        """Whether a link fault eats the datagram at hand (counted in link_dropped)."""
        link = self._link
        if link.down or (link.loss > 0 and self._loss_rng.random() < link.loss):
            self.link_dropped += 1
            return True
        return False

    def _flush_delayed_out(self) -> None:
        while self._delayed_out and self._delayed_out[0][0] <= self._now_s:
            _, _, buf, dest = heapq.heappop(self._delayed_out)
            if self._link.down:  # the link went down while it was in flight
                self.link_dropped += 1
                continue
            self._sendto(buf, dest)

    def _deliver_delayed_in(self) -> None:
        while self._delayed_in and self._delayed_in[0][0] <= self._now_s:
            _, _, data, addr = heapq.heappop(self._delayed_in)
            if self._link.down:
                self.link_dropped += 1
                continue
            self._datagram(data, addr)

    def _receive_all(self) -> None:
        for _ in range(MAX_DATAGRAMS_PER_POLL):
            try:
                data, addr = self._sock.recvfrom(65535)
            except (BlockingIOError, InterruptedError):
                return
            except ConnectionRefusedError:
                continue  # a peer went away; Linux reports it on the next recv
            except OSError:
                return
            # Read even while the link is down: a lost packet must not turn up once it is back.
            if self._link_drops():
                continue
            if self._link.latency_s > 0:
                due = self._now_s + self._link.latency_s
                heapq.heappush(self._delayed_in, (due, next(self._delay_seq), data, addr))
                continue
            self._datagram(data, addr)

    def _datagram(self, data: bytes, addr: Address) -> None:
        """One datagram that made it across the link: record the peer, decode and handle it."""
        peer = self._peers.get(addr)
        if peer is None:
            if len(self._peers) >= MAX_PEERS:
                oldest = min(self._peers, key=lambda a: self._peers[a].last_rx_wall)
                del self._peers[oldest]
            parser = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
            parser.robust_parsing = True
            peer = self._peers[addr] = _Peer(time.monotonic(), parser)
        peer.last_rx_wall = time.monotonic()
        try:
            msgs = peer.parser.parse_buffer(data) or []
        except Exception:
            self.bad_count += 1
            peer.parser = mavlink.MAVLink(None, srcSystem=SYSID, srcComponent=COMPID)
            peer.parser.robust_parsing = True
            return
        for msg in msgs:
            if msg.get_type() == "BAD_DATA":
                self.bad_count += 1
                continue
            self.rx_count += 1
            try:
                self._handle(msg, addr)
            except Exception:
                self.bad_count += 1
                log.exception("error handling %s from %s", msg.get_type(), addr)

    def _expire_peers(self) -> None:
        cutoff = time.monotonic() - PEER_TIMEOUT_S
        for addr in [a for a, p in self._peers.items() if p.last_rx_wall < cutoff]:
            del self._peers[addr]

    # ------------------------------------------------------------------ incoming

    def _handle(self, msg: Any, addr: Address) -> None:
        kind = msg.get_type()
        if kind == "COMMAND_LONG":
            if self._for_us(msg.target_system, msg.target_component):
                params = [msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7]
                self._command(msg, msg.command, params, addr)
        elif kind == "COMMAND_INT":
            if self._for_us(msg.target_system, msg.target_component):
                params = [msg.param1, msg.param2, msg.param3, msg.param4, float(msg.x), float(msg.y), msg.z]
                self._command(msg, msg.command, params, addr)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if msg.target_system in (0, SYSID):
                self._position_target_local_ned(msg)
        elif kind == "PARAM_REQUEST_LIST":
            if self._for_us(msg.target_system, msg.target_component):
                self._param_list(addr)
        elif kind == "PARAM_REQUEST_READ":
            if self._for_us(msg.target_system, msg.target_component):
                self._param_read(msg, addr)
        elif kind == "PARAM_SET":
            if self._for_us(msg.target_system, msg.target_component):
                self._param_set(msg, addr)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:  # a request; PX4 answers with its own clock in tc1 and echoes ts1
                self._send(self._mav.timesync_encode(int(self._now_s * 1e9), msg.ts1), only_to=addr)
        elif kind == "PING":
            if msg.target_system == 0:  # a request, not somebody's reply
                reply = self._mav.ping_encode(msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent())
                self._send(reply, only_to=addr)
        elif kind == "MISSION_REQUEST_LIST":
            if self._for_us(msg.target_system, msg.target_component):
                reply = self._mav.mission_count_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), 0, getattr(msg, "mission_type", 0)
                )
                self._send(reply, only_to=addr)
        elif kind in ("MISSION_CLEAR_ALL", "MISSION_COUNT"):
            if self._for_us(msg.target_system, msg.target_component):
                # Missions are not simulated: an empty upload or a clear succeeds, anything else is refused.
                empty = kind == "MISSION_CLEAR_ALL" or msg.count == 0
                result = mavlink.MAV_MISSION_ACCEPTED if empty else mavlink.MAV_MISSION_UNSUPPORTED
                reply = self._mav.mission_ack_encode(
                    msg.get_srcSystem(), msg.get_srcComponent(), result, getattr(msg, "mission_type", 0)
                )
                self._send(reply, only_to=addr)
        # HEARTBEAT, SYSTEM_TIME, MANUAL_CONTROL and the rest: the peer is recorded, nothing else to do.

    @staticmethod
    def _for_us(target_system: int, target_component: int) -> bool:
        return target_system in (0, SYSID) and target_component in (0, COMPID)

    def _ack(self, msg: Any, command: int, result: int, addr: Address) -> None:
        ack = self._mav.command_ack_encode(
            command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
        )
        self._send(ack, only_to=addr)

    def _command(self, msg: Any, command: int, p: list[float], addr: Address) -> None:
        """Run one command and answer it with COMMAND_ACK (sent before any data it asked for)."""
        v = self.vehicle
        followup: Any = None
        if command == mavlink.MAV_CMD_COMPONENT_ARM_DISARM:
            if p[0] >= 0.5:
                res = v.arm()
            else:
                res = v.disarm(force=abs(p[1] - FORCE_DISARM_MAGIC) < 0.5)
        elif command == mavlink.MAV_CMD_NAV_TAKEOFF:
            res = v.takeoff(self._takeoff_altitude(p[6]))
        elif command == mavlink.MAV_CMD_NAV_LAND:
            res = v.land()
        elif command == mavlink.MAV_CMD_NAV_RETURN_TO_LAUNCH:
            res = v.return_to_launch()
        elif command == mavlink.MAV_CMD_NAV_LOITER_UNLIM:
            res = v.hold()
        elif command == mavlink.MAV_CMD_DO_SET_MODE:
            res = self._set_mode(p)
        elif command in (mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAV_CMD_GET_HOME_POSITION,
                         mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES):
            msg_id = {
                mavlink.MAV_CMD_GET_HOME_POSITION: mavlink.MAVLINK_MSG_ID_HOME_POSITION,
                mavlink.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
            }.get(command, _clamp_int(p[0], -1, 1 << 24))
            producer = self._producers.get(msg_id)
            if producer is None:
                res = CommandResult.UNSUPPORTED
            else:
                res = CommandResult.ACCEPTED
                followup = producer(self._get_state(), self._now_s)
        elif command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
            res = self._set_message_interval(_clamp_int(p[0], -1, 1 << 24), p[1])
        else:
            res = CommandResult.UNSUPPORTED
        self._ack(msg, command, res.value, addr)
        if followup is not None:
            # Requested messages go to everybody, as PX4 does: other GCSs can use them too.
            self._send(followup)

    def _takeoff_altitude(self, param7_amsl: float) -> float | None:
        """NAV_TAKEOFF param7 is an AMSL altitude; NaN (what MAVSDK sends) means MIS_TAKEOFF_ALT."""
        if not math.isfinite(param7_amsl):
            return None
        rel = param7_amsl - self._get_state().home.alt_m
        return rel if rel > 0.0 else None

    def _set_mode(self, p: list[float]) -> CommandResult:
        base_mode = _clamp_int(p[0], 0, 255)
        if not base_mode & mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return CommandResult.UNSUPPORTED
        main = _clamp_int(p[1], 0, 255)
        sub = _clamp_int(p[2], 0, 255)
        mode = FlightMode.from_custom_mode((main << 16) | (sub << 24))
        if mode is None:
            return CommandResult.UNSUPPORTED
        return self.vehicle.set_mode(mode, source="gcs")

    def _set_message_interval(self, msg_id: int, interval_us: float) -> CommandResult:
        if msg_id not in self._producers or msg_id == mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return CommandResult.UNSUPPORTED
        if interval_us < 0:  # -1: stop the stream
            self._intervals.pop(msg_id, None)
        elif interval_us == 0:  # 0: back to the default rate
            if msg_id in DEFAULT_RATES_HZ:
                self._intervals[msg_id] = 1.0 / DEFAULT_RATES_HZ[msg_id]
            else:
                self._intervals.pop(msg_id, None)
        else:
            self._intervals[msg_id] = max(interval_us * 1e-6, 0.001)
        self._next_due.pop(msg_id, None)
        return CommandResult.ACCEPTED

    def _position_target_local_ned(self, msg: Any) -> None:
        """Velocity setpoints, the two forms MAVSDK's offboard plugin sends; other forms are ignored."""
        mask = msg.type_mask
        if mask & _VEL_IGNORE or (mask & _POS_IGNORE) != _POS_IGNORE:
            return
        vel = (float(msg.vx), float(msg.vy), float(msg.vz))
        if not all(math.isfinite(x) for x in vel):
            return
        if msg.coordinate_frame in _LOCAL_FRAMES:
            yaw_deg = None if mask & _YAW_IGNORE or not math.isfinite(msg.yaw) else math.degrees(msg.yaw)
            self.vehicle.set_velocity_ned(*vel, yaw_deg)
        elif msg.coordinate_frame in _BODY_FRAMES:
            ok = not mask & _YAW_RATE_IGNORE and math.isfinite(msg.yaw_rate)
            self.vehicle.set_velocity_body(*vel, math.degrees(msg.yaw_rate) if ok else 0.0)

    # ------------------------------------------------------------------ parameters

    def _param_type(self, name: str) -> int:
        default = mavlink.MAV_PARAM_TYPE_INT32 if name in INT_PARAMS else mavlink.MAV_PARAM_TYPE_REAL32
        return self._param_types.get(name, default)

    def _param_value_msg(self, name: str, value: float, index: int, count: int) -> Any:
        ptype = self._param_type(name)
        wire = _int_to_float_bits(int(round(value))) if ptype == mavlink.MAV_PARAM_TYPE_INT32 else value
        return self._mav.param_value_encode(name.encode("ascii")[:16], wire, ptype, count, index)

    def _sorted_params(self) -> list[str]:
        return sorted(self.vehicle.params)

    def _param_list(self, addr: Address) -> None:
        names = self._sorted_params()
        for i, name in enumerate(names):
            self._send(self._param_value_msg(name, float(self.vehicle.params[name]), i, len(names)), only_to=addr)

    def _param_read(self, msg: Any, addr: Address) -> None:
        names = self._sorted_params()
        if msg.param_index >= 0:
            if msg.param_index >= len(names):
                return
            name = names[msg.param_index]
        else:
            name = msg.param_id
        value = self.vehicle.get_param(name)
        if value is None:
            return  # PX4 stays silent for unknown names too
        self._send(self._param_value_msg(name, float(value), names.index(name), len(names)), only_to=addr)

    def _param_set(self, msg: Any, addr: Address) -> None:
        name: str = msg.param_id
        if not name:
            return
        if msg.param_type in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64):
            value = float(msg.param_value)
        else:
            # PX4 (and MAVSDK talking to PX4) use bytewise encoding for all integer types.
            value = float(_float_bits_to_int(msg.param_value))
        if not math.isfinite(value):
            return
        if name not in self.vehicle.params:
            self._param_types[name] = (
                mavlink.MAV_PARAM_TYPE_REAL32
                if msg.param_type in (mavlink.MAV_PARAM_TYPE_REAL32, mavlink.MAV_PARAM_TYPE_REAL64)
                else mavlink.MAV_PARAM_TYPE_INT32
            )
        self.vehicle.set_param(name, value)
        # Always answer with the stored value: that is how a GCS learns a set was refused or clamped.
        stored = self.vehicle.get_param(name)
        if stored is None:
            return
        names = self._sorted_params()
        index = names.index(name) if name in names else -1
        reply = self._param_value_msg(name, float(stored), index, len(names))
        # Every GCS keeps a parameter cache, so PX4 broadcasts the change.
        self._send(reply)

    # ------------------------------------------------------------------ outgoing messages

    def _send_statustext(self, severity: int, text: str) -> None:
        raw = text.encode("utf-8", "replace")
        if len(raw) <= 50:
            self._send(self._mav.statustext_encode(severity, raw))
            return
        # Long texts go out in 50-byte chunks sharing a non-zero id (MAVLink 2 STATUSTEXT extension).
        self._statustext_id = self._statustext_id % 65535 + 1
        for seq, start in enumerate(range(0, len(raw), 50)):
            chunk = raw[start : start + 50]
            self._send(self._mav.statustext_encode(severity, chunk, self._statustext_id, seq))

    def _heartbeat(self, s: VehicleState, now_s: float) -> Any:
        return self._mav.heartbeat_encode(
            mavlink.MAV_TYPE_QUADROTOR,
            mavlink.MAV_AUTOPILOT_PX4,
            _mode_flags(s.mode, s.armed),
            s.mode.custom_mode,
            int(self.vehicle.system_status()),
        )

    def _sys_status(self, s: VehicleState, now_s: float) -> Any:
        healthy = SENSORS if s.gps_fix else SENSORS & ~mavlink.MAV_SYS_STATUS_SENSOR_GPS
        b = s.battery
        return self._mav.sys_status_encode(
            SENSORS, SENSORS, healthy, 250,
            _clamp_int(b.voltage_v * 1000.0, 0, 65535),
            _clamp_int(b.current_a * 100.0, -1, 32767),
            _clamp_int(b.remaining * 100.0, 0, 100),
            0, 0, 0, 0, 0, 0,
        )

    def _extended_sys_state(self, s: VehicleState, now_s: float) -> Any:
        return self._mav.extended_sys_state_encode(mavlink.MAV_VTOL_STATE_UNDEFINED, _landed_state(s))

    def _attitude(self, s: VehicleState, now_s: float) -> Any:
        r, p, y = (float(x) for x in s.euler_rad)
        pr, qr, rr = (float(x) for x in s.rates_body)
        return self._mav.attitude_encode(int(now_s * 1000), r, p, y, pr, qr, rr)

    def _attitude_quaternion(self, s: VehicleState, now_s: float) -> Any:
        w, x, y, z = (float(c) for c in s.quaternion)
        pr, qr, rr = (float(c) for c in s.rates_body)
        return self._mav.attitude_quaternion_encode(int(now_s * 1000), w, x, y, z, pr, qr, rr, [0.0] * 4)

    def _global_position_int(self, s: VehicleState, now_s: float) -> Any:
        vn, ve, vd = (float(c) for c in s.velocity_ned)
        hdg = _clamp_int(math.degrees(s.yaw_rad) % 360.0 * 100.0, 0, 35999)
        return self._mav.global_position_int_encode(
            int(now_s * 1000),
            _clamp_int(s.geo.lat_deg * 1e7, -900000000, 900000000),
            _clamp_int(s.geo.lon_deg * 1e7, -1800000000, 1800000000),
            _clamp_int(s.geo.alt_m * 1000.0, -(2**31), 2**31 - 1),
            _clamp_int(s.relative_alt_m * 1000.0, -(2**31), 2**31 - 1),
            _clamp_int(vn * 100.0, -32768, 32767),
            _clamp_int(ve * 100.0, -32768, 32767),
            _clamp_int(vd * 100.0, -32768, 32767),
            hdg,
        )

    def _local_position_ned(self, s: VehicleState, now_s: float) -> Any:
        n, e, d = (float(c) for c in s.position_ned)
        vn, ve, vd = (float(c) for c in s.velocity_ned)
        return self._mav.local_position_ned_encode(int(now_s * 1000), n, e, d, vn, ve, vd)

    def _home_position(self, s: VehicleState, now_s: float) -> Any:
        # x/y/z: home in the local frame, whose origin (PX4: the EKF origin) may differ from home.
        origin = getattr(self.vehicle, "origin", None)
        if origin is not None:
            x, y, z = (float(c) for c in pymap3d.geodetic2ned(
                s.home.lat_deg, s.home.lon_deg, s.home.alt_m, origin.lat_deg, origin.lon_deg, origin.alt_m))
        else:
            x = y = z = 0.0
        return self._mav.home_position_encode(
            _clamp_int(s.home.lat_deg * 1e7, -900000000, 900000000),
            _clamp_int(s.home.lon_deg * 1e7, -1800000000, 1800000000),
            _clamp_int(s.home.alt_m * 1000.0, -(2**31), 2**31 - 1),
            x, y, z, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0,
            int(now_s * 1e6),
        )

    def _battery_status(self, s: VehicleState, now_s: float) -> Any:
        b = s.battery
        voltages = [_clamp_int(b.voltage_v * 1000.0, 0, 65534)] + [65535] * 9
        return self._mav.battery_status_encode(
            0, mavlink.MAV_BATTERY_FUNCTION_ALL, mavlink.MAV_BATTERY_TYPE_LIPO, 32767, voltages,
            _clamp_int(b.current_a * 100.0, -1, 32767),
            _clamp_int(b.consumed_mah, -1, 2**31 - 1),
            -1,
            _clamp_int(b.remaining * 100.0, 0, 100),
            0,
            mavlink.MAV_BATTERY_CHARGE_STATE_OK,
        )

    def _gps_raw_int(self, s: VehicleState, now_s: float) -> Any:
        vn, ve, _ = (float(c) for c in s.velocity_ned)
        ground_speed = math.hypot(vn, ve)
        cog = _clamp_int(math.degrees(math.atan2(ve, vn)) % 360.0 * 100.0, 0, 35999) if ground_speed > 0.1 else 65535
        fix = mavlink.GPS_FIX_TYPE_3D_FIX if s.gps_fix else mavlink.GPS_FIX_TYPE_NO_FIX
        return self._mav.gps_raw_int_encode(
            int(now_s * 1e6), fix,
            _clamp_int(s.geo.lat_deg * 1e7, -900000000, 900000000),
            _clamp_int(s.geo.lon_deg * 1e7, -1800000000, 1800000000),
            _clamp_int(s.geo.alt_m * 1000.0, -(2**31), 2**31 - 1),
            70, 110, _clamp_int(ground_speed * 100.0, 0, 65534), cog, 12 if s.gps_fix else 0,
        )

    def _system_time(self, s: VehicleState, now_s: float) -> Any:
        return self._mav.system_time_encode(int(time.time() * 1e6), int(now_s * 1000))

    def _vfr_hud(self, s: VehicleState, now_s: float) -> Any:
        vn, ve, vd = (float(c) for c in s.velocity_ned)
        speed = math.hypot(vn, ve)
        heading = _clamp_int(math.degrees(s.yaw_rad) % 360.0, 0, 359)
        throttle = _clamp_int(float(s.motors.mean()) * 100.0, 0, 100) if s.armed else 0
        return self._mav.vfr_hud_encode(speed, speed, heading, throttle, s.geo.alt_m, -vd)

    def _altitude(self, s: VehicleState, now_s: float) -> Any:
        rel = s.relative_alt_m
        return self._mav.altitude_encode(
            int(now_s * 1e6), s.geo.alt_m, s.geo.alt_m, rel, rel, float("nan"), float("nan")
        )

    def _autopilot_version(self, s: VehicleState, now_s: float) -> Any:
        return self._mav.autopilot_version_encode(
            CAPABILITIES, FLIGHT_SW_VERSION, FLIGHT_SW_VERSION, 0, 0,
            [0] * 8, [0] * 8, [0] * 8,
            0x26AC,  # vendor id (3D Robotics, as PX4 SITL reports)
            0x0011,  # product id
            1,       # uid
        )
