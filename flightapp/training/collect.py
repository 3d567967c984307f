"""`flightapp collect`: demonstrations from the oracle expert, with noise injection and DAgger-style
on-policy corrections, written as documented shards for `flightapp train`.

Episodes are kinematic rollouts in the policy's own action space (mission/action.py): each step the
two cameras are rendered at the current pose (with a little roll/pitch jitter, as a real vehicle
tilts while it flies), the expert labels the state (waypoint, stop), and the executed action is the
expert's, a noise-perturbed one, or the learner's (DAgger) — so the data covers the states a
policy drifts into, each labelled with the expert's correction.

On-disk format (one directory): `meta.json` (format version, split, counts, the collection command)
and shards `shard-NNNNN.npz` (numpy, no pickle) with, for N samples:
  front_jpeg, down_jpeg   uint8 concatenated JPEG bytes; *_offsets int64 (N+1) byte offsets
  instruction             <U160 (N,)        the target description
  state                   float32 (N, 6)    Observation.state_vector()
  history                 float32 (N, 7)    freqnav.inputs.history_vector(prior, previous action)
  action                  float32 (N, 3)    expert waypoint <dx m, dz m, dyaw rad>
  stop                    float32 (N,)      1 where the expert stops
  heatmap                 float32 (N, 16, 8) target of the ground point under the expert's position
                                             h_g = 3 steps ahead, projected onto the stacked views
  target_visible          float32 (N,)      target pixels visible in either view
  target_distance         float32 (N,)      horizontal distance to the target, m (inf: no target);
                                             optional (older shards lack it)
  target_mask             float32 (N, 16, 8) 1 where a cell of the stacked views (front on top, 8x8
                                             cells of 28 px each) shows the target; optional (older
                                             shards lack it)
  pair_cells              uint64 (N, 16, 8)  per cell, bit referents.pair_bit(colour, category) set
                                             where an object of that pair is visible; optional
  episode, step           int32 (N,)
"""

from __future__ import annotations

import json
import math
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.common.jpeg import encode_jpeg
from flightapp.common.workers import share_cores
from flightapp.freqnav.config import tiny
from flightapp.policies.protocol import Observation
from flightapp.sitl.episodes import MAX_EVAL_EPISODES, SPLIT_SEED_BASE, rough_target_for, scenario_area
from flightapp.training.referents import pair_cells_grid
from mission.action import DEFAULT_ACTION_SPEC, Waypoint, waypoint_endpoint
from mission.search import SearchPlan, parse_compass
from mission.spec import direction_prior
from sim.camera import CameraRig, euler_to_quat, random_ground_tint
from sim.expert import Expert
from sim.scenario import random_scenario

FORMAT_VERSION = 1
COLLECT_SEED_BASE = {"seen": 0, "unseen-object": 5_000, "unseen-map": 7_000, "wide": 50_000, "broad": 60_000}
GROUNDING_HORIZON = 3
ACQUIRE_PX = 12  # target pixels (front + down) at which the searching expert has seen the target
SHARD_SIZE = 2000


@dataclass(frozen=True)
class CollectJob:
    split: str
    index: int
    noise: float  # probability of a perturbed executed action
    beta: float  # DAgger: probability the expert's (noisy) action is executed rather than the learner's
    checkpoint: str | None
    max_steps: int
    search: bool = False  # no area prior: the mission's search pattern, and an expert that searches
    randomize: bool = False  # domain randomisation of the ground colours (CameraRig ground_tint)


_LEARNER: dict[str, Any] = {}


def collect_episode(job: CollectJob) -> dict[str, np.ndarray]:
    """One kinematic episode -> arrays of its samples (see the module docstring)."""
    # deferred: torch
    import torch

    from flightapp.freqnav.grounding import heatmap_target, target_mask_grid
    from flightapp.freqnav.inputs import ActionNormalizer, history_vector

    spec = DEFAULT_ACTION_SPEC
    rng = np.random.default_rng([COLLECT_SEED_BASE[job.split], job.index])
    scenario = random_scenario(COLLECT_SEED_BASE[job.split] + job.index, job.split)
    world = scenario.world()
    tint = random_ground_tint(rng) if job.randomize else None
    rig = CameraRig(world, ground_tint=tint)
    expert = Expert.for_world(world)
    rough = rough_target_for(scenario, COLLECT_SEED_BASE[job.split] + job.index)
    search: SearchPlan | None = None
    if job.search:
        # As the mission flies when the operator gives no area: the scenario's own area if it has
        # one, else the runner's search pattern (mission/search.py); the expert follows the pattern
        # until the target is in view, then flies to it (and keeps to it: seen once is enough).
        rough = scenario_area(scenario)
    norm = ActionNormalizer(tiny())
    learner = _learner(job.checkpoint) if job.checkpoint and job.beta < 1.0 else None

    pos = np.array([scenario.start.north_m, scenario.start.east_m, -float(rng.uniform(10.0, 25.0))])
    yaw = scenario.start.yaw_rad
    prev = np.zeros(3, dtype=np.float32)
    vel = np.zeros(3)
    out: dict[str, list[Any]] = {k: [] for k in ("front", "down", "instruction", "state", "history", "action",
                                                 "stop", "heatmap", "target_visible", "target_distance", "target_mask",
                                                 "pair_cells",
                                                 "step")}
    acquired = False
    for t in range(job.max_steps):
        speed = float(np.linalg.norm(vel[:2]))
        q = euler_to_quat(float(rng.normal(0, math.radians(2.5))),
                          float(rng.normal(-math.radians(1.5) * speed, math.radians(2.5))), yaw)
        front, down = rig.render(pos, q)
        labels = rig.label_images(pos, q)
        masks = rig.target_masks(pos, q, labels)
        pixels = int(masks[0].sum() + masks[1].sum())  # all-False masks when the world has no target
        area = rough
        if job.search and rough is None:
            if search is None:
                search = SearchPlan.start(float(pos[0]), float(pos[1]), yaw, parse_compass(scenario.instruction))
            area = search.prior_target(float(pos[0]), float(pos[1]))
            acquired = acquired or pixels >= ACQUIRE_PX
        point = (area.north_m, area.east_m) if search is not None and area is not None and not acquired else None
        label = expert.cruise_to(pos, yaw, point) if point is not None else expert.step(pos, yaw)
        prior = direction_prior(float(pos[0]), float(pos[1]), yaw, area)
        obs = Observation(t, float(t), front, down, scenario.instruction, prior, pos.copy(), vel.copy(), yaw,
                          float(-pos[2]))
        # Where the expert will be h_g steps ahead, on the ground below it: the grounding target.
        fpos, fyaw = pos.copy(), yaw
        for _ in range(GROUNDING_HORIZON):
            s = expert.cruise_to(fpos, fyaw, point) if point is not None else expert.step(fpos, fyaw)
            if s.stop:
                break
            end, fyaw = waypoint_endpoint(tuple(fpos), fyaw, s.waypoint)
            fpos = np.array(end)
        ground = np.array([fpos[0], fpos[1], 0.0])
        uv_f = rig.project(ground, pos, q, "front")
        uv_d = rig.project(ground, pos, q, "down")
        visible = pixels > 0
        wp = label.waypoint
        out["front"].append(encode_jpeg(front, 90))
        out["down"].append(encode_jpeg(down, 90))
        out["instruction"].append(scenario.instruction)
        out["state"].append(obs.state_vector())
        out["history"].append(history_vector(prior, prev))
        out["action"].append(np.array([wp.dx, wp.dz, wp.dyaw], dtype=np.float32))
        out["stop"].append(1.0 if label.stop else 0.0)
        out["heatmap"].append(heatmap_target(uv_f, uv_d))
        out["target_visible"].append(1.0 if visible else 0.0)
        out["target_distance"].append(label.distance_m)
        out["target_mask"].append(target_mask_grid(*masks))
        out["pair_cells"].append(pair_cells_grid(*labels, world.objects))
        out["step"].append(t)
        if label.stop:
            break
        # The executed action: the learner's (DAgger), a perturbed expert's, or the expert's.
        if learner is not None and rng.uniform() > job.beta:
            executed = learner.predict(obs).waypoint
        elif rng.uniform() < job.noise:
            executed = Waypoint(*spec.clip(wp.dx + float(rng.normal(0, 1.5)), wp.dz + float(rng.normal(0, 0.6)),
                                           wp.dyaw + float(rng.normal(0, 0.35))))
        else:
            executed = wp
        prev = norm.normalize(torch.tensor([executed.dx, executed.dz, executed.dyaw])).numpy().astype(np.float32)
        end, new_yaw = waypoint_endpoint(tuple(pos), yaw, executed)
        new_pos = np.array(end)
        new_pos[2] = min(new_pos[2], -3.0)  # never into the ground
        vel = (new_pos - pos) / spec.period_s
        pos, yaw = new_pos, new_yaw
    n = len(out["step"])
    return {
        "front": out["front"], "down": out["down"],
        "instruction": np.array(out["instruction"], dtype="<U160"),
        "state": np.stack(out["state"]).astype(np.float32),
        "history": np.stack(out["history"]).astype(np.float32),
        "action": np.stack(out["action"]).astype(np.float32),
        "stop": np.array(out["stop"], dtype=np.float32),
        "heatmap": np.stack(out["heatmap"]).astype(np.float32),
        "target_visible": np.array(out["target_visible"], dtype=np.float32),
        "target_distance": np.array(out["target_distance"], dtype=np.float32),
        "target_mask": np.stack(out["target_mask"]).astype(np.float32),
        "pair_cells": np.stack(out["pair_cells"]).astype(np.uint64),
        "episode": np.full(n, job.index, dtype=np.int32),
        "step": np.array(out["step"], dtype=np.int32),
    }


def _learner(checkpoint: str):  # type: ignore[no-untyped-def]
    if checkpoint not in _LEARNER:
        from flightapp.freqnav.policy import load_policy  # deferred: loads torch

        _LEARNER[checkpoint] = load_policy(Path(checkpoint))
    return _LEARNER[checkpoint]


def _pack_jpegs(jpegs: list[bytes]) -> tuple[np.ndarray, np.ndarray]:
    offsets = np.zeros(len(jpegs) + 1, dtype=np.int64)
    offsets[1:] = np.cumsum([len(j) for j in jpegs])
    return np.frombuffer(b"".join(jpegs), dtype=np.uint8), offsets


def write_shard(path: Path, episodes: list[dict[str, Any]]) -> int:
    """Concatenate episodes into one shard file; returns the sample count."""
    front, down = sum((e["front"] for e in episodes), []), sum((e["down"] for e in episodes), [])
    fj, fo = _pack_jpegs(front)
    dj, do = _pack_jpegs(down)
    arrays = {k: np.concatenate([e[k] for e in episodes]) for k in episodes[0] if k not in ("front", "down")}
    np.savez(path, front_jpeg=fj, front_offsets=fo, down_jpeg=dj, down_offsets=do, **arrays)
    return len(front)


def evaluation_overlap(split: str, start_index: int, episodes: int) -> str | None:
    """Why episodes start_index.. of a split would be evaluation scenarios, or None when they are not.

    Collection and evaluation draw scenarios from one seed space (random_scenario(seed, split)), so a
    collection index past a split's base can land on the very worlds `flightapp eval` scores.
    """
    lo, hi = COLLECT_SEED_BASE[split] + start_index, COLLECT_SEED_BASE[split] + start_index + episodes
    for eval_split, base in SPLIT_SEED_BASE.items():
        if lo < base + MAX_EVAL_EPISODES and base < hi:
            first = max(lo, base) - COLLECT_SEED_BASE[split]
            return (f"{split} episodes from index {first} are {eval_split} evaluation scenarios "
                    f"(seeds {base}..{base + MAX_EVAL_EPISODES - 1}); pick another --start-index")
    return None


def collect(out_dir: Path, split: str, episodes: int, workers: int, noise: float, beta: float,
            checkpoint: str | None, max_steps: int, start_index: int = 0, search_fraction: float = 0.0,
            randomize: bool = False) -> dict[str, Any]:
    """Collect `episodes` episodes into out_dir (appending shards after any already there).

    Raises UserError for episodes whose scenarios `flightapp eval` scores (evaluation_overlap).
    """
    clash = evaluation_overlap(split, start_index, episodes)
    if clash is not None:
        raise UserError(clash)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create {out_dir}: {e.strerror}") from None
    if checkpoint is not None:
        from flightapp.freqnav.checkpoint import CheckpointError  # deferred: loads torch

        try:  # here, once, rather than in every worker after the pool has started
            _learner(checkpoint)
        except CheckpointError as e:
            raise UserError(f"--dagger: {e}") from None
    # Every k-th episode searches (a deterministic share, so a dataset is reproducible).
    jobs = [CollectJob(split, start_index + i, noise, beta, checkpoint, max_steps,
                       search=search_fraction > 0 and (i * search_fraction) % 1.0 + search_fraction > 1.0 - 1e-9,
                       randomize=randomize) for i in range(episodes)]
    existing = sorted(out_dir.glob("shard-*.npz"))
    shard_no = len(existing)
    pending: list[dict[str, Any]] = []
    n_samples = 0
    t0 = time.perf_counter()
    bar = _bar(len(jobs))

    def flush() -> None:
        nonlocal shard_no, n_samples, pending
        if pending:
            n_samples += write_shard(out_dir / f"shard-{shard_no:05d}.npz", pending)
            shard_no += 1
            pending = []

    results = _run(jobs, workers, bar)
    for ep in results:
        pending.append(ep)
        if sum(len(e["step"]) for e in pending) >= SHARD_SIZE:
            flush()
    flush()
    bar.close()
    meta_path = out_dir / "meta.json"
    meta = json.loads(meta_path.read_text()) if meta_path.exists() else {"format_version": FORMAT_VERSION,
                                                                          "runs": []}
    meta["runs"].append({"split": split, "episodes": episodes, "start_index": start_index, "noise": noise,
                         "beta": beta, "checkpoint": checkpoint, "samples": n_samples,
                         "search_fraction": search_fraction, "randomize": randomize,
                         "seconds": round(time.perf_counter() - t0, 1), "command": " ".join(sys.argv)})
    meta["samples"] = sum(r["samples"] for r in meta["runs"])
    meta_path.write_text(json.dumps(meta, indent=1))
    return meta


def _run(jobs: list[CollectJob], workers: int, bar):  # type: ignore[no-untyped-def]
    if workers <= 1:
        for job in jobs:
            yield collect_episode(job)
            bar.update(1)
        return
    with ProcessPoolExecutor(max_workers=workers, initializer=share_cores, initargs=(workers,)) as pool:
        futures = [pool.submit(collect_episode, job) for job in jobs]
        for fut in as_completed(futures):
            yield fut.result()
            bar.update(1)


def _bar(total: int):  # type: ignore[no-untyped-def]
    from tqdm import tqdm  # deferred: tqdm, a [train] extra

    return tqdm(total=total, desc="collect", unit="ep", file=sys.stderr)
