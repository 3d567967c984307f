"""`flightapp serve` and RemotePolicy on loopback: handshake, timing, batching, staleness, faults, security."""

from __future__ import annotations

import asyncio
import logging
import math
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import msgpack
import numpy as np
import pytest
from websockets.sync.client import connect

from flightapp.common.errors import UserError
from flightapp.policies.protocol import Observation, PolicyResult, PolicyUnavailable
from flightapp.serving import wire
from flightapp.serving.client import HandshakeError, RemotePolicy
from flightapp.serving.server import PerSessionServed, PolicyServer, ServerConfig
from mission.action import Waypoint
from mission.leads import Sighting
from mission.spec import DirectionPrior


class EchoServed:
    """A served model whose answer shows which vehicle and which request it answered: dx = the
    request's step, dz = the session's own counter (so mixing vehicles up in a batch shows)."""

    name = "echo"
    sha256 = "e" * 64
    needs_prior = False

    def __init__(self, delay_s: float = 0.0, slow_steps: frozenset[int] = frozenset()) -> None:
        self.delay_s = delay_s
        self.slow_steps = slow_steps
        self.batches: list[int] = []

    def new_session(self) -> dict[str, Any]:
        return {"n": 0}

    def reset(self, session: dict[str, Any], instruction: str) -> dict[str, Any]:
        return {"n": 0, "instruction": instruction}

    def predict_batch(self, items: list[tuple[Observation, Any]]) -> list[PolicyResult]:
        self.batches.append(len(items))
        if self.delay_s or any(o.step in self.slow_steps for o, _ in items):
            time.sleep(self.delay_s or 0.5)
        out = []
        for obs, session in items:
            session["n"] += 1
            # the places its mask would see: the step says which request they answer
            seen = (Sighting(float(obs.step), -1.0, 0.6, "front"),
                    Sighting(2.0, float(obs.step), 0.4, "down"))
            out.append(PolicyResult(Waypoint(float(obs.step), float(session["n"]), 0.0), 0.1, False,
                                    info={"instruction": session.get("instruction")}, sightings=seen))
        return out


@contextmanager
def running(model: Any, port: int = 0, **cfg: Any) -> Iterator[PolicyServer]:
    """The server on its own event loop in a thread, like `flightapp serve` in another process."""
    loop = asyncio.new_event_loop()
    server = PolicyServer(model, ServerConfig(port=port, **cfg))
    ready = threading.Event()

    def run() -> None:
        asyncio.set_event_loop(loop)
        server.port = loop.run_until_complete(server.start())  # type: ignore[attr-defined]
        ready.set()
        loop.run_forever()

    thread = threading.Thread(target=run, daemon=True)
    thread.start()
    assert ready.wait(10)
    try:
        yield server
    finally:
        asyncio.run_coroutine_threadsafe(server.close(), loop).result(10)
        loop.call_soon_threadsafe(loop.stop)
        thread.join(10)


def url(server: PolicyServer) -> str:
    return f"ws://127.0.0.1:{server.port}"  # type: ignore[attr-defined]


def obs(step: int = 3, capture: float | None = None) -> Observation:
    rng = np.random.default_rng(step)
    img = rng.integers(0, 255, (224, 224, 3), dtype=np.uint8)
    return Observation(step, float(step) if capture is None else capture, img, img.copy(), "land on the red truck",
                       DirectionPrior(0.3, "front-right", 120.0, False), np.array([1.0, 2.0, -20.0]),
                       np.array([0.5, 0.0, 0.0]), 0.1, 20.0)


def client(server: PolicyServer, **kw: Any) -> RemotePolicy:
    p = RemotePolicy(url(server), timeout_s=kw.pop("timeout_s", 2.0), **kw)
    p.connect()
    p.reset("land on the red truck")
    return p


def test_round_trip_with_handshake_and_timing() -> None:
    with running(PerSessionServed("fixed")) as server:
        p = client(server)
        assert p.name == "fixed" and p.server is not None and p.server["image_size"] == [224, 224]
        assert not p.needs_prior  # only a prior-trained model asks the app for a search pattern
        r = p.predict(obs())
        assert (r.waypoint.dx, r.waypoint.dz, r.waypoint.dyaw) == (4.0, 0.0, 0.0)
        remote = r.info["remote"]
        assert remote["seq"] == 1 and remote["rtt_s"] > 0 and remote["comm_s"] >= 0
        assert set(remote["server"]) == {"decode_s", "queue_s", "infer_s", "encode_s", "batch_size"}
        assert remote["rtt_s"] >= remote["server"]["infer_s"]
        assert server.health()["requests"] == 1
        p.close()


def test_freqnav_served_matches_the_local_policy() -> None:
    from flightapp.freqnav.policy import load_policy
    from flightapp.policies.registry import SHIPPED_CHECKPOINTS
    from flightapp.serving.server import FreqNavServed

    served = FreqNavServed(SHIPPED_CHECKPOINTS["freqnav"])
    local = load_policy(SHIPPED_CHECKPOINTS["freqnav"])
    local.reset("land on the red truck")
    with running(served) as server:
        p = client(server, want_heatmap=True)
        assert p.server["checkpoint_sha256"] == served.sha256 and len(served.sha256) == 64
        assert p.needs_prior and local.needs_prior  # FreqNav: the runner supplies a search pattern
        for step in range(3):
            o = obs(step)
            # the server sees the JPEG the wire carries: compare against the local policy on the same pixels
            from flightapp.common.jpeg import encode_jpeg
            from flightapp.serving.server import _decode_jpeg

            jo = Observation(**{**o.__dict__, "front": _decode_jpeg(encode_jpeg(o.front, 90), "f"),
                                "down": _decode_jpeg(encode_jpeg(o.down, 90), "d")})
            a, b = p.predict(o), local.predict(jo)
            assert np.allclose([a.waypoint.dx, a.waypoint.dz, a.waypoint.dyaw],
                               [b.waypoint.dx, b.waypoint.dz, b.waypoint.dyaw], atol=1e-4)
            assert a.bank == b.bank and abs(a.stop_prob - b.stop_prob) < 1e-5
            assert a.heatmap is not None and np.allclose(a.heatmap, b.heatmap, atol=1e-5)
            assert (a.sighting is None) == (b.sighting is None)  # the target mask's ground fix travels too
            if b.sighting is not None:
                assert a.sighting.view == b.sighting.view and abs(a.sighting.prob - b.sighting.prob) < 1e-5
                assert math.dist((a.sighting.north_m, a.sighting.east_m), (b.sighting.north_m, b.sighting.east_m)) < 1e-3
            assert len(a.sightings) == len(b.sightings)  # and every place it sees
            for x, y in zip(a.sightings, b.sightings):
                assert x.view == y.view and math.dist((x.north_m, x.east_m), (y.north_m, y.east_m)) < 1e-3


def test_a_late_reply_is_dropped_and_never_executed() -> None:
    model = EchoServed(slow_steps=frozenset({7}))
    with running(model) as server:
        p = client(server, timeout_s=0.2)
        with pytest.raises(PolicyUnavailable, match="no reply"):
            p.predict(obs(7))
        time.sleep(0.5)  # the late answer to step 7 is now waiting in the socket
        r = p.predict(obs(8))
        assert r.waypoint.dx == 8.0 and r.info["remote"]["seq"] == 2  # step 8's answer, not step 7's
        assert p.stale_dropped == 1


def test_requests_from_several_vehicles_are_batched_and_kept_apart() -> None:
    model = EchoServed(delay_s=0.05)
    with running(model) as server:
        clients = [client(server) for _ in range(4)]
        results: dict[int, list[PolicyResult]] = {i: [] for i in range(4)}

        def fly(i: int) -> None:
            for k in range(5):
                results[i].append(clients[i].predict(obs(100 * i + k)))

        threads = [threading.Thread(target=fly, args=(i,)) for i in range(4)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(30)
        assert max(model.batches) >= 2  # requests arriving together shared a forward pass
        for i in range(4):
            assert [r.waypoint.dx for r in results[i]] == [100.0 * i + k for k in range(5)]
            assert [r.waypoint.dz for r in results[i]] == [1.0, 2.0, 3.0, 4.0, 5.0]  # its own session
            assert [[(x.north_m, x.east_m, x.view) for x in r.sightings] for r in results[i]] == [
                [(100.0 * i + k, -1.0, "front"), (2.0, 100.0 * i + k, "down")] for k in range(5)]
        assert any(r.info["remote"]["server"]["batch_size"] >= 2 for rs in results.values() for r in rs)


def _raw(server: PolicyServer, frames: list[Any], token: str | None = None, hello: bool = True) -> list[Any]:
    """Send frames on a fresh raw connection; return the decoded replies (or 'closed')."""
    replies: list[Any] = []
    with connect(url(server), proxy=None, compression=None, max_size=None) as ws:
        if hello:
            ws.send(wire.encode("hello", client="test", **({"token": token} if token else {})))
            replies.append(wire.decode(ws.recv(timeout=5)))
        for f in frames:
            try:
                ws.send(f)
                replies.append(msgpack.unpackb(ws.recv(timeout=5)))
            except Exception:
                replies.append("closed")
                break
    return replies


def test_bad_requests_are_rejected_while_another_vehicle_keeps_flying(caplog: pytest.LogCaptureFixture) -> None:
    caplog.set_level(logging.WARNING, "flightapp.serve")
    with running(PerSessionServed("fixed"), max_message_bytes=256 * 1024) as server:
        good = client(server)
        good.predict(obs(0))
        bad_jpeg = wire.encode("infer", **{**_infer_fields(1), "front_jpeg": b"\xff\xd8garbage"})
        cases = {
            "not msgpack": b"\x00\x01\x02 definitely not msgpack \xc1",
            "text frame": "hello",
            "a list": msgpack.packb([1, 2, 3]),
            "unknown type": wire.encode("launch_missiles"),
            "missing field": wire.encode("infer", seq=1),
            "NaN state": wire.encode("infer", **{**_infer_fields(1), "yaw_rad": float("nan")}),
            "extra field": wire.encode("reset", instruction="x", pickle=b"cos\nsystem\n"),
            "undecodable image": bad_jpeg,
        }
        for what, frame in cases.items():
            replies = _raw(server, [frame, wire.encode("health")])
            assert replies[1]["type"] == "error" and not replies[1]["fatal"], (what, replies)
            assert replies[2]["type"] == "health_ok", what  # the same connection is still served
            assert good.predict(obs(1)).waypoint.dx == 4.0, what
        # oversized: the connection is closed, the server stays up
        big = wire.encode("reset", instruction="x" * 10) + b"\x00" * (512 * 1024)
        assert _raw(server, [big])[-1] == "closed"
        assert good.predict(obs(2)).waypoint.dx == 4.0
        # another protocol version: refused and closed
        old = msgpack.packb({"v": 99, "type": "hello", "client": "future"})
        replies = _raw(server, [old, wire.encode("health")], hello=False)
        assert replies[0]["fatal"] and "version" in replies[0]["error"] and replies[1] == "closed"
        assert good.predict(obs(3)).waypoint.dx == 4.0
        assert server.rejected >= len(cases) + 2
    logged = " ".join(r.getMessage() for r in caplog.records)
    assert "rejected" in logged and "size limit" in logged and "version" in logged


def _infer_fields(seq: int) -> dict[str, Any]:
    from flightapp.common.jpeg import encode_jpeg

    img = np.zeros((224, 224, 3), np.uint8)
    return {"seq": seq, "capture_time_s": 1.0, "front_jpeg": encode_jpeg(img), "down_jpeg": encode_jpeg(img),
            "instruction": "land", "prior": None, "position_ned": [0.0, 0.0, -10.0], "velocity_ned": [0.0, 0.0, 0.0],
            "yaw_rad": 0.0, "altitude_m": 10.0, "step": 0, "want_heatmap": False}


def test_a_token_is_required_when_set_and_off_loopback() -> None:
    with pytest.raises(UserError, match="token"):
        PolicyServer(PerSessionServed("fixed"), ServerConfig(host="0.0.0.0"))
    with running(PerSessionServed("fixed"), token="s3cret") as server:
        with pytest.raises(HandshakeError, match="unauthenticated"):
            RemotePolicy(url(server)).connect()
        with pytest.raises(HandshakeError, match="unauthenticated"):
            RemotePolicy(url(server), token="guess").connect()
        # an infer before hello is refused as well
        assert _raw(server, [wire.encode("infer", **_infer_fields(1))], hello=False)[0]["fatal"]
        ok = client(server, token="s3cret")
        assert ok.predict(obs()).waypoint.dx == 4.0


def test_handshake_mismatch_refuses_to_fly() -> None:
    with running(EchoServed()) as server:
        with pytest.raises(HandshakeError, match="expected"):
            RemotePolicy(url(server), expect_sha256="f" * 64).connect()
        with pytest.raises(UserError, match="cannot reach"):
            RemotePolicy("ws://127.0.0.1:1").connect()


def test_reconnects_with_backoff_when_the_server_returns() -> None:
    model = EchoServed()
    with running(model) as server:
        port = server.port  # type: ignore[attr-defined]
        p = client(server, timeout_s=0.5)
        p.backoff_s = (0.1, 0.4)
        assert p.predict(obs(1)).waypoint.dx == 1.0
    # the server is gone: every call says so at once (no hang), and retries are spaced out
    errors = []
    t0 = time.monotonic()
    while time.monotonic() - t0 < 1.0:
        with pytest.raises(PolicyUnavailable) as e:
            p.predict(obs(2))
        errors.append(str(e.value))
        time.sleep(0.02)
    assert any("lost" in m or "failed" in m for m in errors) and any("next reconnect" in m for m in errors)
    with running(model, port=port) as server:
        deadline = time.monotonic() + 5
        while True:
            try:
                r = p.predict(obs(3))
                break
            except PolicyUnavailable:
                assert time.monotonic() < deadline, "never reconnected"
                time.sleep(0.05)
        assert r.waypoint.dx == 3.0 and r.info["remote"]["reconnected"] and p.reconnects == 1
        assert r.info["instruction"] == "land on the red truck"  # the session was reset on reconnect
    with running(EchoServed(), port=port) as server:
        server.model.sha256 = "0" * 64  # another model behind the same address
        p._drop()
        p._next_try = 0.0
        with pytest.raises(PolicyUnavailable, match="another model"):
            p.predict(obs(4))


@pytest.mark.parametrize("args, message", [
    (["--host", "0.0.0.0"], "needs a shared token"),
    (["--checkpoint", "/nonexistent/ckpt"], "no such directory"),
    (["--policy", "oracle"], "cannot be served"),
    (["--port", "70000"], "argument --port: must be in 0..65535, got 70000"),
])
def test_serve_bad_input_is_one_line_and_exit_2(args: list[str], message: str) -> None:
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "flightapp.cli.main", "serve", *args], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and message in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_mission_refuses_to_fly_without_a_reachable_server(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import subprocess
    import sys

    proc = subprocess.run([sys.executable, "-m", "flightapp.cli.main", "mission", "land on the red truck", "--lockstep",
                           "--policy", "ws://127.0.0.1:1", "--log-dir", str(tmp_path)], capture_output=True, text=True,
                          timeout=120)
    assert proc.returncode == 2 and "cannot reach the policy server" in proc.stderr, proc.stderr
    assert not list(tmp_path.glob("*.mcap"))  # nothing flew, nothing was logged


def test_bench_remote_measures_both_paths(tmp_path) -> None:  # type: ignore[no-untyped-def]
    import json
    import subprocess
    import sys

    out = tmp_path / "bench.json"
    proc = subprocess.run([sys.executable, "-m", "flightapp.cli.main", "bench", "remote", "--steps", "3", "--vehicles", "2",
                           "--json", str(out)], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["local_p50_ms"] > 0 and res["remote_p50_ms"] > res["server_infer_p50_ms"] > 0
    assert res["transport_p50_ms"] > 0 and res["throughput_2_vehicles_rps"] > 0 and res["mean_batch_size"] >= 1


def test_the_dashboard_shows_where_a_remote_step_went() -> None:
    from flightapp.flight.runner import MissionRunner
    from flightapp.logs.monitor_link import build_snapshot
    from flightapp.logs.tui import policy_text
    from flightapp.sitl.camera import SimCameraSource
    from flightapp.sitl.inprocess_vehicle import InProcessVehicle
    from mission.spec import MissionSpec
    from sim.scenario import default_scenario
    from sim.vehicle import SimVehicle

    with running(EchoServed()) as server:
        p = client(server)
        result = p.predict(obs(4))
    sim = SimVehicle()
    runner = MissionRunner(InProcessVehicle(sim), SimCameraSource(default_scenario().world(), lambda: sim.pose_snapshot[:2]),
                           p, MissionSpec("land on the red truck"))
    runner.latest["result"] = result
    runner.latest["latency_s"] = 0.01
    snap = build_snapshot(runner, images=False)
    assert snap["policy"]["remote"]["rtt_s"] > 0 and snap["policy"]["remote"]["reconnects"] == 0
    text = policy_text(snap).plain
    assert "rtt" in text and "link" in text and "reconnects 0" in text
