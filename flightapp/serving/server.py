"""`flightapp serve`: a policy server for the air-ground split (the vehicle streams, a ground machine infers).

Transport: websockets (binary frames) carrying the msgpack messages of flightapp/serving/wire.py, as openpi
serves its policies: one long-lived connection per vehicle, no per-request HTTP overhead, a
well-kept library, and a schema we can read and fuzz (gRPC would add code generation and a second
toolchain for no gain at one request per second). ``GET /healthz`` answers over plain HTTP too.

The event loop only moves bytes: JPEG decoding and inference run in one worker thread, so a slow
model never stalls other vehicles' handshakes or health checks. Requests that arrive together (up
to ``max_batch`` within ``batch_window_s``) go through the model as one batch. A bad request gets an
error reply and never takes the server down; oversized frames close that connection (websockets'
``max_size``); a missing or wrong token closes it. Everything rejected is logged.
"""

from __future__ import annotations

import asyncio
import hmac
import json
import logging
import signal
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from http import HTTPStatus
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from websockets.asyncio.server import serve as ws_serve
from websockets.exceptions import ConnectionClosed

from flightapp.common.errors import UserError
from flightapp.common.jpeg import decode_jpeg
from flightapp.common.net import is_loopback
from flightapp.policies.protocol import Observation, PolicyResult
from flightapp.policies.registry import SHIPPED_CHECKPOINTS, make_policy
from flightapp.serving import wire
from mission.action import DEFAULT_ACTION_SPEC
from mission.leads import Sighting
from mission.spec import DirectionPrior

log = logging.getLogger("flightapp.serve")
DEFAULT_PORT = 8765


class ServedModel(Protocol):
    """What the server needs from a policy: per-vehicle sessions and batched prediction."""

    name: str
    sha256: str
    needs_prior: bool  # told to clients: the app then supplies a search pattern when it has no area

    def new_session(self) -> Any: ...

    def reset(self, session: Any, instruction: str) -> Any: ...

    def predict_batch(self, items: list[tuple[Observation, Any]]) -> list[PolicyResult]: ...


class FreqNavServed:
    """One FreqNav model for every vehicle; a session is that vehicle's Episode (its last action)."""

    def __init__(self, checkpoint: Path, device: str = "cpu", name: str = "freqnav") -> None:
        # deferred (here and below): FreqNav needs torch; a server of the baseline does not
        from flightapp.freqnav.checkpoint import read_meta
        from flightapp.freqnav.policy import load_policy

        self.policy = load_policy(checkpoint, name=name, device=device)
        self.name = name
        self.sha256 = str(read_meta(checkpoint).get("sha256", ""))
        self.needs_prior = True

    def new_session(self) -> Any:
        from flightapp.freqnav.policy import Episode  # deferred: torch

        return Episode("")

    def reset(self, session: Any, instruction: str) -> Any:
        from flightapp.freqnav.policy import Episode  # deferred: torch

        self.policy.warm(instruction)
        return Episode(instruction)

    def predict_batch(self, items: list[tuple[Observation, Any]]) -> list[PolicyResult]:
        return self.policy.predict_batch(items)


class PerSessionServed:
    """Policies without a batched form (the classical baseline, freqnav-assisted): one instance per
    vehicle, in turn."""

    def __init__(self, name: str) -> None:
        self._make = lambda: make_policy(name)
        self._make()  # fail now, not at the first vehicle, if it cannot be built
        self.name = name
        self.sha256 = ""
        self.needs_prior = False  # these search by themselves

    def new_session(self) -> Any:
        return self._make()

    def reset(self, session: Any, instruction: str) -> Any:
        session.reset(instruction)
        return session

    def predict_batch(self, items: list[tuple[Observation, Any]]) -> list[PolicyResult]:
        return [policy.predict(obs) for obs, policy in items]


def load_served(policy: str, checkpoint: str | None, device: str) -> ServedModel:
    """The model to serve: a FreqNav checkpoint (default the shipped one) or a named policy."""
    from flightapp.freqnav.checkpoint import CheckpointError  # deferred: torch

    if policy in SHIPPED_CHECKPOINTS or checkpoint:
        path = Path(checkpoint) if checkpoint else SHIPPED_CHECKPOINTS[policy]
        try:
            return FreqNavServed(path, device, name=policy if policy in SHIPPED_CHECKPOINTS else "freqnav")
        except CheckpointError as e:
            raise UserError(str(e)) from None
    if policy == "oracle":
        raise UserError("the oracle reads the simulator's ground truth and cannot be served")
    return PerSessionServed(policy)


@dataclass
class ServerConfig:
    host: str = "127.0.0.1"
    port: int = DEFAULT_PORT
    token: str | None = None
    max_message_bytes: int = wire.MAX_MESSAGE_BYTES
    max_batch: int = 8
    batch_window_s: float = 0.003  # how long the first request waits for others to share its batch
    image_size: tuple[int, int] = (224, 224)




@dataclass
class _Job:
    peer: str
    session: Any
    msg: dict[str, Any]
    received: float
    future: asyncio.Future = field(repr=False)


class PolicyServer:
    """Serves one ServedModel to any number of vehicles; start() binds, then await serve_forever()."""

    def __init__(self, model: ServedModel, config: ServerConfig) -> None:
        if not is_loopback(config.host) and not config.token:
            raise UserError(f"listening on {config.host} needs a shared token (--token); "
                            "without one the server binds to loopback only")
        self.model = model
        self.config = config
        self.clients = 0
        self.requests = 0
        self.rejected = 0
        self._t0 = time.monotonic()
        self._queue: asyncio.Queue[_Job] | None = None
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="inference")
        self._server: Any = None
        self._batcher: asyncio.Task | None = None

    # -- lifecycle ------------------------------------------------------------------------------
    async def start(self) -> int:
        """Bind and start accepting; returns the bound port (useful with port 0)."""
        self._queue = asyncio.Queue()
        self._batcher = asyncio.create_task(self._batch_loop())
        self._server = await ws_serve(self._handle, self.config.host, self.config.port,
                                   max_size=self.config.max_message_bytes, compression=None,
                                   process_request=self._http, ping_interval=5, ping_timeout=10)
        return int(self._server.sockets[0].getsockname()[1])

    async def serve_forever(self) -> None:
        assert self._server is not None, "start() first"
        await self._server.serve_forever()

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            await self._server.wait_closed()
        if self._batcher is not None:
            self._batcher.cancel()
        self._pool.shutdown(wait=False, cancel_futures=True)

    def health(self) -> dict[str, Any]:
        return {"status": "ok", "model": self.model.name, "clients": self.clients, "requests": self.requests,
                "uptime_s": round(time.monotonic() - self._t0, 3)}

    def _http(self, connection: Any, request: Any) -> Any:
        if request.path == "/healthz":
            return connection.respond(HTTPStatus.OK, json.dumps(self.health()) + "\n")
        return None  # anything else must be a websocket upgrade

    # -- one connection -------------------------------------------------------------------------
    async def _handle(self, ws: Any) -> None:
        peer = "%s:%s" % tuple(ws.remote_address[:2])
        hello = False
        session = self.model.new_session()
        self.clients += 1
        try:
            async for raw in ws:
                try:
                    msg = wire.decode(raw, max_bytes=self.config.max_message_bytes)
                except wire.WireError as e:
                    self._reject(peer, str(e))
                    # A wrong version cannot be talked to at all; other garbage gets a reply.
                    fatal = "protocol version" in str(e)
                    await ws.send(wire.encode("error", error=str(e), fatal=fatal))
                    if fatal:
                        await ws.close(1002, "protocol version")
                        return
                    continue
                kind = msg["type"]
                if kind == "health":
                    await ws.send(wire.encode("health_ok", **self.health()))
                elif not hello:
                    if kind != "hello":
                        await self._fatal(ws, peer, "say hello first")
                        return
                    if self.config.token and not hmac.compare_digest(str(msg.get("token", "")), self.config.token):
                        await self._fatal(ws, peer, "unauthenticated: missing or wrong token")
                        return
                    hello = True
                    log.info("%s: hello from %s", peer, msg["client"])
                    await ws.send(wire.encode(
                        "hello_ok", model=self.model.name, checkpoint_sha256=self.model.sha256,
                        action_spec=asdict(DEFAULT_ACTION_SPEC), image_size=list(self.config.image_size),
                        max_message_bytes=self.config.max_message_bytes, needs_prior=self.model.needs_prior))
                elif kind == "reset":
                    loop = asyncio.get_running_loop()
                    try:
                        session = await loop.run_in_executor(self._pool, self.model.reset, session,
                                                             msg["instruction"])
                        await ws.send(wire.encode("reset_ok"))
                    except Exception as e:  # a bad instruction must not kill the server
                        self._reject(peer, f"reset failed: {type(e).__name__}: {e}")
                        await ws.send(wire.encode("error", error=f"reset failed: {e}", fatal=False))
                elif kind == "infer":
                    await ws.send(await self._infer(peer, session, msg))
                else:
                    self._reject(peer, f"unexpected {kind!r} message")
                    await ws.send(wire.encode("error", error=f"unexpected {kind!r} message", fatal=False))
        except ConnectionClosed as e:
            if e.rcvd is not None and e.rcvd.code == 1009 or e.sent is not None and e.sent.code == 1009:
                self._reject(peer, "message over the size limit: connection closed")
        finally:
            self.clients -= 1

    async def _fatal(self, ws: Any, peer: str, why: str) -> None:
        self._reject(peer, why)
        await ws.send(wire.encode("error", error=why, fatal=True))
        await ws.close(1008, why[:100])

    def _reject(self, peer: str, why: str) -> None:
        self.rejected += 1
        log.warning("%s: rejected: %s", peer, why)

    async def _infer(self, peer: str, session: Any, msg: dict[str, Any]) -> bytes:
        assert self._queue is not None
        fut: asyncio.Future = asyncio.get_running_loop().create_future()
        await self._queue.put(_Job(peer, session, msg, time.perf_counter(), fut))
        return await fut

    # -- batching -------------------------------------------------------------------------------
    async def _batch_loop(self) -> None:
        assert self._queue is not None
        loop = asyncio.get_running_loop()
        while True:
            jobs = [await self._queue.get()]
            # Wait for company only when there is someone to wait for: a lone vehicle pays no latency.
            window = self.config.batch_window_s if self.clients > 1 else 0.0
            deadline = loop.time() + window
            while len(jobs) < self.config.max_batch:
                remaining = deadline - loop.time()
                try:
                    jobs.append(self._queue.get_nowait() if remaining <= 0 else
                                await asyncio.wait_for(self._queue.get(), remaining))
                except (asyncio.QueueEmpty, TimeoutError):
                    break
            replies = await loop.run_in_executor(self._pool, self._run_batch, jobs)
            for job, reply in zip(jobs, replies, strict=True):
                if not job.future.done():
                    job.future.set_result(reply)

    def _run_batch(self, jobs: list[_Job]) -> list[bytes]:
        """In the inference thread: decode, one batched forward pass, encode; one reply per job."""
        start = time.perf_counter()
        replies: list[bytes | None] = [None] * len(jobs)
        items: list[tuple[Observation, Any]] = []
        index: list[int] = []
        decode_s: dict[int, float] = {}
        for i, job in enumerate(jobs):
            t = time.perf_counter()
            try:
                items.append((_observation(job.msg), job.session))
                index.append(i)
            except wire.WireError as e:
                self._reject(job.peer, str(e))
                replies[i] = wire.encode("error", error=str(e), seq=job.msg["seq"], fatal=False)
            decode_s[i] = time.perf_counter() - t
        t_infer = time.perf_counter()
        try:
            results = self.model.predict_batch(items) if items else []
        except Exception as e:  # never die on a request: report it to each vehicle in the batch
            log.exception("inference failed")
            results = []
            for i in index:
                replies[i] = wire.encode("error", error=f"inference failed: {type(e).__name__}: {e}",
                                         seq=jobs[i].msg["seq"], fatal=False)
            index = []
        infer_s = time.perf_counter() - t_infer
        for i, res in zip(index, results, strict=True):
            t = time.perf_counter()
            msg = jobs[i].msg
            timing = {"decode_s": decode_s[i], "queue_s": start - jobs[i].received, "infer_s": infer_s,
                      "batch_size": len(items)}
            body = _result_fields(res, msg["want_heatmap"])
            timing["encode_s"] = time.perf_counter() - t
            replies[i] = wire.encode("result", seq=msg["seq"], capture_time_s=msg["capture_time_s"],
                                     timing=timing, **body)
            self.requests += 1
        assert all(r is not None for r in replies)
        return replies  # type: ignore[return-value]


def _decode_jpeg(buf: bytes, what: str) -> np.ndarray:
    rgb = decode_jpeg(buf)
    if rgb is None or rgb.ndim != 3:
        raise wire.WireError(f"infer: {what} is not a decodable JPEG")
    return rgb


def _observation(msg: dict[str, Any]) -> Observation:
    p = msg["prior"]
    prior = None if p is None else DirectionPrior(eta_rad=float(p[0]), label=p[2], distance_m=p[1],
                                                 inside_radius=p[3])
    return Observation(msg["step"], msg["capture_time_s"], _decode_jpeg(msg["front_jpeg"], "front_jpeg"),
                       _decode_jpeg(msg["down_jpeg"], "down_jpeg"), msg["instruction"], prior,
                       np.array(msg["position_ned"], float), np.array(msg["velocity_ned"], float),
                       float(msg["yaw_rad"]), float(msg["altitude_m"]))


def _jsonable(v: Any) -> Any:
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if isinstance(v, (np.generic,)):
        return v.item()
    if isinstance(v, (str, int, float, bool)) or v is None:
        return v
    return str(v)


def _result_fields(res: PolicyResult, want_heatmap: bool) -> dict[str, Any]:
    wp, s = res.waypoint, res.sighting
    return {"waypoint": [float(wp.dx), float(wp.dz), float(wp.dyaw)], "stop_prob": float(res.stop_prob),
            "grounded": bool(res.grounded), "confidence": None if res.confidence is None else float(res.confidence),
            "bank": None if res.bank is None else int(res.bank), "info": _jsonable(res.info),
            "heatmap": wire.array_field(res.heatmap) if want_heatmap and res.heatmap is not None else None,
            **({} if s is None else {"sighting": _sighting_field(s)}),
            **({"sightings": [_sighting_field(x) for x in res.sightings]} if res.sightings else {})}


def _sighting_field(s: Sighting) -> list[Any]:
    return [float(s.north_m), float(s.east_m), float(s.prob), s.view]


def serve(policy: str, checkpoint: str | None, device: str, config: ServerConfig) -> int:
    """Load the policy and serve it until SIGINT or SIGTERM."""
    model = load_served(policy, checkpoint, device)
    return asyncio.run(_serve(model, config))


async def _serve(model: ServedModel, config: ServerConfig) -> int:
    server = PolicyServer(model, config)
    try:
        port = await server.start()
    except OSError as e:
        raise UserError(f"cannot listen on {config.host}:{config.port}: {e.strerror}") from None
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    sha = model.sha256[:12] or "-"
    print(f"serving {model.name} (sha256 {sha}) on ws://{config.host}:{port} ; health http://{config.host}:{port}/healthz",
          flush=True)
    await stop.wait()
    await server.close()
    return 0
