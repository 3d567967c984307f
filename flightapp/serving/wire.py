"""The policy server's wire format: versioned msgpack maps over websocket binary frames.

Kept tiny and explicit, like openpi's: every message is a msgpack map with ``v`` (the protocol
version) and ``type``; images travel as JPEG bytes, arrays as raw little-endian float32 bytes with a
shape. Nothing is ever unpickled; ``decode`` checks every field's type and range against the schema
below and raises ``WireError`` (one line, safe to send back) for anything else.

Messages (client -> server):
  hello    {token?: str, client: str}
  reset    {instruction: str}                    start an episode (the server warms up for it)
  infer    {seq: int, capture_time_s: float, front_jpeg: bytes, down_jpeg: bytes, instruction: str,
            prior: [eta_rad, distance_m|None, label, inside_radius|None] | None, position_ned: [3], velocity_ned: [3],
            yaw_rad: float, altitude_m: float, step: int, want_heatmap: bool}
  health   {}                                    answered before and after the hello
server -> client:
  hello_ok {model: str, checkpoint_sha256: str, action_spec: {...}, image_size: [h, w], max_message_bytes,
            needs_prior?: bool (the model wants a direction prior every step: the app supplies a search pattern)}
  reset_ok {}
  result   {seq, capture_time_s, waypoint: [dx, dz, dyaw], stop_prob, grounded, confidence|None,
            bank|None, info: {...}, heatmap: {shape, data}|None,
            sighting?: [north_m, east_m, prob, view ("front"|"down")] (the target mask's ground fix),
            sightings?: [sighting, ...] (every place the mask sees the target, surest first; at most 16),
            timing: {decode_s, queue_s, infer_s, encode_s, batch_size}}
  health_ok {status: "ok", model, clients, requests, uptime_s}
  error    {error: str, seq?: int, fatal: bool}     fatal: the server closes the connection
"""

from __future__ import annotations

import math
from typing import Any

import msgpack
import numpy as np

PROTOCOL_VERSION = 1
MAX_MESSAGE_BYTES = 4 * 1024 * 1024  # two 224x224 JPEGs are ~30 KiB; 4 MiB leaves room for big cameras
MAX_TEXT = 512


class WireError(ValueError):
    """A message that does not follow the protocol (the text is safe to send back)."""


def encode(msg_type: str, **fields: Any) -> bytes:
    """One message as msgpack bytes (numpy scalars converted)."""
    return msgpack.packb({"v": PROTOCOL_VERSION, "type": msg_type, **_plain(fields)}, use_bin_type=True)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, np.ndarray):
        return _plain(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


def array_field(a: np.ndarray) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype="<f4")
    return {"shape": list(a.shape), "data": a.tobytes()}


def array_from_field(f: dict[str, Any]) -> np.ndarray:
    return np.frombuffer(f["data"], dtype="<f4").reshape(f["shape"]).copy()


# -- schema -------------------------------------------------------------------------------------
def _text(v: Any) -> bool:
    return isinstance(v, str) and len(v) <= MAX_TEXT


def _finite(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool) and -(2**62) < v < 2**62


def _vec3(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 3 and all(_finite(x) for x in v)


def _prior(v: Any) -> bool:
    return v is None or (isinstance(v, list) and len(v) == 4 and _finite(v[0])
                         and (v[1] is None or _finite(v[1])) and _text(v[2]) and (v[3] is None or _bool(v[3])))


def _jpeg(v: Any) -> bool:
    return isinstance(v, bytes) and len(v) > 4 and v[:2] == b"\xff\xd8"


def _array(v: Any) -> bool:
    if not (isinstance(v, dict) and set(v) == {"shape", "data"} and isinstance(v["data"], bytes)
            and isinstance(v["shape"], list) and 0 < len(v["shape"]) <= 4 and all(_int(s) and 0 <= s <= 4096
                                                                                   for s in v["shape"])):
        return False
    return int(np.prod(v["shape"])) * 4 == len(v["data"])


def _opt(check):  # type: ignore[no-untyped-def]
    return lambda v: v is None or check(v)


def _bool(v: Any) -> bool:
    return isinstance(v, bool)


def _dict(v: Any) -> bool:
    return isinstance(v, dict)


def _sighting(v: Any) -> bool:
    return (isinstance(v, list) and len(v) == 4 and all(_finite(x) for x in v[:3]) and 0.0 <= v[2] <= 1.0
            and v[3] in ("front", "down"))


def _sightings(v: Any) -> bool:
    return isinstance(v, list) and len(v) <= 16 and all(_sighting(x) for x in v)


def _size(v: Any) -> bool:
    return isinstance(v, list) and len(v) == 2 and all(_int(x) and 0 < x <= 4096 for x in v)


# Required fields per message type; optional ones are marked with a trailing "?".
SCHEMA: dict[str, dict[str, Any]] = {
    "hello": {"client": _text, "token?": _text},
    "reset": {"instruction": _text},
    "infer": {"seq": _int, "capture_time_s": _finite, "front_jpeg": _jpeg, "down_jpeg": _jpeg,
              "instruction": _text, "prior": _prior, "position_ned": _vec3, "velocity_ned": _vec3,
              "yaw_rad": _finite, "altitude_m": _finite, "step": _int, "want_heatmap": _bool},
    "health": {},
    "hello_ok": {"model": _text, "checkpoint_sha256": _text, "action_spec": _dict, "image_size": _size,
                 "max_message_bytes": _int, "needs_prior?": _bool},
    "reset_ok": {},
    "result": {"seq": _int, "capture_time_s": _finite, "waypoint": _vec3, "stop_prob": _finite,
               "grounded": _bool, "confidence": _opt(_finite), "bank": _opt(_int), "info": _dict,
               "heatmap": _opt(_array), "timing": _dict, "sighting?": _sighting,
               "sightings?": _sightings},
    "health_ok": {"status": _text, "model": _text, "clients": _int, "requests": _int, "uptime_s": _finite},
    "error": {"error": lambda v: isinstance(v, str), "seq?": _int, "fatal": _bool},
}


def decode(data: bytes | str, expect: set[str] | None = None, max_bytes: int = MAX_MESSAGE_BYTES) -> dict[str, Any]:
    """Parse and validate one message; raises WireError (never anything else) if it is not one."""
    if isinstance(data, str):
        raise WireError("text frame: the protocol uses binary msgpack frames")
    if len(data) > max_bytes:
        raise WireError(f"message of {len(data)} bytes is over the {max_bytes}-byte limit")
    try:
        msg = msgpack.unpackb(data, raw=False, strict_map_key=True, max_bin_len=max_bytes,
                              max_str_len=max_bytes, max_array_len=100_000, max_map_len=1_000)
    except Exception as e:  # msgpack raises several unrelated types for malformed input
        raise WireError(f"not a msgpack message ({type(e).__name__})") from None
    if not isinstance(msg, dict):
        raise WireError("a message must be a msgpack map")
    v = msg.get("v")
    if v != PROTOCOL_VERSION:
        raise WireError(f"protocol version {v!r} is not supported (this side speaks {PROTOCOL_VERSION})")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in SCHEMA:
        raise WireError(f"unknown message type {str(kind)[:40]!r}")
    if expect is not None and kind not in expect:
        raise WireError(f"unexpected {kind!r} message (expected {' or '.join(sorted(expect))})")
    fields = SCHEMA[kind]
    for key, check in fields.items():
        name, optional = key.rstrip("?"), key.endswith("?")
        if name not in msg:
            if optional:
                continue
            raise WireError(f"{kind}: missing field {name!r}")
        if not check(msg[name]):
            raise WireError(f"{kind}: bad value for {name!r}")
    known = {k.rstrip("?") for k in fields} | {"v", "type"}
    extra = [k for k in msg if k not in known]
    if extra:
        raise WireError(f"{kind}: unknown field {str(extra[0])[:40]!r}")
    return msg
