"""Attach a monitor to a running mission over loopback: JSON-line snapshots out, operator keys in.

``MonitorServer(runner, operator)`` is an asyncio TCP server that lives in the mission's own event
loop (``await server.start()`` before ``runner.run()``). Every client gets one JSON object per line
at ~4 Hz (:func:`build_snapshot`: phase and its history, instruction, position/altitude/speed/
heading, battery, the current setpoint and its envelope verdict, policy latency/stop probability/
bank, recent events, and the latest front/down camera images as small base64 JPEGs with the
grounding heatmap blended in). A client may send lines ``{"cmd": "hold"|"resume"|"land"|"takeover"}``;
each is posted to the runner's OperatorInbox and answered with ``{"ack": cmd}`` (or ``{"error": ...}``).

Loopback only: the server refuses any other bind address (there is no authentication; anyone who
can connect can land the vehicle).
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import json
import math
import time
from typing import Any, Self

import cv2
import numpy as np

from flightapp.common.jpeg import decode_jpeg, encode_jpeg
from flightapp.common.net import is_loopback
from flightapp.logs.writer import json_safe

__all__ = [
    "COMMANDS",
    "DEFAULT_PORT",
    "SNAPSHOT_HZ",
    "MonitorClient",
    "MonitorServer",
    "build_snapshot",
    "decode_thumbnail",
    "thumbnail",
]

COMMANDS = ("hold", "resume", "land", "takeover")
SNAPSHOT_HZ = 4.0
THUMB_PX = 64
DEFAULT_PORT = 14650
_MAX_LINE = 64 * 1024




def _num(x: Any, nd: int = 3) -> float | None:
    try:
        v = float(x)
    except (TypeError, ValueError):
        return None
    return round(v, nd) if math.isfinite(v) else None


# ------------------------------------------------------------------------------------- images
def _heat_for_views(heatmap: Any) -> tuple[np.ndarray | None, np.ndarray | None]:
    """Split a policy heatmap into (front, down): FreqNav's is (2G x G), front rows above down rows."""
    if heatmap is None:
        return None, None
    h = np.asarray(heatmap, dtype=np.float32)
    if h.ndim == 3 and h.shape[0] == 2:
        return h[0], h[1]
    if h.ndim == 2 and h.shape[0] == 2 * h.shape[1]:
        half = h.shape[0] // 2
        return h[:half], h[half:]
    if h.ndim == 2:
        return h, None
    return None, None


def overlay_heatmap(rgb: np.ndarray, heat: np.ndarray | None, alpha: float = 0.55) -> np.ndarray:
    """Blend a (coarse) heatmap over an RGB image: hot cells turn red-yellow, cold ones stay as seen."""
    if heat is None or not np.all(np.isfinite(heat)) or heat.size == 0:
        return rgb
    hmax = float(heat.max())
    if not hmax > 0:
        return rgb
    h = cv2.resize(
        (heat / hmax).astype(np.float32), (rgb.shape[1], rgb.shape[0]), interpolation=cv2.INTER_LINEAR
    )
    colour = cv2.applyColorMap((h * 255).astype(np.uint8), cv2.COLORMAP_JET)[:, :, ::-1].astype(np.float32)
    w = (alpha * h)[:, :, None]
    return (rgb.astype(np.float32) * (1 - w) + colour * w).clip(0, 255).astype(np.uint8)


def thumbnail(
    rgb: np.ndarray, heat: np.ndarray | None = None, size: int = THUMB_PX, quality: int = 70
) -> str:
    """Small JPEG (base64 text) of an RGB image with the heatmap overlaid."""
    small = cv2.resize(np.asarray(rgb, dtype=np.uint8), (size, size), interpolation=cv2.INTER_AREA)
    return base64.b64encode(encode_jpeg(overlay_heatmap(small, heat), quality)).decode("ascii")


def decode_thumbnail(b64: str) -> np.ndarray | None:
    """Inverse of :func:`thumbnail`: an RGB uint8 array, or None if it does not decode."""
    try:
        data = base64.b64decode(b64)
    except (ValueError, TypeError):
        return None
    return decode_jpeg(data)


class _ImageCache:
    """Re-encode the thumbnails only when the runner has a new observation."""

    def __init__(self) -> None:
        self.key: tuple[int, int] | None = None
        self.images: dict[str, Any] | None = None

    def get(self, obs: Any, result: Any) -> dict[str, Any] | None:
        if obs is None:
            return None
        key = (id(obs), id(result))
        if key != self.key:
            hf, hd = _heat_for_views(getattr(result, "heatmap", None) if result is not None else None)
            self.images = {
                "step": int(obs.step),
                "front": thumbnail(obs.front, hf),
                "down": thumbnail(obs.down, hd),
                "heatmap": hf is not None or hd is not None,
            }
            self.key = key
        return self.images


# ----------------------------------------------------------------------------------- snapshot
def build_snapshot(
    runner: Any, operator: Any = None, cache: _ImageCache | None = None, images: bool = True
) -> dict[str, Any]:
    """What a monitor shows, as a JSON-serialisable dict, from a live MissionRunner."""
    latest = runner.latest
    tel = latest.get("telemetry")
    verdict = latest.get("setpoint")
    result = latest.get("result")
    obs = latest.get("observation")
    sm = runner.sm
    snap: dict[str, Any] = {
        "time": time.time(),
        "mission_time_s": _num(runner.clock.now(), 2),
        "instruction": runner.spec.instruction,
        "policy_name": getattr(runner.policy, "name", None),
        "phase": sm.phase.value,
        "phase_history": [
            {
                "from": t.from_phase.value,
                "to": t.to_phase.value,
                "reason": t.reason,
                "time_s": _num(t.time_s, 2),
                "step": t.step,
            }
            for t in sm.history
        ],
        "step": getattr(runner, "_step", None),
        "commanding": bool(getattr(runner, "_commanding", True)),
        "vehicle": None,
        "setpoint": None,
        "policy": None,
        "events": [
            {"time_s": _num(t, 2), "level": lvl, "text": txt, "kind": kind}
            for t, lvl, txt, kind in latest.get("events", [])[-20:]
        ],
        "operator_log": [] if operator is None else [{"time": t, "event": e} for t, e in operator.log[-20:]],
        "images": None,
    }
    if tel is not None:
        v = np.asarray(tel.velocity_ned, dtype=float)
        p = np.asarray(tel.position_ned, dtype=float)
        snap["vehicle"] = {
            "position_ned": [_num(x, 2) for x in p],
            "altitude_m": _num(tel.relative_alt_m, 2),
            "speed_m_s": _num(math.hypot(v[0], v[1]), 2),
            "climb_m_s": _num(-v[2], 2),
            "heading_deg": _num(math.degrees(tel.yaw_rad) % 360.0, 1),
            "battery": _num(tel.battery_remaining, 3),
            "battery_v": _num(tel.battery_voltage_v, 2),
            "flight_mode": tel.flight_mode,
            "armed": bool(tel.armed),
            "in_air": bool(tel.in_air),
        }
    if verdict is not None:
        sp = verdict.setpoint_sent
        snap["setpoint"] = {
            "forward_m_s": _num(sp.forward_m_s, 2),
            "right_m_s": _num(sp.right_m_s, 2),
            "down_m_s": _num(sp.down_m_s, 2),
            "yaw_rate_deg_s": _num(math.degrees(sp.yaw_rate_rad_s), 1),
            "status": verdict.status.value,
            "reasons": list(verdict.reasons),
        }
    lat = latest.get("latency_s")
    if result is not None or lat is not None:
        snap["policy"] = {
            "latency_s": _num(lat, 4),
            "deadline_s": _num(runner.spec.timeouts.policy_deadline_s, 3),
            "deadline_misses": getattr(runner, "_deadline_misses", None),
        }
        if result is not None:
            wp = result.waypoint
            info = result.info if isinstance(result.info, dict) else {}
            snap["policy"].update(
                {
                    "stop_prob": _num(result.stop_prob, 3),
                    "grounded": bool(result.grounded),
                    "confidence": _num(result.confidence, 3),
                    "bank": result.bank,
                    "waypoint": {"dx": _num(wp.dx, 2), "dz": _num(wp.dz, 2), "dyaw": _num(wp.dyaw, 3)},
                    # freqnav-assisted: who flew this answer (search, descent, freqnav, baseline)
                    "flying": info.get("flying"),
                }
            )
            remote = info.get("remote")
            if isinstance(remote, dict):  # a ground server: where the step's time went
                server = remote.get("server") or {}
                snap["policy"]["remote"] = {
                    "rtt_s": _num(remote.get("rtt_s"), 4), "comm_s": _num(remote.get("comm_s"), 4),
                    "infer_s": _num(server.get("infer_s"), 4), "reconnects": remote.get("reconnects"),
                }
    if images:
        snap["images"] = (cache or _ImageCache()).get(obs, result)
    return snap


# ------------------------------------------------------------------------------------- server
class MonitorServer:
    """Loopback TCP server in the mission's event loop: snapshots out at ~4 Hz, operator keys in."""

    def __init__(
        self, runner: Any, operator: Any, host: str = "127.0.0.1", port: int = 0, rate_hz: float = SNAPSHOT_HZ
    ) -> None:
        if not is_loopback(host):
            raise ValueError(f"the monitor link is loopback only (got host {host!r})")
        self.runner = runner
        self.operator = operator
        self.host = host
        self._port = port
        self.period = 1.0 / rate_hz
        self._server: asyncio.base_events.Server | None = None
        self._clients: set[asyncio.Task] = set()
        self._cache = _ImageCache()
        self.commands: list[str] = []  # what clients asked, in order (for the log / tests)

    @property
    def port(self) -> int:
        if self._server is not None and self._server.sockets:
            return int(self._server.sockets[0].getsockname()[1])
        return self._port

    async def start(self) -> int:
        """Listen; returns the bound port (useful with port=0)."""
        self._server = await asyncio.start_server(self._serve, self.host, self._port, limit=_MAX_LINE)
        return self.port

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for task in list(self._clients):
            task.cancel()
        for task in list(self._clients):
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await task
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 1.0)
            self._server = None

    async def __aenter__(self) -> Self:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    def snapshot(self) -> dict[str, Any]:
        return build_snapshot(self.runner, self.operator, self._cache)

    def handle_command(self, msg: Any) -> dict[str, Any]:
        """Apply one client message; returns the reply."""
        cmd = msg.get("cmd") if isinstance(msg, dict) else None
        if cmd not in COMMANDS:
            return {"error": f"unknown command {cmd!r} (one of {', '.join(COMMANDS)})"}
        self.operator.post(cmd)
        self.commands.append(cmd)
        return {"ack": cmd}

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        assert task is not None
        self._clients.add(task)
        lock = asyncio.Lock()

        async def send(obj: dict[str, Any]) -> None:
            async with lock:
                writer.write(json.dumps(json_safe(obj)).encode() + b"\n")
                await writer.drain()

        async def pump() -> None:
            while True:
                await send({"snapshot": self.snapshot()})
                await asyncio.sleep(self.period)

        pumper = asyncio.ensure_future(pump())
        try:
            while True:
                line = await reader.readline()
                if not line:
                    break
                try:
                    msg = json.loads(line)
                except ValueError:
                    await send({"error": "not a JSON line"})
                    continue
                await send(self.handle_command(msg))
        except (ConnectionError, asyncio.IncompleteReadError, asyncio.LimitOverrunError, ValueError):
            pass
        finally:
            pumper.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await pumper
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()
            self._clients.discard(task)


# ------------------------------------------------------------------------------------- client
class MonitorClient:
    """Async client: ``await connect()``, then ``latest`` / ``await next_snapshot()`` and ``await send(cmd)``."""

    def __init__(self, port: int, host: str = "127.0.0.1") -> None:
        if not is_loopback(host):
            raise ValueError(f"the monitor link is loopback only (got host {host!r})")
        self.host, self.port = host, port
        self.latest: dict[str, Any] | None = None
        self.replies: list[dict[str, Any]] = []
        self.connected = False
        self._reader: asyncio.StreamReader | None = None
        self._writer: asyncio.StreamWriter | None = None
        self._task: asyncio.Task | None = None
        self._new = asyncio.Event()

    async def connect(self, timeout_s: float = 5.0) -> None:
        self._reader, self._writer = await asyncio.wait_for(
            asyncio.open_connection(self.host, self.port, limit=16 * 1024 * 1024), timeout_s
        )
        self.connected = True
        self._task = asyncio.ensure_future(self._read())

    async def _read(self) -> None:
        assert self._reader is not None
        try:
            while True:
                line = await self._reader.readline()
                if not line:
                    break
                try:
                    msg = json.loads(line)
                except ValueError:
                    continue
                if "snapshot" in msg:
                    self.latest = msg["snapshot"]
                    self._new.set()
                else:
                    self.replies.append(msg)
        except (ConnectionError, asyncio.IncompleteReadError, ValueError):
            pass
        finally:
            self.connected = False
            self._new.set()

    async def next_snapshot(self, timeout_s: float = 5.0) -> dict[str, Any]:
        """Wait for the next snapshot (raises TimeoutError, or ConnectionError once the mission is gone)."""
        self._new.clear()
        if not self.connected:
            raise ConnectionError("monitor link closed")
        await asyncio.wait_for(self._new.wait(), timeout_s)
        if self.latest is None or (not self.connected and self.latest is None):
            raise ConnectionError("monitor link closed")
        return self.latest

    async def send(self, cmd: str) -> None:
        if self._writer is None or not self.connected:
            raise ConnectionError("monitor link closed")
        self._writer.write(json.dumps({"cmd": cmd}).encode() + b"\n")
        await self._writer.drain()

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        if self._writer is not None:
            self._writer.close()
            with contextlib.suppress(Exception):
                await self._writer.wait_closed()
        self.connected = False

    async def __aenter__(self) -> Self:
        await self.connect()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()
