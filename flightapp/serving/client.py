"""RemotePolicy: the Policy protocol over the network, for `flightapp mission --policy ws://HOST:PORT`.

The vehicle side of the air-ground split. Each predict() sends both camera images (JPEG), the
instruction, the direction prior and the state with a sequence number and the capture time, and
waits at most ``timeout_s`` for the reply with that sequence number. Replies to older requests
(late ones, after a timeout) are dropped, never executed. A lost connection is retried with bounded
exponential backoff, re-handshaking (the server keeps its model loaded); until it is back every
call raises PolicyUnavailable, which the runner treats as a missed deadline: hover, ask again, and
yield to the operator after the mission's ``policy_yield_s``.

Runs on a plain (blocking) websockets client: the runner calls predict() from a worker thread, one
call at a time, so there is nothing to gain from a second event loop.
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict
from typing import Any

from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect as ws_connect

from flightapp.common.errors import UserError
from flightapp.common.jpeg import encode_jpeg
from flightapp.policies.protocol import Observation, PolicyResult, PolicyUnavailable
from flightapp.serving import wire
from mission.action import DEFAULT_ACTION_SPEC, Waypoint
from mission.leads import Sighting

RESET_TIMEOUT_S = 60.0  # the server warms its model up for a new instruction (seconds on a CPU)
JPEG_QUALITY = 90  # what the FreqNav checkpoints were trained on


class HandshakeError(UserError):
    """The server speaks another protocol or serves an incompatible model: refuse to fly."""


class RemotePolicy:
    """A client of `flightapp serve`; ``connect()`` first (it raises UserError on a bad server)."""

    def __init__(self, url: str, token: str | None = None, timeout_s: float = 0.8,
                 connect_timeout_s: float = 5.0, backoff_s: tuple[float, float] = (0.25, 2.0),
                 expect_sha256: str | None = None, want_heatmap: bool = True) -> None:
        self.url = url
        self.name = "remote"
        self.needs_prior = False  # set from the server's handshake
        self.token = token
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.backoff_s = backoff_s
        self.expect_sha256 = expect_sha256
        self.want_heatmap = want_heatmap
        self.server: dict[str, Any] | None = None  # the first hello_ok
        self.reconnects = 0
        self.stale_dropped = 0
        self._ws: Any = None
        self._seq = 0
        self._instruction = ""
        self._backoff = backoff_s[0]
        self._next_try = 0.0
        self._just_reconnected = False

    # -- connection -----------------------------------------------------------------------------
    def connect(self) -> dict[str, Any]:
        """Connect and handshake; raises UserError (one line) if the server is unreachable or unfit."""
        try:
            return self._open(self.connect_timeout_s)
        except HandshakeError:
            raise
        except Exception as e:  # OSError, timeouts, bad replies, and websockets' own handshake failures
            raise UserError(f"cannot reach the policy server {self.url}: {_why(e)}") from None

    def _open(self, timeout_s: float) -> dict[str, Any]:
        ws = ws_connect(self.url, open_timeout=timeout_s, compression=None, proxy=None,
                     max_size=wire.MAX_MESSAGE_BYTES, ping_interval=5, ping_timeout=10, close_timeout=1,
                     legacy=True)  # a plain connection object that outlives this call
        try:
            ws.send(wire.encode("hello", client="flightapp", **({"token": self.token} if self.token else {})))
            reply = wire.decode(ws.recv(timeout=timeout_s), expect={"hello_ok", "error"})
            if reply["type"] == "error":
                raise HandshakeError(f"policy server {self.url} refused: {reply['error']}")
            self._check(reply)
        except BaseException:
            ws.close()
            raise
        if self.server is None:
            self.server = reply
            self.name = reply["model"]
            self.needs_prior = bool(reply.get("needs_prior", False))
        self._ws = ws
        return reply

    def _check(self, hello: dict[str, Any]) -> None:
        mine = asdict(DEFAULT_ACTION_SPEC)
        theirs = hello["action_spec"]
        if set(theirs) != set(mine) or any(not _close(theirs[k], mine[k]) for k in mine):
            raise HandshakeError(f"policy server {self.url} uses another action spec ({theirs}); refusing to fly")
        if hello["image_size"] != [224, 224]:
            raise HandshakeError(f"policy server {self.url} wants {hello['image_size']} images; this app sends 224x224")
        sha = hello["checkpoint_sha256"]
        if self.expect_sha256 and sha != self.expect_sha256:
            raise HandshakeError(f"policy server {self.url} serves checkpoint {sha[:12] or '?'}, "
                                 f"not the expected {self.expect_sha256[:12]}; refusing to fly")
        if self.server is not None and (hello["model"], sha) != (self.server["model"],
                                                                 self.server["checkpoint_sha256"]):
            raise HandshakeError(f"policy server {self.url} came back with another model "
                                 f"({hello['model']} {sha[:12]}); refusing to fly with it")

    def _drop(self) -> None:
        if self._ws is not None:
            try:
                self._ws.close()
            except Exception:
                pass
        self._ws = None
        self._next_try = time.monotonic() + self._backoff
        self._backoff = min(self._backoff * 2, self.backoff_s[1])

    def _ensure(self) -> None:
        if self._ws is not None:
            return
        wait = self._next_try - time.monotonic()
        if wait > 0:
            raise PolicyUnavailable(f"policy server {self.url} down; next reconnect in {wait:.1f} s")
        try:
            self._open(min(self.connect_timeout_s, max(self.timeout_s, 0.5)))
            self._request_reset(self._instruction, min(RESET_TIMEOUT_S, 10.0))
        except HandshakeError as e:
            self._drop()
            raise PolicyUnavailable(str(e)) from None
        except Exception as e:
            self._drop()
            raise PolicyUnavailable(f"reconnect to {self.url} failed: {_why(e)}") from None
        self.reconnects += 1
        self._backoff = self.backoff_s[0]
        self._just_reconnected = True

    def close(self) -> None:
        if self._ws is not None:
            self._ws.close()
            self._ws = None

    # -- the Policy protocol --------------------------------------------------------------------
    def reset(self, instruction: str) -> None:
        self._instruction = instruction
        if self._ws is None:
            self.connect()
        try:
            self._request_reset(instruction, RESET_TIMEOUT_S)
        except (OSError, TimeoutError, wire.WireError) as e:
            raise UserError(f"policy server {self.url}: reset failed: {_why(e)}") from None

    def _request_reset(self, instruction: str, timeout_s: float) -> None:
        self._ws.send(wire.encode("reset", instruction=instruction))
        deadline = time.monotonic() + timeout_s
        while True:
            reply = wire.decode(self._ws.recv(timeout=max(0.0, deadline - time.monotonic())))
            if reply["type"] == "reset_ok":
                return
            if reply["type"] == "error" and "seq" not in reply:
                raise wire.WireError(reply["error"])
            # a late result from before a reconnect or a timeout: not ours any more

    def predict(self, obs: Observation) -> PolicyResult:
        self._ensure()
        self._seq += 1
        seq = self._seq
        t0 = time.perf_counter()
        request = wire.encode(
            "infer", seq=seq, capture_time_s=float(obs.capture_time_s), front_jpeg=encode_jpeg(obs.front, JPEG_QUALITY),
            down_jpeg=encode_jpeg(obs.down, JPEG_QUALITY), instruction=obs.instruction or self._instruction,
            prior=None if obs.prior is None else [float(obs.prior.eta_rad), obs.prior.distance_m, obs.prior.label,
                                                  obs.prior.inside_radius],
            position_ned=[float(x) for x in obs.position_ned], velocity_ned=[float(x) for x in obs.velocity_ned],
            yaw_rad=float(obs.yaw_rad), altitude_m=float(obs.altitude_m), step=int(obs.step),
            want_heatmap=self.want_heatmap)
        t_sent = time.perf_counter()
        deadline = time.monotonic() + self.timeout_s
        try:
            self._ws.send(request)
            while True:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise TimeoutError
                reply = wire.decode(self._ws.recv(timeout=remaining))
                if reply["type"] == "result" and reply["seq"] == seq and reply["capture_time_s"] == obs.capture_time_s:
                    break
                if reply["type"] == "error" and reply.get("seq") in (seq, None):
                    if reply["fatal"]:
                        self._drop()
                    raise PolicyUnavailable(f"policy server error: {reply['error']}")
                self.stale_dropped += 1  # an older request's answer: never executed
        except TimeoutError:
            raise PolicyUnavailable(f"no reply from {self.url} within {self.timeout_s:.2f} s (seq {seq})") from None
        except (ConnectionClosed, OSError) as e:
            self._drop()
            raise PolicyUnavailable(f"policy server connection lost: {_why(e)}") from None
        except wire.WireError as e:
            raise PolicyUnavailable(f"bad reply from the policy server: {e}") from None
        rtt = time.perf_counter() - t_sent
        timing = reply["timing"]
        server_s = sum(float(timing.get(k, 0.0)) for k in ("decode_s", "queue_s", "infer_s", "encode_s"))
        remote = {"url": self.url, "seq": seq, "rtt_s": rtt, "encode_s": t_sent - t0, "comm_s": max(0.0, rtt - server_s),
                  "server": timing, "reconnects": self.reconnects, "stale_dropped": self.stale_dropped,
                  "reconnected": self._just_reconnected}
        self._just_reconnected = False
        heat, seen = reply["heatmap"], reply.get("sighting")
        dx, dz, dyaw = reply["waypoint"]
        return PolicyResult(Waypoint(float(dx), float(dz), float(dyaw)), float(reply["stop_prob"]),
                            bool(reply["grounded"]), confidence=reply["confidence"], bank=reply["bank"],
                            heatmap=None if heat is None else wire.array_from_field(heat),
                            info={**reply["info"], "remote": remote},
                            sighting=None if seen is None else _sighting(seen),
                            sightings=tuple(_sighting(x) for x in reply.get("sightings", ())))


def _sighting(v: list[Any]) -> Sighting:
    return Sighting(float(v[0]), float(v[1]), float(v[2]), str(v[3]))


def _close(a: Any, b: Any) -> bool:
    return isinstance(a, (int, float)) and isinstance(b, (int, float)) and math.isclose(a, b, rel_tol=1e-9)


def _why(e: BaseException) -> str:
    text = str(e).splitlines()[0] if str(e) else type(e).__name__
    return text[:200]
