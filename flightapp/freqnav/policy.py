"""FreqNavPolicy: the Policy protocol around a FreqNavModel (one observation in, one waypoint out).

``grounded`` (the state machine needs it True for 2 consecutive steps to enter REACH, and lands only
from REACH) comes from the grounded head by default: a target-visible classifier on the pooled query
states, trained from the collector's ``target_visible`` label. The heatmap cannot serve by itself in
general, because it always localises the next waypoint (h_g steps ahead), visible target or not; with
``config.grounded_source == "heatmap"`` the heatmap peak probability (1/128 = uniform) is thresholded
instead, for checkpoints trained without ``target_visible``; with ``"mask"`` the target-mask head's
highest cell probability (checkpoints trained with ``--target-mask``).
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import torch

from flightapp.common.workers import THREADS_ENV
from flightapp.freqnav.checkpoint import load_checkpoint
from flightapp.freqnav.config import VIEW_PX
from flightapp.freqnav.inputs import history_vector
from flightapp.freqnav.model import FreqNavModel
from flightapp.freqnav.router import BANK_NAMES
from flightapp.freqnav.sighting import mask_sighting, mask_sightings
from flightapp.policies.protocol import Observation, PolicyResult
from mission.action import Waypoint
from mission.leads import LeadsConfig, Sighting


def _view(img: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB at 224x224 (resized if the camera differs)."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[:2] != (VIEW_PX, VIEW_PX):
        img = cv2.resize(img, (VIEW_PX, VIEW_PX), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., :3])


@dataclass
class Episode:
    """One vehicle's episode state: its instruction and the previous action (the history input)."""

    instruction: str
    prev: np.ndarray = field(default_factory=lambda: np.zeros(3, dtype=np.float32))


class FreqNavPolicy:
    """Runs FreqNavModel.predict under inference_mode; keeps the previous action for h_t."""

    needs_prior = True  # trained with a direction prior every step: without an area the runner gives a search pattern's

    def __init__(self, model: FreqNavModel, name: str = "freqnav", seed: int = 0, threads: int | None = None,
                 grounded_threshold: float | None = None, leads: LeadsConfig | None = None) -> None:
        self._warm: set[str] = set()
        self.name = name
        # how the target mask becomes the places seen, for the runner's lead tracker (mission/leads.py)
        self.leads = LeadsConfig() if leads is None else leads
        self.model = model.eval()
        self.seed = seed
        self.threshold = model.config.grounded_threshold if grounded_threshold is None else grounded_threshold
        if model.device.type == "cpu":
            # intra-op threads beyond the physical cores only add contention with the runner's own threads;
            # worker pools (collect, eval) share the cores out through THREADS_ENV
            torch.set_num_threads(threads or int(os.environ.get(THREADS_ENV, "0")) or
                                  max(1, min(4, os.cpu_count() or 1)))
        self._episode = Episode("")
        self._gen = torch.Generator(device=model.device)
        self.reset("")

    def configs(self) -> dict[str, object]:
        """This policy's tuning, by mission TOML component name (written to the flight log)."""
        return {"leads": self.leads}

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", **kwargs) -> FreqNavPolicy:
        return cls(load_checkpoint(path, device=device), **kwargs)

    def warm(self, instruction: str) -> None:
        """Run the model once for this instruction, so the first real answer meets its deadline."""
        if instruction in self._warm:
            return
        # The first call loads the text encoder, encodes the instruction and initialises torch's
        # kernels (seconds on a CPU): do it before the flight, not at its first deadline.
        blank = np.zeros((224, 224, 3), dtype=np.uint8)
        batch = {"front": blank[None], "down": blank[None], "instruction": [instruction],
                 "state": np.zeros((1, 6), np.float32), "history": np.zeros((1, 7), np.float32)}
        with torch.inference_mode():
            self.model.predict(batch)
        self._warm.add(instruction)

    def reset(self, instruction: str) -> None:
        self.warm(instruction)
        self._episode = Episode(instruction)
        self._gen.manual_seed(self.seed)  # same noise sequence every episode: reproducible flights

    def predict(self, obs: Observation) -> PolicyResult:
        return self.predict_batch([(obs, self._episode)])[0]

    def predict_batch(self, items: list[tuple[Observation, Episode]]) -> list[PolicyResult]:
        """One forward pass for several vehicles' observations (a policy server batches requests);
        each Episode carries that vehicle's previous action for the history input."""
        t0 = time.perf_counter()
        batch = {
            "front": np.stack([_view(o.front) for o, _ in items]),
            "down": np.stack([_view(o.down) for o, _ in items]),
            "instruction": [o.instruction or ep.instruction for o, ep in items],
            "state": np.stack([o.state_vector() for o, _ in items]),
            "history": np.stack([history_vector(o.prior, ep.prev) for o, ep in items]),
        }
        with torch.inference_mode():
            pred = self.model.predict(batch, generator=self._gen)
        cfg = self.model.config
        lo = [cfg.dx_range[0], cfg.dz_range[0], cfg.dyaw_range[0]]
        hi = [cfg.dx_range[1], cfg.dz_range[1], cfg.dyaw_range[1]]
        latency = time.perf_counter() - t0
        out = []
        for i, (o, ep) in enumerate(items):
            # float32 denormalisation can overshoot a bound by an ulp; the envelope expects the exact range
            a = np.clip(pred.actions[i, 0].double().cpu().numpy(), lo, hi)
            ep.prev = self.model.normalizer.normalize(pred.actions[i, 0].float()).cpu().numpy().astype(np.float32)
            heat = pred.heatmap[i].float().cpu().numpy()
            peak = float(heat.max())
            row, col = np.unravel_index(int(heat.argmax()), heat.shape)
            g_prob = float(pred.grounded_prob[i])
            score = peak if cfg.grounded_source == "heatmap" else g_prob
            bank = int(pred.bank[i])
            info = {"bank_name": BANK_NAMES[bank] if bank >= 0 else "unrouted", "grounded_prob": g_prob,
                    "heatmap_peak": peak, "heatmap_peak_cell": (int(row), int(col)),
                    "heatmap_peak_view": "front" if row < heat.shape[0] // 2 else "down",
                    "latency_s": latency, "batch_size": len(items)}
            sighting: Sighting | None = None
            sightings: tuple[Sighting, ...] = ()
            if pred.target_mask is not None:
                mask = pred.target_mask[i].float().cpu().numpy()
                sighting = mask_sighting(mask, o.position_ned, o.yaw_rad, o.altitude_m, self.leads)
                sightings = mask_sightings(mask, o.position_ned, o.yaw_rad, o.altitude_m, self.leads)
            out.append(PolicyResult(Waypoint(float(a[0]), float(a[1]), float(a[2])), float(pred.stop_prob[i]),
                                    bool(score > self.threshold), confidence=score,
                                    bank=bank if bank >= 0 else None, heatmap=heat, info=info,
                                    sighting=sighting, sightings=sightings))
        return out


def load_policy(path: str | Path, name: str = "freqnav", device: str = "cpu",
                leads: LeadsConfig | None = None) -> FreqNavPolicy:
    """A FreqNav policy from a checkpoint directory (raises CheckpointError with a one-line message)."""
    return FreqNavPolicy.from_checkpoint(path, device=device, name=name, leads=leads)
