"""`flightapp probe`: does a FreqNav checkpoint ground the described object, or only its category?

Open loop, on `flightapp collect` shards: the same visible-target samples are shown twice, once with
their own instruction and once with it swapped for a colour-category pair that exists nowhere in the
episode's world (the absent-target negatives of `flightapp train --negatives`). A model that reads
the description says "grounded" and "stop" far less often on the second pass; one that grounds only
the category in view says both equally often. On shards with ``pair_cells`` a third pass names
another object in view (a distractor of the same colour or category): a model that binds the words
moves its target mask onto that object's cells.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, fields
from pathlib import Path

import numpy as np

from flightapp.common.errors import UserError
from flightapp.training.train import ShardDataset


@dataclass(frozen=True)
class HeadRates:
    """Share of samples on which a head's probability is above 0.5, and its mean."""

    grounded_above: float
    grounded_mean: float
    stop_above: float
    mask_peak_mean: float  # the target-mask head's highest cell probability (nan without the head)
    mask_on_named: float  # share whose highest mask cell shows the named object (nan: no head / none named)


def _rates(model, batch: dict) -> HeadRates:  # type: ignore[no-untyped-def]
    pred = model.predict(batch)
    g, s = pred.grounded_prob.float().cpu().numpy(), pred.stop_prob.float().cpu().numpy()
    peak = on_named = float("nan")
    if pred.target_mask is not None:
        cells = pred.target_mask.flatten(1)
        peak = float(cells.max(-1).values.mean())
        named = batch["target_mask"].reshape(len(g), -1)
        if named.any():  # an absent target has no cells to be on
            on_named = float(named[np.arange(len(g)), cells.argmax(-1).cpu().numpy()].mean())
    return HeadRates(float((g > 0.5).mean()), float(g.mean()), float((s > 0.5).mean()), peak, on_named)


def probe(checkpoint: Path, data: list[Path], samples: int, seed: int = 1,
          batch_size: int = 32, max_distance_m: float = float("inf")) -> dict[str, tuple[HeadRates, int]]:
    """{pass: (rates, samples)} for "true", "absent target" (on the same samples) and, where the
    shards label the objects in view, "other in view"."""
    from flightapp.freqnav.checkpoint import load_checkpoint  # deferred: loads torch

    ds = ShardDataset(data, negatives=1.0, referents=1.0)
    has_pairs = bool(ds.arrays["has_pairs"].any())
    model = load_checkpoint(checkpoint)
    visible = np.nonzero((ds.arrays["target_visible"] > 0.5) & (ds.arrays["target_distance"] <= max_distance_m))[0]
    rng = np.random.default_rng(seed)
    idx = rng.choice(visible, min(samples, len(visible)), replace=False)
    true_parts, swapped_parts, other_parts = [], [], []
    for start in range(0, len(idx), batch_size):
        chunk = idx[start:start + batch_size]
        swapped = ds.batch(chunk, rng, referents=False)
        keep = swapped["negative"]  # only samples whose world allows a swap, in both passes
        if not keep.any():
            continue
        plain = ds.batch(chunk[keep])
        swapped = _select(swapped, keep)
        true_parts.append((int(keep.sum()), _rates(model, plain)))
        swapped_parts.append((int(keep.sum()), _rates(model, swapped)))
        if has_pairs:
            other = ds.batch(chunk[keep], rng, negatives=False)
            named = other.pop("negative")
            if named.any():
                other = _select(other, named)
                other_parts.append((int(named.sum()), _rates(model, other)))
    n = sum(k for k, _ in true_parts)
    if n == 0:
        raise UserError("no visible-target sample whose world allows an absent-target instruction")
    out = {"true": (_mean(true_parts), n), "absent target": (_mean(swapped_parts), n)}
    if other_parts:
        out["other in view"] = (_mean(other_parts), sum(k for k, _ in other_parts))
    return out


def _select(batch: dict, keep: np.ndarray) -> dict:
    """The samples of a decoded batch where keep is True (arrays and the instruction list alike)."""
    return {k: (v[keep] if isinstance(v, np.ndarray) else [x for x, m in zip(v, keep) if m])
            for k, v in batch.items() if k != "negative"}


def _mean(parts: list[tuple[int, HeadRates]]) -> HeadRates:
    """Sample-weighted means; a part whose field is nan (nothing to measure there) is left out."""
    def avg(name: str) -> float:
        vals = [(k, getattr(r, name)) for k, r in parts if not math.isnan(getattr(r, name))]
        n = sum(k for k, _ in vals)
        return sum(k * v for k, v in vals) / n if n else float("nan")

    return HeadRates(*(avg(f.name) for f in fields(HeadRates)))


def run(checkpoint: str, data: list[str], samples: int = 96, seed: int = 1,
        max_distance: float = float("inf")) -> int:
    """`probe`, then print one line per pass."""
    passes = probe(Path(checkpoint), [Path(d) for d in data], samples, seed, max_distance_m=max_distance)
    print(f"{passes['true'][1]} visible-target samples, {checkpoint}")
    print("instruction          n  grounded>0.5  grounded mean  stop>0.5  mask peak  mask on named")
    for name, (r, n) in passes.items():
        peak = "        -" if math.isnan(r.mask_peak_mean) else f"{r.mask_peak_mean:>9.2f}"
        on = "            -" if math.isnan(r.mask_on_named) else f"{100 * r.mask_on_named:>12.1f}%"
        print(f"{name:<15} {n:>6}  {100 * r.grounded_above:>11.1f}%  {r.grounded_mean:>13.2f}  "
              f"{100 * r.stop_above:>7.1f}%  {peak}  {on}")
    return 0
