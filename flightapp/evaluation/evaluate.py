"""`flightapp eval`: the paper's table (NE, SR, OSR, SPL for Full / Easy / Hard) in closed loop.

Each episode is the same mission code the app flies (runner, state machine, envelope) on the
in-process vehicle in lockstep, so it runs faster than real time and is deterministic for a seed.
Episodes run in parallel worker processes.
"""

from __future__ import annotations

import asyncio
import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from flightapp.common.workers import share_cores
from flightapp.evaluation.compare import paired_line, paired_rows
from flightapp.flight.runner import MissionRunner, RunnerConfig
from flightapp.policies.landing.checks import make_landing_check
from flightapp.sitl.episodes import (
    SPLIT_SEED_BASE,
    episode_scenario,
    lockstep_world,
    rough_target_for,
    scenario_area,
)
from flightapp.sitl.policies import make_sim_policy
from mission.metrics import EpisodeResult, aggregate
from mission.spec import MissionSpec, Thresholds, Timeouts
from sim.expert import expert_path, gt_path_length

DEFAULT_POLICIES = ("random", "fixed", "baseline", "freqnav-unrouted", "freqnav", "oracle")
# benchmark: every episode gets a rough target area (TravelUAV gives a direction prior at every step);
# scenario: only the hints the scenario itself has (an area, a compass word in the instruction, or none).
PRIOR_MODES = ("benchmark", "scenario")



@dataclass(frozen=True)
class EpisodeSpec:
    policy: str
    split: str
    index: int
    max_steps: int
    checkpoint: str | None
    prior: str = "benchmark"  # PRIOR_MODES
    stop_threshold: float = Thresholds.stop_threshold  # a mission file's thresholds.stop_threshold
    landing_check: str = "none"  # flightapp/policies/landing/checks.py LANDING_CHECKS


_POLICY_CACHE: dict[str, Any] = {}


def _policy(name: str, scenario, checkpoint: str | None):  # type: ignore[no-untyped-def]
    if name == "oracle":
        return make_sim_policy(name, scenario)
    key = f"{name}:{checkpoint}"
    if key not in _POLICY_CACHE:
        _POLICY_CACHE[key] = make_sim_policy(name, scenario, checkpoint)
    return _POLICY_CACHE[key]


def run_episode(ep: EpisodeSpec) -> dict[str, Any]:
    """Fly one episode in lockstep and return its metrics inputs (plain types, for pickling)."""
    scenario = episode_scenario(ep.split, ep.index)
    sitl = lockstep_world(scenario, seed=ep.index)
    world = sitl.world
    rough = (rough_target_for(scenario, SPLIT_SEED_BASE[ep.split] + ep.index) if ep.prior == "benchmark"
             else scenario_area(scenario))
    spec = MissionSpec(scenario.instruction, rough_target=rough, timeouts=Timeouts(max_steps=ep.max_steps),
                       thresholds=Thresholds(stop_threshold=ep.stop_threshold))
    policy = _policy(ep.policy, scenario, ep.checkpoint)
    runner = MissionRunner(sitl.vehicle, sitl.camera, policy, spec, log=None, config=RunnerConfig(fly_abort=False),
                           landing_check=make_landing_check(ep.landing_check))
    t0 = time.perf_counter()
    result = asyncio.run(runner.run())
    target = world.target
    assert target is not None  # evaluation scenarios always have a target
    tgt = (target.north, target.east, 0.0)
    stopped = bool(result.policy_stopped and result.landed)
    # The policy's own flight (takeoff and landing legs are the same for every policy and excluded, as
    # the GT path starts at cruise altitude over the start); a stop is scored where it touched down.
    nav = [tuple(float(x) for x in p) for p in result.nav_trajectory] or [tuple(float(x) for x in
                                                                              result.final_position_ned)]
    final = tuple(float(x) for x in result.final_position_ned) if stopped else nav[-1]
    gt = expert_path(scenario)
    landing_error = math.hypot(final[0] - tgt[0], final[1] - tgt[1]) if result.landed else None
    return {
        "policy": ep.policy, "split": ep.split, "index": ep.index,
        "stopped": stopped,
        "final_position": final,
        "trajectory": nav,
        "target_position": tgt,
        "gt_path_length_m": gt_path_length(scenario),
        "gt_end_position": tuple(float(x) for x in gt[-1]),
        "landing_error_m": landing_error,
        "reason": result.reason, "steps": result.steps, "wall_s": time.perf_counter() - t0,
        **({"flown": dict(policy.flown)} if hasattr(policy, "flown") else {}),  # freqnav-assisted: who flew
    }


def evaluate(policies: list[str], split: str, episodes: int, workers: int, max_steps: int,
             checkpoint: str | None = None, progress: bool = True, prior: str = "benchmark",
             start_index: int = 0, stop_threshold: float = Thresholds.stop_threshold,
             landing_check: str = "none") -> dict[str, Any]:
    """Run every policy on the same scenarios (episodes start_index .. start_index + episodes - 1);
    return the table rows and per-episode results."""
    jobs = [EpisodeSpec(p, split, i, max_steps, None if p == "oracle" else checkpoint, prior, stop_threshold,
                        landing_check)
            for i in range(start_index, start_index + episodes) for p in policies]
    done: list[dict[str, Any]] = []
    bar = _progress(len(jobs), progress)
    if workers <= 1:
        for job in jobs:
            done.append(run_episode(job))
            bar.update(1)
    else:
        with ProcessPoolExecutor(max_workers=workers, initializer=share_cores, initargs=(workers,)) as pool:
            futures = [pool.submit(run_episode, job) for job in jobs]
            for fut in as_completed(futures):
                done.append(fut.result())
                bar.update(1)
    bar.close()
    rows: dict[str, Any] = {}
    for p in policies:
        eps = [d for d in done if d["policy"] == p]
        results = [EpisodeResult(d["stopped"], d["final_position"], d["trajectory"], d["target_position"],
                                 d["gt_path_length_m"], d["gt_end_position"], d["landing_error_m"]) for d in eps]
        rows[p] = aggregate(results)
    report = {"split": split, "episodes": episodes, "start_index": start_index, "prior": prior,
              "stop_threshold": stop_threshold, "landing_check": landing_check, "rows": rows,
              "episodes_detail": sorted(({k: v for k, v in d.items() if k != "trajectory"} for d in done),
                                        key=lambda d: (d["policy"], d["index"]))}
    if len(policies) > 1:
        # The table's SRs differ by whole episodes; which differences are more than the episodes drawn.
        report["paired"] = paired_rows(report, "freqnav" if "freqnav" in policies else policies[0])
    return report


class _NoBar:
    def update(self, n: int) -> None:
        pass

    def close(self) -> None:
        pass


def _progress(total: int, enabled: bool):  # type: ignore[no-untyped-def]
    if not enabled:
        return _NoBar()
    try:
        from tqdm import tqdm  # deferred: optional ([train] extra); without it, no bar

        return tqdm(total=total, desc="episodes", unit="ep", file=sys.stderr)
    except ImportError:
        return _NoBar()


def format_table(report: dict[str, Any]) -> str:
    """The paper's table: one line per policy, NE / SR / OSR / SPL for Full, Easy and Hard."""
    first = report.get("start_index", 0)
    span = f" ({first}..{first + report['episodes'] - 1})" if first else ""
    head = f"split {report['split']}, {report['episodes']} episodes{span}, prior {report.get('prior', 'benchmark')}"
    if report.get("stop_threshold", Thresholds.stop_threshold) != Thresholds.stop_threshold:
        head += f", stop threshold {report['stop_threshold']}"
    if report.get("landing_check", "none") != "none":
        head += f", landing check {report['landing_check']}"
    cols = "policy            | " + " | ".join(f"{g:^27}" for g in ("Full", "Easy", "Hard")) + " | land err"
    sub = "                  | " + " | ".join("  NE    SR    OSR   SPL   n" for _ in range(3)) + " |    m"
    lines = [head, cols, sub, "-" * len(cols)]
    for name, row in report["rows"].items():
        cells = []
        for g in ("full", "easy", "hard"):
            r = row[g]
            if not r["n"]:
                cells.append(f"{'-':>27}")
            else:
                cells.append(f"{r['ne']:5.1f} {r['sr']:5.1f} {r['osr']:5.1f} {r['spl']:5.1f} {r['n']:3d}")
        le = row["full"].get("landing_error")
        lines.append(f"{name:17s} | " + " | ".join(cells) + f" | {le:6.1f}" if le is not None else
                     f"{name:17s} | " + " | ".join(cells) + " |      -")
    lines += [paired_line(name, pr) for name, pr in report.get("paired", {}).items()]
    return "\n".join(lines)


def run(policies: list[str], split: str, episodes: int, workers: int, max_steps: int, checkpoint: str | None,
        prior: str = "benchmark", start_index: int = 0, stop_threshold: float = Thresholds.stop_threshold,
        landing_check: str = "none", json_path: str | None = None) -> dict[str, Any]:
    """`evaluate`, then print the table and, given ``json_path``, write the report there as JSON."""
    report = evaluate(policies, split, episodes, workers, max_steps, checkpoint,
                      prior=prior, start_index=start_index, stop_threshold=stop_threshold,
                      landing_check=landing_check)
    print(format_table(report))
    if json_path:
        Path(json_path).write_text(json.dumps(report, indent=1))
    return report
