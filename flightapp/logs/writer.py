"""Flight log writer: one MCAP file per mission, readable by Foxglove without setup.

Foxglove-native protobuf messages carry what Foxglove has panels for (images, pose/TF for the
3D panel, GPS for the Map panel, log lines); app-specific messages go on JSON channels with a
permissive JSON Schema, which Foxglove also decodes.

Time: every record uses one clock, nanoseconds since the Unix epoch (``time.time_ns()``) unless
the caller passes ``t_ns`` explicitly. Log time, publish time and the protobuf ``timestamp``
field are all that same value.

Crash safety: chunks are small (64 KiB) and the file is flushed to the OS as soon as a chunk is
complete, so a SIGKILL loses only the open chunk; a chunk is also closed once it has been open
for ``MAX_CHUNK_AGE_S`` so slow, telemetry-only phases do not sit unwritten for minutes.
``flightapp.logs.reader`` reads such truncated files and can repair them.
"""

from __future__ import annotations

import dataclasses
import enum
import json as _json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from pathlib import Path
from types import TracebackType
from typing import Any, BinaryIO

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.LocationFix_pb2 import LocationFix
from foxglove_schemas_protobuf.Log_pb2 import Log
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import CompressionType, Writer
from mcap_protobuf.schema import register_schema

from flightapp.logs.schema import EventKind, Topics

try:  # lz4 is a dependency of `mcap` itself, so this normally succeeds
    import lz4.frame  # noqa: F401

    COMPRESSION = CompressionType.LZ4
except ImportError:  # pragma: no cover - only without lz4
    COMPRESSION = CompressionType.NONE

__all__ = [
    "CHUNK_SIZE",
    "COMPRESSION",
    "MAX_CHUNK_AGE_S",
    "FlightLog",
    "LogError",
    "json_safe",
    "ned_to_enu",
    "slugify",
]

_log = logging.getLogger(__name__)

CHUNK_SIZE = 64 * 1024
"""Uncompressed chunk size: at most this much data is lost when the process is killed."""
MAX_CHUNK_AGE_S = 0.5
"""A chunk open longer than this is closed on the next write (bounds loss in time, too)."""

MAP_FRAME = "map"
BASE_FRAME = "base_link"


class LogError(OSError):
    """The flight log cannot be created or written (the CLI maps this to exit code 2)."""


_LEVELS = {
    "DEBUG": Log.DEBUG,
    "INFO": Log.INFO,
    "WARN": Log.WARNING,
    "WARNING": Log.WARNING,
    "ERROR": Log.ERROR,
    "FATAL": Log.FATAL,
    "CRITICAL": Log.FATAL,
}
# one spelling per level on /event, whichever alias the caller used
_LEVEL_NAMES = {
    Log.DEBUG: "DEBUG", Log.INFO: "INFO", Log.WARNING: "WARN", Log.ERROR: "ERROR", Log.FATAL: "FATAL"
}


def slugify(text: str, max_len: int = 60) -> str:
    """Lower-case, dash-separated file-name slug: "Land on the RED truck!" -> "land-on-the-red-truck"."""
    slug = re.sub(r"[^a-z0-9]+", "-", text.lower()).strip("-")
    slug = slug[:max_len].rstrip("-")
    return slug or "flight"


def _qmul(a: Sequence[float], b: Sequence[float]) -> tuple[float, float, float, float]:
    """Hamilton product of two (w, x, y, z) quaternions."""
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


_S = math.sqrt(0.5)
_Q_NED_TO_ENU = (0.0, _S, _S, 0.0)  # 180 deg about (1,1,0)/sqrt2: swaps N/E, flips down->up
_Q_FLU_TO_FRD = (0.0, 1.0, 0.0, 0.0)  # 180 deg about body x: FLU <-> FRD


def ned_to_enu(
    position_ned: Sequence[float], quaternion_wxyz: Sequence[float]
) -> tuple[tuple[float, float, float], tuple[float, float, float, float]]:
    """Convert a NED/FRD pose to Foxglove's ENU/FLU convention (ROS REP 103).

    Position: x = east, y = north, z = up (= -down). Orientation: the input rotates body
    FRD (forward-right-down) into NED; the output rotates body FLU (forward-left-up) into ENU,
    i.e. ``q_enu = q_ned->enu * q * q_flu->frd`` (the PX4/MAVROS convention). Level, nose-north
    becomes a +90 deg yaw in ENU. Returns ``((x, y, z), (w, x, y, z))``.
    """
    n, e, d = (float(v) for v in position_ned)
    q = tuple(float(v) for v in quaternion_wxyz)
    norm = math.sqrt(sum(v * v for v in q))
    if len(q) != 4 or not norm > 0 or not math.isfinite(norm):
        raise ValueError(f"invalid quaternion {quaternion_wxyz!r}")
    q = tuple(v / norm for v in q)
    out = _qmul(_qmul(_Q_NED_TO_ENU, q), _Q_FLU_TO_FRD)
    if out[0] < 0:  # q and -q are the same rotation; keep w >= 0 so logs read consistently
        out = (-out[0], -out[1], -out[2], -out[3])
    return (e, n, -d), out


def _json_default(obj: Any) -> Any:
    """json.dumps fallback for numpy values, enums, dataclasses, paths, bytes."""
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, enum.Enum):
        return obj.name
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return dataclasses.asdict(obj)
    if isinstance(obj, (set, frozenset)):
        return sorted(obj, key=str)
    if isinstance(obj, bytes):
        return obj.hex()
    return str(obj)


def json_safe(obj: Any) -> Any:
    """Return a copy of ``obj`` that is strict-JSON serialisable: numpy -> Python, NaN/inf -> None."""
    if isinstance(obj, dict):
        return {str(k): json_safe(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [json_safe(v) for v in obj]
    if isinstance(obj, (bool, int, str)) or obj is None:
        return obj
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    return json_safe(_json_default(obj))


def _dumps(obj: dict[str, Any]) -> bytes:
    # Fast path: most messages hold no NaN; only walk the object when strict encoding fails.
    try:
        return _json.dumps(obj, allow_nan=False, default=_json_default, separators=(",", ":")).encode()
    except ValueError:
        return _json.dumps(json_safe(obj), allow_nan=False, separators=(",", ":")).encode()


def _schema_name(topic: str) -> str:
    """"/policy/output" -> "flightapp.PolicyOutput"."""
    parts = [p for p in re.split(r"[^A-Za-z0-9]+", topic) if p]
    return "flightapp." + ("".join(p[0].upper() + p[1:] for p in parts) or "Message")


def _stamp(t_ns: int) -> Timestamp:
    return Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


class FlightLog:
    """Thread-safe MCAP writer for one flight. Create with :meth:`FlightLog.open`.

    Write methods never raise for I/O problems once the log is open: a failing disk must not
    crash the flight. The first failure is logged (``logging``), recorded in :attr:`failed`, and
    later writes are dropped. Writes after :meth:`close` are dropped too.
    """

    def __init__(self, path: Path, stream: BinaryIO) -> None:
        # The one log clock (epoch ns). A lockstep run swaps in sim time offset from its start epoch.
        self.clock_ns: Callable[[], int] = time.time_ns
        """Use :meth:`open`; this wraps an already-opened, empty binary stream."""
        self._path = path
        self._file = stream
        self._lock = threading.Lock()
        self._owner: int | None = None  # thread id inside the lock (signal-handler re-entry check)
        self._close_pending = False
        self._closed = False
        self._failed: str | None = None
        self._proto_channels: dict[str, int] = {}
        self._json_channels: dict[str, int] = {}
        self._proto_schemas: dict[str, int] = {}
        self._chunk_opened: float | None = None  # monotonic time of the open chunk's first record
        self._writer = Writer(self._file, chunk_size=CHUNK_SIZE, compression=COMPRESSION)
        self._writer.start(profile="", library="flightapp")
        self._file.flush()  # header on disk at once: even an instant kill leaves a readable file
        self._file_pos = self._file.tell()

    # ----------------------------------------------------------------- lifecycle
    @classmethod
    def open(cls, log_dir: Path, slug: str) -> FlightLog:
        """Create ``log_dir/<YYYYmmddTHHMMSSZ>-<slug>.mcap`` (UTC); raise LogError if impossible."""
        log_dir = Path(log_dir)
        try:
            log_dir.mkdir(parents=True, exist_ok=True)
        except OSError as e:
            raise LogError(f"cannot create log directory {log_dir}: {e.strerror or e}") from e
        stem = f"{datetime.now(UTC):%Y%m%dT%H%M%SZ}-{slugify(slug)}"
        for n in range(1, 100):  # two flights in the same second get -2, -3, ... (never overwrite)
            path = log_dir / (f"{stem}.mcap" if n == 1 else f"{stem}-{n}.mcap")
            try:
                stream = open(path, "xb")
            except FileExistsError:
                continue
            except OSError as e:
                raise LogError(f"cannot write log file {path}: {e.strerror or e}") from e
            try:
                return cls(path, stream)
            except OSError as e:
                stream.close()
                raise LogError(f"cannot write log file {path}: {e.strerror or e}") from e
        raise LogError(f"cannot write log file in {log_dir}: too many logs named {stem}")

    @property
    def path(self) -> Path:
        """Path of the MCAP file."""
        return self._path

    @property
    def closed(self) -> bool:
        """True once :meth:`close` has finalised the file."""
        return self._closed

    def flush(self) -> None:
        """Close the open chunk and hand it to the OS now: call after a safety event, so that what
        led up to it survives even if the process dies or the disk fills the next moment."""
        with self._locked() as writer:
            if writer is None:
                return
            if hasattr(writer, "flush"):
                writer.flush()
            self._file.flush()
            self._file_pos = self._file.tell()
            self._chunk_opened = None

    @property
    def failed(self) -> str | None:
        """Description of the first write error, or None if all writes succeeded."""
        return self._failed

    def close(self) -> None:
        """Finalise the file (last chunk, summary, index, footer). Idempotent.

        Safe from a signal handler: if the handler interrupted a write of this same log in this
        thread, the close is deferred to the end of that write (a few microseconds later)
        instead of deadlocking or corrupting the writer.
        """
        if self._closed:
            return
        if self._owner == threading.get_ident():
            self._close_pending = True
            return
        # Bounded wait: a signal can land between lock acquire and owner assignment.
        if not self._lock.acquire(timeout=1.0):
            self._close_pending = True
            return
        try:
            if self._closed:
                return
            self._closed = True
            try:
                if self._failed is None:
                    self._writer.finish()
                self._file.flush()
            except (OSError, ValueError) as e:
                self._fail(e)
            finally:
                try:
                    self._file.close()
                except OSError as e:
                    self._fail(e)
        finally:
            self._lock.release()

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()

    # ----------------------------------------------------------------- messages
    def image(self, topic: str, jpeg_bytes: bytes, frame_id: str, t_ns: int | None = None) -> None:
        """Log a JPEG as foxglove.CompressedImage (Image panel)."""
        t = self.clock_ns() if t_ns is None else int(t_ns)
        msg = CompressedImage(timestamp=_stamp(t), frame_id=frame_id, data=bytes(jpeg_bytes), format="jpeg")
        self._write_proto(topic, msg, t)

    def pose(
        self, position_ned: Sequence[float], quaternion_wxyz: Sequence[float], t_ns: int | None = None
    ) -> None:
        """Log the vehicle pose (NED position m, FRD->NED quaternion) for Foxglove's 3D panel.

        Writes foxglove.PoseInFrame on ``/vehicle/pose`` (frame "map") and foxglove.FrameTransform
        "map" -> "base_link" on ``/tf``, both converted to ENU/FLU by :func:`ned_to_enu`.
        A pose with an unusable quaternion (zero, NaN) is skipped, not raised: logging must not
        crash the flight over an uninitialised estimator.
        """
        t = self.clock_ns() if t_ns is None else int(t_ns)
        try:
            (x, y, z), (qw, qx, qy, qz) = ned_to_enu(position_ned, quaternion_wxyz)
        except ValueError as e:
            _log.debug("pose not logged: %s", e)
            return
        stamp = _stamp(t)
        rot = Quaternion(x=qx, y=qy, z=qz, w=qw)
        pos = Vector3(x=x, y=y, z=z)
        self._write_proto(
            Topics.VEHICLE_POSE,
            PoseInFrame(timestamp=stamp, frame_id=MAP_FRAME, pose=Pose(position=pos, orientation=rot)),
            t,
        )
        self._write_proto(
            Topics.TF,
            FrameTransform(
                timestamp=stamp,
                parent_frame_id=MAP_FRAME,
                child_frame_id=BASE_FRAME,
                translation=pos,
                rotation=rot,
            ),
            t,
        )

    def location(self, lat: float, lon: float, alt: float, t_ns: int | None = None) -> None:
        """Log a GPS fix (deg, deg, altitude m as given) as foxglove.LocationFix on ``/vehicle/gps``."""
        t = self.clock_ns() if t_ns is None else int(t_ns)
        msg = LocationFix(
            timestamp=_stamp(t),
            frame_id=BASE_FRAME,
            latitude=float(lat),
            longitude=float(lon),
            altitude=float(alt),
            position_covariance_type=LocationFix.UNKNOWN,
        )
        self._write_proto(Topics.VEHICLE_GPS, msg, t)

    def event(
        self, kind: EventKind | str, text: str, level: str = "INFO", t_ns: int | None = None, **fields: Any
    ) -> None:
        """Log an event: the human-readable line as foxglove.Log on ``/events`` (Log panel), and
        ``{"kind", "level", "text", **fields}`` as JSON on ``/event`` (flightapp.logs.schema)."""
        t = self.clock_ns() if t_ns is None else int(t_ns)
        level_id = _LEVELS.get(level.upper(), Log.UNKNOWN)
        msg = Log(timestamp=_stamp(t), level=level_id, message=text, name="flightapp")
        self._write_proto(Topics.EVENTS, msg, t)
        self.json(Topics.EVENT, {"kind": str(kind), "level": _LEVEL_NAMES.get(level_id, "UNKNOWN"),
                                 "text": text, **fields}, t)

    def json(self, topic: str, obj: dict[str, Any], t_ns: int | None = None) -> None:
        """Log a dict on a JSON channel (schema "flightapp.<TopicName>", permissive).

        numpy arrays/scalars become lists/numbers and NaN/inf become null so the JSON stays strict.
        """
        t = self.clock_ns() if t_ns is None else int(t_ns)
        data = _dumps(obj)  # encode outside the lock: it is the expensive part
        with self._locked() as writer:
            if writer is None:
                return
            channel = self._json_channels.get(topic)
            if channel is None:
                name = _schema_name(topic)
                schema = _json.dumps(
                    {"title": name, "type": "object", "additionalProperties": True}
                ).encode()
                schema_id = writer.register_schema(name=name, encoding=SchemaEncoding.JSONSchema, data=schema)
                channel = writer.register_channel(topic, MessageEncoding.JSON, schema_id)
                self._json_channels[topic] = channel
            self._add(writer, channel, data, t)

    # ----------------------------------------------------------------- internals
    def _write_proto(self, topic: str, msg: Any, t: int) -> None:
        data = msg.SerializeToString()
        with self._locked() as writer:
            if writer is None:
                return
            channel = self._proto_channels.get(topic)
            if channel is None:
                type_name = type(msg).DESCRIPTOR.full_name
                schema_id = self._proto_schemas.get(type_name)
                if schema_id is None:
                    schema_id = register_schema(writer, type(msg))
                    self._proto_schemas[type_name] = schema_id
                channel = writer.register_channel(topic, MessageEncoding.Protobuf, schema_id)
                self._proto_channels[topic] = channel
            self._add(writer, channel, data, t)

    def _add(self, writer: Writer, channel: int, data: bytes, t: int) -> None:
        now = time.monotonic()
        if self._chunk_opened is None:
            self._chunk_opened = now
        writer.add_message(channel_id=channel, log_time=t, data=data, publish_time=t)
        if now - self._chunk_opened > MAX_CHUNK_AGE_S and hasattr(writer, "flush"):
            writer.flush()  # closes the open chunk and flushes the file (guarded: older mcap may lack it)
        pos = self._file.tell()
        if pos != self._file_pos:  # a chunk was completed: push it to the OS now
            self._file.flush()
            self._file_pos = pos
            self._chunk_opened = None

    def _locked(self) -> _Locked:
        return _Locked(self)

    def _fail(self, e: BaseException) -> None:
        if self._failed is None:
            self._failed = f"flight log {self._path} write failed: {e}"
            _log.error("%s; further log writes are dropped", self._failed)


class _Locked:
    """Context manager: hold the log lock, yield the writer (None if closed/failed), turn I/O
    errors into a recorded failure, and run a close deferred by a signal handler."""

    def __init__(self, log: FlightLog) -> None:
        self._log = log

    def __enter__(self) -> Writer | None:
        log = self._log
        log._lock.acquire()
        log._owner = threading.get_ident()
        if log._closed or log._failed is not None:
            return None
        return log._writer

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> bool:
        log = self._log
        suppress = False
        if isinstance(exc, OSError):
            log._fail(exc)  # disk full, closed file, ...: keep flying, stop logging
            suppress = True
        log._owner = None
        log._lock.release()
        if log._close_pending:
            log._close_pending = False
            log.close()
        return suppress
