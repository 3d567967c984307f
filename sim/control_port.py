"""A simulated RC pilot / test control channel: newline-delimited JSON over TCP on 127.0.0.1.

Requests, one JSON object a line; every reply is one JSON line with "ok" (and "error" when not ok):

    {"cmd": "ping"}                          -> {"ok": true, "pong": true, "time_s": ...}
    {"cmd": "state"}                         -> {"ok": true, "time_s": ..., "position_ned": [...], ...,
                                                 "camera_fault": null|"freeze"|"black", "faults_active": [...]}
    {"cmd": "pilot_mode", "mode": "POSCTL"}  -> vehicle.pilot_switch(FlightMode.POSCTL)
    {"cmd": "fault", "fault": {"kind": "motor", "index": 2, "health": 0.5, "duration_s": 10}}
                                             -> schedules it, at_s counted from now (default 0):
                                                {"ok": true, "fault": {... absolute at_s ...}, "time_s": ...}
    {"cmd": "clear_faults"}                  -> {"ok": true, "cleared": N}: every fault gone, knobs restored
    {"cmd": "faults"}                        -> {"ok": true, "scheduled": [...], "active": [...],
                                                 "events": [...]} (the last 100 fault starts and ends)

The server is poll-driven (selectors, no threads) so the single sim thread keeps owning the vehicle.
"""

from __future__ import annotations

import json
import logging
import math
import selectors
import socket
from dataclasses import dataclass, field
from typing import Any

from sim.faults import FaultError
from sim.state import CommandResult, FlightMode, VehicleState

log = logging.getLogger(__name__)

DEFAULT_PORT = 14600
MAX_LINE_BYTES = 64 * 1024
MAX_CLIENTS = 16
COMMANDS = ["ping", "state", "pilot_mode", "fault", "clear_faults", "faults"]


def vehicle_to_dict(vehicle: Any) -> dict[str, Any]:
    """The `state` reply: VehicleState plus what only the sim knows (last offboard setpoint time,
    the camera fault the app's camera stub should render, the faults in effect)."""
    d = state_to_dict(vehicle.state())
    d["last_offboard_setpoint_s"] = vehicle.last_offboard_setpoint_s
    d["camera_fault"] = vehicle.camera_fault()
    d["faults_active"] = [f.to_dict() for f in vehicle.faults.active(vehicle.time_s)]
    return d


def state_to_dict(s: VehicleState) -> dict[str, Any]:
    """VehicleState as plain JSON types."""
    return {
        "time_s": float(s.time_s),
        "position_ned": [float(x) for x in s.position_ned],
        "velocity_ned": [float(x) for x in s.velocity_ned],
        "yaw_rad": s.yaw_rad,
        "yaw_deg": math.degrees(s.yaw_rad),
        "euler_rad": [float(x) for x in s.euler_rad],
        "quaternion": [float(x) for x in s.quaternion],
        "relative_alt_m": s.relative_alt_m,
        "geo": {"lat_deg": s.geo.lat_deg, "lon_deg": s.geo.lon_deg, "alt_m": s.geo.alt_m},
        "home": {"lat_deg": s.home.lat_deg, "lon_deg": s.home.lon_deg, "alt_m": s.home.alt_m},
        "mode": s.mode.name,
        "armed": bool(s.armed),
        "landed": bool(s.landed),
        "battery_remaining": float(s.battery.remaining),
        "gps_fix": bool(s.gps_fix),
    }


@dataclass
class _Conn:
    sock: socket.socket
    inbuf: bytearray = field(default_factory=bytearray)
    outbuf: bytearray = field(default_factory=bytearray)
    closing: bool = False


class ControlPort:
    """TCP JSON-lines server; call `poll()` often from the sim thread."""

    def __init__(self, vehicle: Any, port: int = DEFAULT_PORT, host: str = "127.0.0.1") -> None:
        self.vehicle = vehicle
        self._sel = selectors.DefaultSelector()
        self._listener = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._listener.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._listener.bind((host, port))
        self._listener.listen(8)
        self._listener.setblocking(False)
        self._sel.register(self._listener, selectors.EVENT_READ, None)
        self._conns: dict[socket.socket, _Conn] = {}

    @property
    def port(self) -> int:
        return self._listener.getsockname()[1]

    def close(self) -> None:
        for conn in list(self._conns.values()):
            self._drop(conn)
        self._sel.unregister(self._listener)
        self._listener.close()
        self._sel.close()

    def poll(self) -> None:
        """Accept, read, answer and flush whatever is ready, without blocking."""
        for key, events in self._sel.select(timeout=0):
            if key.data is None:
                self._accept()
                continue
            conn: _Conn = key.data
            if events & selectors.EVENT_READ:
                self._read(conn)
            if events & selectors.EVENT_WRITE and conn.sock in self._conns:
                self._flush(conn)

    # ------------------------------------------------------------------ sockets

    def _accept(self) -> None:
        try:
            sock, _ = self._listener.accept()
        except OSError:
            return
        if len(self._conns) >= MAX_CLIENTS:
            sock.close()
            return
        sock.setblocking(False)
        conn = _Conn(sock)
        self._conns[sock] = conn
        self._sel.register(sock, selectors.EVENT_READ, conn)

    def _drop(self, conn: _Conn) -> None:
        self._conns.pop(conn.sock, None)
        try:
            self._sel.unregister(conn.sock)
        except (KeyError, ValueError):
            pass
        conn.sock.close()

    def _read(self, conn: _Conn) -> None:
        try:
            data = conn.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            self._drop(conn)
            return
        if not data:
            self._drop(conn)
            return
        conn.inbuf += data
        while b"\n" in conn.inbuf:
            line, _, rest = bytes(conn.inbuf).partition(b"\n")
            conn.inbuf = bytearray(rest)
            if line.strip():
                self._queue(conn, self.handle_line(line))
        if len(conn.inbuf) > MAX_LINE_BYTES:
            # A client that never sends a newline gets told off and cut off, it cannot eat memory.
            self._queue(conn, {"ok": False, "error": "line too long"})
            conn.inbuf.clear()
            conn.closing = True
        self._flush(conn)

    def _queue(self, conn: _Conn, reply: dict[str, Any]) -> None:
        conn.outbuf += (json.dumps(reply, allow_nan=False, default=str) + "\n").encode()

    def _flush(self, conn: _Conn) -> None:
        if conn.outbuf:
            try:
                sent = conn.sock.send(conn.outbuf)
                del conn.outbuf[:sent]
            except (BlockingIOError, InterruptedError):
                pass
            except OSError:
                self._drop(conn)
                return
        if conn.closing and not conn.outbuf:
            self._drop(conn)
            return
        events = selectors.EVENT_READ | (selectors.EVENT_WRITE if conn.outbuf else 0)
        self._sel.modify(conn.sock, events, conn)

    # ------------------------------------------------------------------ requests

    def handle_line(self, line: bytes) -> dict[str, Any]:
        """Answer one request line; never raises."""
        try:
            req = json.loads(line)
        except (ValueError, UnicodeDecodeError) as exc:
            return {"ok": False, "error": f"bad json: {exc}"}
        if not isinstance(req, dict):
            return {"ok": False, "error": "request must be a JSON object"}
        try:
            return self.handle(req)
        except Exception as exc:  # keep serving whatever a request did
            log.exception("control request %r failed", req)
            return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req.get("cmd")
        if cmd == "ping":
            return {"ok": True, "pong": True, "time_s": float(self.vehicle.time_s)}
        if cmd == "state":
            return {"ok": True, **vehicle_to_dict(self.vehicle)}
        if cmd == "pilot_mode":
            name = req.get("mode")
            if not isinstance(name, str) or name.upper() not in FlightMode.__members__:
                return {"ok": False, "error": f"unknown mode {name!r}; one of {list(FlightMode.__members__)}"}
            result: CommandResult = self.vehicle.pilot_switch(FlightMode[name.upper()])
            reply: dict[str, Any] = {"ok": result == CommandResult.ACCEPTED, "result": result.name}
            if result != CommandResult.ACCEPTED:
                reply["error"] = f"pilot switch to {name.upper()} {result.name}"
            return reply
        if cmd == "fault":
            table = req.get("fault")
            if not isinstance(table, dict):
                return {"ok": False, "error": "fault must be a fault table, e.g. {\"kind\": \"gps_loss\"}"}
            try:
                fault = self.vehicle.inject_fault(table)
            except FaultError as exc:
                return {"ok": False, "error": str(exc)}
            return {"ok": True, "fault": fault.to_dict(), "time_s": float(self.vehicle.time_s)}
        if cmd == "clear_faults":
            return {"ok": True, "cleared": self.vehicle.clear_faults(), "time_s": float(self.vehicle.time_s)}
        if cmd == "faults":
            t = self.vehicle.time_s
            return {
                "ok": True,
                "time_s": float(t),
                "scheduled": [f.to_dict() for f in self.vehicle.faults.faults],
                "active": [f.to_dict() for f in self.vehicle.faults.active(t)],
                "events": [{"time_s": e.time_s, "phase": e.phase, "text": e.text}
                           for e in self.vehicle.fault_events[-100:]],
            }
        return {"ok": False, "error": f"unknown cmd {cmd!r}; one of {COMMANDS}"}


class ControlClient:
    """Blocking client for the control port (tests, tools): `ControlClient(port).call({"cmd": "ping"})`."""

    def __init__(self, port: int = DEFAULT_PORT, host: str = "127.0.0.1", timeout_s: float = 5.0) -> None:
        self._sock = socket.create_connection((host, port), timeout=timeout_s)
        self._buf = b""

    def call(self, request: dict[str, Any]) -> dict[str, Any]:
        self._sock.sendall((json.dumps(request) + "\n").encode())
        while b"\n" not in self._buf:
            chunk = self._sock.recv(65536)
            if not chunk:
                raise ConnectionError("control port closed the connection")
            self._buf += chunk
        line, _, self._buf = self._buf.partition(b"\n")
        return json.loads(line)

    def close(self) -> None:
        self._sock.close()

    def __enter__(self) -> ControlClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
