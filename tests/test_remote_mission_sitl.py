"""The air-ground split end to end: `flightapp mission --policy ws://...` against `flightapp serve`,
flying the embedded SITL through MAVSDK, with the server killed mid-flight."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

from flightapp.logs.reader import inspect, read_events, read_messages
from flightapp.logs.schema import EventKind

pytestmark = [pytest.mark.sitl, pytest.mark.flaky(reruns=1)]

REPO = Path(__file__).resolve().parents[1]
ENV = {**os.environ, "PYTHONUNBUFFERED": "1"}
NO_PROXY = urllib.request.build_opener(urllib.request.ProxyHandler({}))


def serve(port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "serve", "--policy", "baseline", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)
    line = proc.stdout.readline() if proc.stdout else ""
    assert line.startswith("serving baseline"), line + (proc.stderr.read() if proc.stderr else "")
    return proc


def health(port: int) -> dict:
    with NO_PROXY.open(f"http://127.0.0.1:{port}/healthz", timeout=2) as r:
        return json.loads(r.read())


def wait_requests(port: int, n: int, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while health(port)["requests"] < n:
        assert time.monotonic() < deadline, f"the mission never made {n} requests"
        time.sleep(0.2)


def mission(port: int, log_dir: Path, yield_s: float | None = None) -> subprocess.Popen[str]:
    extra = []
    if yield_s is not None:  # the configurable time without answers before the app yields
        spec = log_dir / "mission.toml"
        spec.write_text(f'instruction = "land on the red truck"\n[timeouts]\npolicy_yield_s = {yield_s}\n')
        extra = ["--mission", str(spec)]
    return subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "mission", "land on the red truck", "--policy",
                             f"ws://127.0.0.1:{port}", "--speed", "4", "--json", "--log-dir", str(log_dir), *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO, env=ENV)


def outputs(log: Path) -> list[dict]:
    return [m.data for m in read_messages(log, ["/policy/output"])]


def test_server_killed_mid_flight_hover_then_reconnect_and_land(tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    port = free_port("tcp")
    server = serve(port)
    # At x4 the server's ~2 s outage plus its restart is ~20 mission seconds: allow 60 before yielding.
    app = mission(port, tmp_path, yield_s=60.0)
    try:
        wait_requests(port, 12, 120)
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        time.sleep(1.5)  # the vehicle hovers on its own for a while
        server = serve(port)
        out_s, err = app.communicate(timeout=360)
    finally:
        app.kill()
        server.kill()
    assert app.returncode == 0, out_s[-1500:] + err[-1500:]  # the outcome JSON says why a flight failed
    out = json.loads(out_s)
    assert out["success"] and out["distance_to_target_m"] <= 20.0, out
    log = Path(out["log_path"])
    assert inspect(log).finalised
    outs = outputs(log)
    missed = [o for o in outs if not o["answered"]]
    assert missed, "the outage never showed"
    answered = [o for o in outs if o["answered"]]
    assert all(o["info"]["remote"]["rtt_s"] > 0 and "infer_s" in o["info"]["remote"]["server"] for o in answered)
    assert any(o["info"]["remote"]["reconnected"] for o in answered)
    assert max(o["info"]["remote"]["reconnects"] for o in answered) == 1
    # while the server was away the app sent only zero setpoints (hover), never a stale waypoint
    msgs = list(read_messages(log, ["/setpoint", "/policy/output"]))
    first_miss = next(i for i, m in enumerate(msgs) if m.topic == "/policy/output" and not m.data["answered"])
    back = next(i for i in range(first_miss, len(msgs)) if msgs[i].topic == "/policy/output" and msgs[i].data["answered"])
    during = [m.data["sent"] for m in msgs[first_miss:back] if m.topic == "/setpoint"]
    assert during and all(np.allclose(list(sp.values()), 0.0) for sp in during)
    assert any(e.kind == EventKind.POLICY_UNAVAILABLE for e in read_events(log))


def test_server_gone_for_good_the_app_yields_to_the_operator(tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    port = free_port("tcp")
    server = serve(port)
    app = mission(port, tmp_path)
    try:
        wait_requests(port, 6, 120)
        server.send_signal(signal.SIGKILL)
        server.wait(10)
        killed = time.monotonic()
        out_s, err = app.communicate(timeout=120)
        ended = time.monotonic()
    finally:
        app.kill()
        server.kill()
    out = json.loads(out_s)
    assert app.returncode == 1 and not out["success"], (out, err[-2000:])
    log = Path(out["log_path"])
    transitions = [m.data for m in read_messages(log, ["/mission/transition"])]
    takeover = [t for t in transitions if t["to"] == "takeover"]
    assert takeover and takeover[0]["reason"] == "policy silent", transitions
    assert ended - killed < 30.0  # yielded within the policy_yield_s budget plus the hover-first grace
    assert inspect(log).finalised
