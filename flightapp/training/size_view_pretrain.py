"""`flightapp pretrain-size-view`: teach the size view whether the object under the vehicle is the named one.

The size view (``train --size-view``, flightapp/freqnav/backbones.py SizeView) magnifies the down view
so that the named noun's typical length is always the same number of pixels; then "is this the named
thing?" is partly a question of "is the object under me that long?". Trained only through the policy's
losses on the collected shards (some 600 distinct objects under the vehicle), the branch does not
learn it from so few objects. Down views rendered straight from the camera stub above every
object of thousands of training-split worlds do teach it, to a small head that keeps the layout of
the view's central cells (~90 % held out). This job renders those views, trains the size view's CNN
and FiLM on that question and writes them to a safetensors file; ``train --size-view-init FILE`` puts
them into the policy frozen, so only the branch's zero-initialised projection learns. Each view is
also asked with another colour, and with ``--randomize`` the ground is recoloured so that the answer
carries to held-out ground styles (the held-out accuracy this job prints is on worlds of their own
styles; compare a run with and without ``--randomize``).
"""

from __future__ import annotations

import functools
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.lexicon.sizes import SIZES_M, size_word
from flightapp.policies.protocol import STATE_ALTITUDE_SCALE_M
from sim.camera import CameraRig, random_ground_tint
from sim.scenario import SPLITS, make_instruction, random_scenario

if TYPE_CHECKING:
    import torch
    from torch import nn

    from flightapp.freqnav.model import FreqNavModel

# Scenario seeds of the rendered worlds: apart from collection's and evaluation's bases
# (flightapp/training/collect.py, flightapp/evaluation/evaluate.py), so no evaluated world is rendered.
TRAIN_SEED_BASE = 200_000
TEST_SEED_BASE = 300_000
CROP_PX = 126  # the magnified view is computed over its centre only: 18 patches of 7 px -> 9 x 9 cells
HEAD_CELLS = 6  # the head reads the central 6 x 6 cells: 84 px, twice the named length (size_view_px)
ALTITUDE_RANGE_M = (10.0, 25.0)  # where the mission decides whether to land
OFFSET_M = 2.0  # the view's centre is within this of the object's centre
SIZE_VIEW_PREFIXES = ("stem.", "film.")  # the SizeView modules this job trains (not its projection)
NEAR_SIZE = 4  # hard negatives are drawn from this many categories nearest in length


@dataclass(frozen=True)
class ObjectViews:
    """Down views, each centred (within OFFSET_M) on one object."""

    images: np.ndarray  # (N, 224, 224, 3) uint8
    altitude_m: np.ndarray  # (N,) float32
    category: np.ndarray  # (N,) str
    colour: np.ndarray  # (N,) str


def render_object_views(split: str, seed_base: int, worlds: int, rng: np.random.Generator,
                        progress: bool = False, randomize: bool = False) -> ObjectViews:
    """Views above every object of ``worlds`` random scenarios of ``split`` (scenario seeds from
    ``seed_base``); ``randomize``: each world's ground recoloured (sim/camera.py random_ground_tint)."""
    from tqdm import tqdm  # deferred: tqdm, a [train] extra

    images, alts, cats, cols = [], [], [], []
    for i in tqdm(range(worlds), desc="render", unit="world", file=sys.stderr, disable=not progress):
        world = random_scenario(seed_base + i, split).world()
        rig = CameraRig(world, ground_tint=random_ground_tint(rng) if randomize else None)
        for obj in world.objects:
            alt = rng.uniform(*ALTITUDE_RANGE_M)
            yaw = rng.uniform(-math.pi, math.pi)
            pos = np.array([obj.north + rng.uniform(-OFFSET_M, OFFSET_M),
                            obj.east + rng.uniform(-OFFSET_M, OFFSET_M), -alt])
            q = np.array([math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2)])  # level, heading yaw
            images.append(rig.render_view("down", pos, q)[0])
            alts.append(alt)
            cats.append(obj.category)
            cols.append(obj.colour)
    if not images:
        raise UserError("no objects rendered: ask for at least one world")
    return ObjectViews(np.stack(images), np.array(alts, np.float32), np.array(cats), np.array(cols))


def match_head(hidden: int) -> nn.Module:
    """Logit of "the object under the vehicle is the named one" from the central cells, layout kept
    (a global average pool of the same features reached only ~61 %: the cue is where the edges are)."""
    from torch import nn  # deferred: torch

    return nn.Sequential(nn.Flatten(), nn.Linear(HEAD_CELLS * HEAD_CELLS * hidden, 128), nn.GELU(),
                         nn.Linear(128, 1))


def match_logits(model: FreqNavModel, head: nn.Module, images: torch.Tensor, altitude_m: np.ndarray,
                 instructions: list[str]) -> torch.Tensor:
    """(B,) logits for uint8 (B, 224, 224, 3) down views at these altitudes, through the model's size view."""
    # deferred: torch
    import torch

    from flightapp.freqnav.backbones import IMAGENET_MEAN, IMAGENET_STD, _normalise

    backbone = model.backbone
    state = torch.zeros(len(instructions), model.config.state_dim)
    state[:, 0] = torch.from_numpy(np.asarray(altitude_m, np.float32)) / STATE_ALTITUDE_SCALE_M
    text = backbone.encode_text(instructions, state)
    x = _normalise(images, IMAGENET_MEAN, IMAGENET_STD, torch.float32)
    f = backbone.vision.size_view.features(x, text, CROP_PX)
    lo = (f.shape[-1] - HEAD_CELLS) // 2
    return head(f[:, :, lo:lo + HEAD_CELLS, lo:lo + HEAD_CELLS])[:, 0]


def question_rows(views: ObjectViews, idx: np.ndarray, categories: tuple[str, ...], colours: tuple[str, ...],
                  rng: np.random.Generator) -> tuple[torch.Tensor, np.ndarray, list[str], torch.Tensor]:
    """Each view three times: named by its own colour and category (label 1); by another of
    ``categories`` in its colour (label 0), so only the category word tells them apart; and by its
    category in another of ``colours`` (label 0), so only the colour word does."""
    import torch  # deferred: torch

    own = [str(c) for c in views.category[idx]]
    colour = [str(c) for c in views.colour[idx]]
    other = [_other_category(o, categories, rng) for o in own]
    recoloured = [str(rng.choice([c for c in colours if c != o])) for o in colour]
    instructions = [make_instruction(col, c, rng)
                    for col, c in zip(colour + colour + recoloured, own + other + own)]
    images = torch.from_numpy(views.images[idx])
    n = len(idx)
    return (torch.cat([images] * 3), np.concatenate([views.altitude_m[idx]] * 3), instructions,
            torch.cat([torch.ones(n), torch.zeros(2 * n)]))


def _other_category(own: str, categories: tuple[str, ...], rng: np.random.Generator) -> str:
    """Another category: half the time one of the NEAR_SIZE nearest to ``own`` in typical length (the
    hard ones: a van for a car), else any (with ~80 broad categories, most are easy)."""
    if rng.random() < 0.5:
        return str(rng.choice(_nearest_in_length(own, categories)))
    return str(rng.choice([c for c in categories if c != own]))


@functools.lru_cache(maxsize=256)
def _nearest_in_length(own: str, categories: tuple[str, ...]) -> list[str]:
    """The NEAR_SIZE categories other than ``own`` nearest to it in log typical length (once per category:
    every training row asks)."""
    log_len = {c: math.log(SIZES_M[size_word(c) or "?"][0]) for c in (own, *categories)}
    others = [c for c in categories if c != own]
    return sorted(others, key=lambda c: abs(log_len[c] - log_len[own]))[:NEAR_SIZE]


@dataclass(frozen=True)
class MatchScore:
    """Held-out accuracy of the match head (percent)."""

    accuracy: float  # balanced: the mean of the match and mismatch rates (one match to two mismatches)
    own_accepted: float  # views named by their own colour and category, called a match
    near_size_rejected: float  # views named by a category within 25 % of their own typical length, rejected
    near_size_n: int
    other_colour_rejected: float  # views named by their category in another colour, rejected


def score(model: FreqNavModel, head: nn.Module, rows: tuple[Any, ...], batch: int = 200) -> MatchScore:
    """The match head's accuracy on ``question_rows`` output."""
    import torch  # deferred: torch

    images, alts, instructions, labels = rows
    with torch.no_grad():
        p = torch.cat([match_logits(model, head, images[k:k + batch], alts[k:k + batch],
                                    instructions[k:k + batch]) for k in range(0, len(labels), batch)])
    ok = ((p > 0).float() == labels).numpy()
    n = len(labels) // 3
    # every world category is sized (tests/test_size_lexicon.py)
    lengths = np.array([SIZES_M[size_word(s) or "?"][0] for s in instructions[:2 * n]])
    near = np.abs(lengths[n:] / lengths[:n] - 1) <= 0.25
    return MatchScore(50 * float(ok[:n].mean() + ok[n:].mean()), 100 * float(ok[:n].mean()),
                      100 * float(ok[n:2 * n][near].mean()) if near.any() else float("nan"), int(near.sum()),
                      100 * float(ok[2 * n:].mean()))


def pretrain(model: FreqNavModel, train_views: ObjectViews, test_views: ObjectViews,
             categories: tuple[str, ...], colours: tuple[str, ...], steps: int, batch: int, lr: float,
             seed: int, progress: bool = False) -> tuple[nn.Module, MatchScore]:
    """Train the model's size view (stem and FiLM) and a match head; returns the head and its
    held-out score."""
    # deferred: torch
    import torch
    import torch.nn.functional as F

    torch.manual_seed(seed)
    view = model.backbone.vision.size_view
    head = match_head(model.config.hidden)
    for p in model.parameters():
        p.requires_grad_(False)
    params = [*view.stem.parameters(), *view.film.parameters(), *head.parameters()]
    for p in params:
        p.requires_grad_(True)
    opt = torch.optim.AdamW(params, lr, weight_decay=0.01)
    # under 20 steps the 10 % warm-up would be no step at all (OneCycleLR divides by its length)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=max(steps, 20), pct_start=0.1)
    rng = np.random.default_rng(seed)
    test_rows = question_rows(test_views, np.arange(len(test_views.category)), categories, colours,
                              np.random.default_rng(seed + 1))
    from tqdm import tqdm  # deferred: tqdm, a [train] extra

    model.train()
    bar = tqdm(range(steps), desc="pretrain", unit="step", file=sys.stderr, disable=not progress)
    for step in bar:
        images, alts, instructions, labels = question_rows(
            train_views, rng.choice(len(train_views.category), batch), categories, colours, rng)
        logits = match_logits(model, head, images, alts, instructions)
        # one match to two mismatches per view: weighted even, so a match is not refused by default
        loss = F.binary_cross_entropy_with_logits(logits, labels, pos_weight=torch.tensor(2.0))
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 500 == 0:
            model.eval()
            s = score(model, head, test_rows)
            model.train()
            bar.write(f"step {step + 1}: loss {float(loss.detach()):.3f}, "
                      f"held-out accuracy {s.accuracy:.1f} %", file=sys.stderr)
    model.eval()
    return head, score(model, head, test_rows)


def save_size_view(model: FreqNavModel, path: Path, meta: dict[str, str]) -> None:
    """The size view's trained modules (stem, film) as safetensors, with ``meta`` as its metadata."""
    from safetensors.torch import save_file  # deferred: safetensors, a [policy] extra

    state = {k: v.detach().contiguous().cpu() for k, v in model.backbone.vision.size_view.state_dict().items()
             if k.startswith(SIZE_VIEW_PREFIXES)}
    path.parent.mkdir(parents=True, exist_ok=True)
    save_file(state, str(path), metadata=meta)


def load_size_view(model: FreqNavModel, path: Path, init_sha256: str | None) -> None:
    """Put a pretrained size view into ``model`` (which has one); raises UserError on a bad file, or one
    pretrained against another checkpoint (its FiLM reads that checkpoint's text projection)."""
    from safetensors import SafetensorError, safe_open  # deferred: safetensors, a [policy] extra

    view = model.backbone.vision.size_view
    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
            state = {k: f.get_tensor(k) for k in f.keys()}
    except (SafetensorError, OSError) as e:
        why = str(e).splitlines()[0]
        raise UserError(f"--size-view-init {path}: not a readable safetensors file ({why})") from None
    if init_sha256 and meta.get("init_sha256") not in (None, init_sha256):
        raise UserError(f"--size-view-init {path} was pretrained on another --init checkpoint's "
                        "text projection")
    expected = {k for k in view.state_dict() if k.startswith(SIZE_VIEW_PREFIXES)}
    if set(state) != expected or any(state[k].shape != view.state_dict()[k].shape for k in expected):
        raise UserError(f"--size-view-init {path}: its weights do not fit this model's size view")
    view.load_state_dict(state, strict=False)


def run(init: str, out: str, split: str = "seen", worlds: int = 3000, test_worlds: int = 300,
        randomize: bool = False, steps: int = 3000, batch_size: int = 32, lr: float = 1e-3, seed: int = 0,
        threads: int = 0) -> int:
    """Render the views, pretrain the size view of ``init``'s model on them, write it to ``out`` and
    print the held-out scores."""
    # deferred: torch
    import torch

    from flightapp.freqnav.checkpoint import CheckpointError, load_checkpoint, read_meta

    if threads:
        torch.set_num_threads(threads)
    try:
        model = load_checkpoint(init, config_changes={"size_view": True})
        init_sha = str(read_meta(init).get("sha256", ""))
    except (CheckpointError, ValueError) as e:
        raise UserError(str(e)) from None
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    train_views = render_object_views(split, TRAIN_SEED_BASE, worlds, rng, progress=True,
                                      randomize=randomize)
    test_views = render_object_views(split, TEST_SEED_BASE, test_worlds, rng, progress=True)
    print(f"rendered {len(train_views.category)} training and {len(test_views.category)} held-out views "
          f"in {time.perf_counter() - t0:.0f} s")
    vocabulary = SPLITS[split]
    _, s = pretrain(model, train_views, test_views, tuple(vocabulary["categories"]),
                    tuple(vocabulary["colours"]), steps, batch_size, lr, seed, progress=True)
    save_size_view(model, Path(out), {"init_sha256": init_sha, "split": split, "steps": str(steps),
                                      "randomize": str(randomize),
                                      "held_out_accuracy": f"{s.accuracy:.1f}"})
    print(f"held out: accuracy {s.accuracy:.1f} %, own category accepted {s.own_accepted:.1f} %, "
          f"a category within 25 % of its length rejected {s.near_size_rejected:.1f} % (n={s.near_size_n}), "
          f"another colour rejected {s.other_colour_rejected:.1f} %; "
          f"{time.perf_counter() - t0:.0f} s in all")
    print(f"size view: {out}")
    return 0
