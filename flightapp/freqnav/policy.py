"""FreqNavPolicy: the Policy protocol around a FreqNavModel (one observation in, one waypoint out).

``grounded`` (the state machine needs it True for 2 consecutive steps to enter REACH, and lands only
from REACH) comes from the grounded head by default: a target-visible classifier on the pooled query
states, trained from the collector's ``target_visible`` label. The heatmap cannot serve by itself in
general, because it always localises the next waypoint (h_g steps ahead), visible target or not; with
``config.grounded_source == "heatmap"`` the heatmap peak probability (1/128 = uniform) is thresholded
instead, for checkpoints trained without ``target_visible``.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from flightapp.freqnav.config import VIEW_PX
from flightapp.freqnav.inputs import history_vector
from flightapp.freqnav.model import FreqNavModel
from flightapp.freqnav.router import BANK_NAMES
from flightapp.policy import Observation, PolicyResult
from mission.action import Waypoint


def _view(img: np.ndarray) -> np.ndarray:
    """HxWx3 uint8 RGB at 224x224 (resized if the camera differs)."""
    img = np.asarray(img)
    if img.dtype != np.uint8:
        img = np.clip(img, 0, 255).astype(np.uint8)
    if img.shape[:2] != (VIEW_PX, VIEW_PX):
        import cv2

        img = cv2.resize(img, (VIEW_PX, VIEW_PX), interpolation=cv2.INTER_AREA)
    return np.ascontiguousarray(img[..., :3])


class FreqNavPolicy:
    """Runs FreqNavModel.predict under inference_mode; keeps the previous action for h_t."""

    def __init__(self, model: FreqNavModel, name: str = "freqnav", seed: int = 0, threads: int | None = None,
                 grounded_threshold: float | None = None) -> None:
        self._warm: set[str] = set()
        self.name = name
        self.model = model.eval()
        self.seed = seed
        self.threshold = model.config.grounded_threshold if grounded_threshold is None else grounded_threshold
        if model.device.type == "cpu":
            # intra-op threads beyond the physical cores only add contention with the runner's own threads
            torch.set_num_threads(threads or max(1, min(4, os.cpu_count() or 1)))
        self._instruction = ""
        self._prev = np.zeros(3, dtype=np.float32)
        self._gen = torch.Generator(device=model.device)
        self.reset("")

    @classmethod
    def from_checkpoint(cls, path: str | Path, device: str = "cpu", **kwargs) -> FreqNavPolicy:
        from flightapp.freqnav.checkpoint import load_checkpoint

        return cls(load_checkpoint(path, device=device), **kwargs)

    def reset(self, instruction: str) -> None:
        self._instruction = instruction
        if instruction not in self._warm:
            # Warm up before the flight, not at its first deadline: the first call loads the text
            # encoder, encodes the instruction and initialises torch's kernels (seconds on a CPU).
            blank = np.zeros((224, 224, 3), dtype=np.uint8)
            batch = {"front": blank[None], "down": blank[None], "instruction": [instruction],
                     "state": np.zeros((1, 6), np.float32), "history": np.zeros((1, 7), np.float32)}
            with torch.inference_mode():
                self.model.predict(batch)
            self._warm.add(instruction)
        self._prev[:] = 0.0
        self._gen.manual_seed(self.seed)  # same noise sequence every episode: reproducible flights

    def predict(self, obs: Observation) -> PolicyResult:
        t0 = time.perf_counter()
        batch = {
            "front": _view(obs.front)[None], "down": _view(obs.down)[None],
            "instruction": [obs.instruction or self._instruction],
            "state": obs.state_vector()[None], "history": history_vector(obs.prior, self._prev)[None],
        }
        with torch.inference_mode():
            pred = self.model.predict(batch, generator=self._gen)
        a = pred.actions[0, 0].double().cpu().numpy()
        cfg = self.model.config
        # float32 denormalisation can overshoot a bound by an ulp; the envelope expects the exact range
        a = np.clip(a, [cfg.dx_range[0], cfg.dz_range[0], cfg.dyaw_range[0]],
                    [cfg.dx_range[1], cfg.dz_range[1], cfg.dyaw_range[1]])
        self._prev = self.model.normalizer.normalize(pred.actions[0, 0].float()).cpu().numpy().astype(np.float32)
        heat = pred.heatmap[0].float().cpu().numpy()
        peak = float(heat.max())
        row, col = np.unravel_index(int(heat.argmax()), heat.shape)
        g_prob = float(pred.grounded_prob[0])
        score = g_prob if self.model.config.grounded_source == "head" else peak
        bank = int(pred.bank[0])
        info = {"bank_name": BANK_NAMES[bank] if bank >= 0 else "unrouted", "grounded_prob": g_prob,
                "heatmap_peak": peak, "heatmap_peak_cell": (int(row), int(col)),
                "heatmap_peak_view": "front" if row < heat.shape[0] // 2 else "down",
                "latency_s": time.perf_counter() - t0}
        return PolicyResult(Waypoint(float(a[0]), float(a[1]), float(a[2])), float(pred.stop_prob[0]),
                            bool(score > self.threshold), confidence=score, bank=bank if bank >= 0 else None,
                            heatmap=heat, info=info)


def load_policy(path: str | Path, name: str = "freqnav", device: str = "cpu") -> FreqNavPolicy:
    """A FreqNav policy from a checkpoint directory (raises CheckpointError with a one-line message)."""
    return FreqNavPolicy.from_checkpoint(path, device=device, name=name)
