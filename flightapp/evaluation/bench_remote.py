"""`flightapp bench remote`: what the air-ground split costs, measured side by side in one run.

* Overhead per step: the same FreqNav checkpoint asked locally and through `flightapp serve` on
  loopback (a separate process, as on a ground machine), alternating step by step on the same
  observations (two 224x224 camera-stub images). The difference of the p50s is the transport's cost
  (JPEG encode/decode, msgpack, websocket, two context switches); goal < 5 ms.
* Throughput: 1 vehicle vs 4 concurrent vehicles against one server (one model, batched requests).
"""

from __future__ import annotations

import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.common.net import free_port
from flightapp.policies.protocol import Observation
from flightapp.policies.registry import SHIPPED_CHECKPOINTS
from flightapp.serving.client import RemotePolicy
from mission.spec import DirectionPrior
from sim.camera import CameraRig
from sim.rotations import quat_from_euler
from sim.scenario import default_scenario

REPO = Path(__file__).resolve().parents[2]


def _observations(n: int) -> list[Any]:
    scenario = default_scenario()
    rig = CameraRig(scenario.world())
    out = []
    for i in range(n):
        pos = np.array([2.0 * i, 1.0 * i, -20.0])
        front, down = rig.render(pos, quat_from_euler(0.0, 0.0, 0.3))
        out.append(Observation(i, float(i), front, down, scenario.instruction,
                               DirectionPrior(0.4, "front-right", 150.0 - i, False), pos, np.array([3.0, 1.0, 0.0]),
                               0.3, 20.0))
    return out


def _p(xs: list[float], q: float) -> float:
    return float(np.percentile(np.array(xs), q)) if xs else float("nan")


def _start_server(port: int) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "flightapp.cli.main", "serve", "--port", str(port)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    line = proc.stdout.readline() if proc.stdout else ""
    if not line.startswith("serving"):
        proc.kill()
        raise UserError(f"policy server did not start: {(proc.stderr.read() if proc.stderr else '')[-300:]}")
    return proc


def bench_remote(steps: int = 40, vehicles: int = 4) -> dict[str, Any]:
    """Run the benchmark (prints as it goes) and return its figures."""
    from flightapp.freqnav.policy import load_policy  # deferred: torch

    obs = _observations(steps)
    local = load_policy(SHIPPED_CHECKPOINTS["freqnav"])
    local.reset(obs[0].instruction)
    port = free_port()
    server = _start_server(port)
    try:
        url = f"ws://127.0.0.1:{port}"
        remote = RemotePolicy(url, timeout_s=10.0)
        remote.connect()
        remote.reset(obs[0].instruction)
        for o in obs[:3]:  # warm both paths (allocator, kernels, TCP)
            local.predict(o)
            remote.predict(o)
        t_local, t_remote, server_s, comm_s = [], [], [], []
        for o in obs:
            t0 = time.perf_counter()
            local.predict(o)
            t_local.append(time.perf_counter() - t0)
            t0 = time.perf_counter()
            r = remote.predict(o)
            t_remote.append(time.perf_counter() - t0)
            rem = r.info["remote"]
            server_s.append(float(rem["server"]["infer_s"]))
            comm_s.append(float(rem["comm_s"]))
        overhead_ms = (statistics.median(t_remote) - statistics.median(t_local)) * 1e3
        # What the link itself costs per step: the remote step less the server's own model time
        # (JPEG encode + decode, msgpack, websocket, scheduling). On a shared CPU the server's
        # inference can differ from local inference by contention alone; this part cannot.
        transport = [tr - si for tr, si in zip(t_remote, server_s, strict=True)]
        transport_ms = statistics.median(transport) * 1e3
        res: dict[str, Any] = {
            "steps": steps,
            "local_p50_ms": _p(t_local, 50) * 1e3, "local_p95_ms": _p(t_local, 95) * 1e3,
            "remote_p50_ms": _p(t_remote, 50) * 1e3, "remote_p95_ms": _p(t_remote, 95) * 1e3,
            "server_infer_p50_ms": _p(server_s, 50) * 1e3, "comm_p50_ms": _p(comm_s, 50) * 1e3,
            "overhead_p50_ms": overhead_ms, "transport_p50_ms": transport_ms, "transport_p95_ms": _p(transport, 95) * 1e3,
            "overhead_goal_ms": 5.0, "overhead_goal_met": transport_ms < 5.0,
        }
        print(f"per step, FreqNav tiny, two 224x224 images, loopback ({steps} steps, alternating):")
        print(f"  local   p50 {res['local_p50_ms']:7.1f} ms  p95 {res['local_p95_ms']:7.1f} ms")
        print(f"  remote  p50 {res['remote_p50_ms']:7.1f} ms  p95 {res['remote_p95_ms']:7.1f} ms "
              f"(server inference p50 {res['server_infer_p50_ms']:.1f} ms, communication p50 {res['comm_p50_ms']:.1f} ms)")
        print(f"  remote p50 - local p50: {overhead_ms:.2f} ms per step (includes any CPU contention "
              "between the two processes)")
        print(f"  transport (remote step - server inference) p50 {transport_ms:.2f} ms, "
              f"p95 {res['transport_p95_ms']:.2f} ms (goal < 5 ms: {'met' if res['overhead_goal_met'] else 'NOT met'})")
        remote.close()
        res.update(_throughput(url, obs, vehicles))
    finally:
        server.terminate()
        server.wait(10)
    return res


def _throughput(url: str, obs: list[Any], vehicles: int) -> dict[str, Any]:
    def run(n_vehicles: int) -> tuple[float, list[int]]:
        clients = [RemotePolicy(url, timeout_s=30.0) for _ in range(n_vehicles)]
        for c in clients:
            c.connect()
            c.reset(obs[0].instruction)
        batches: list[int] = []
        barrier = threading.Barrier(n_vehicles + 1)

        def fly(c: RemotePolicy) -> None:
            barrier.wait()
            for o in obs:
                batches.append(int(c.predict(o).info["remote"]["server"]["batch_size"]))

        threads = [threading.Thread(target=fly, args=(c,)) for c in clients]
        for t in threads:
            t.start()
        barrier.wait()
        t0 = time.perf_counter()
        for t in threads:
            t.join()
        elapsed = time.perf_counter() - t0
        for c in clients:
            c.close()
        return n_vehicles * len(obs) / elapsed, batches

    one, _ = run(1)
    many, batches = run(vehicles)
    res = {"throughput_1_vehicle_rps": one, f"throughput_{vehicles}_vehicles_rps": many,
           "throughput_ratio": many / one, "mean_batch_size": float(np.mean(batches))}
    print(f"throughput, one server: 1 vehicle {one:.1f} req/s, {vehicles} vehicles {many:.1f} req/s "
          f"(x{many / one:.2f}, mean batch {res['mean_batch_size']:.2f}); each vehicle needs 1 req/s")
    return res
