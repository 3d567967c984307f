"""`flightapp train-verifier`: train the landing verifier (flightapp/policies/landing/verifier.py) on rendered down views.

The collected shards hold only a few hundred distinct objects under the vehicle, too few to learn a
footprint from; the camera stub renders tens of thousands in minutes.
Each world of a training split gives one view above each of its objects (the nadir within
OBJECT_OFFSET_M of the object's centre) and EMPTY_PER_WORLD views of ground near them with no
object centre within EMPTY_CLEAR_M (buildings and trees may be there: they are "none" too). Views at
OBJECT_OFFSET_M..EMPTY_CLEAR_M are not shown: there "under the vehicle" is a matter of definition.

`--attributes-for DIR` instead fits the attribute head (flightapp/policies/landing/verifier.py ATTRIBUTES) on DIR's
frozen verifier: the rendered colour and the size of each object under the vehicle, taught on the
training splits' 22 colours and ~90 kinds and reported on the unseen-object split's held-out ones.
"""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from flightapp.common.errors import UserError
from flightapp.lexicon.colours import LEXICON_RGB
from flightapp.lexicon.sizes import SIZES_M
from flightapp.policies.landing.config import LandingCheckConfig
from sim.camera import CameraRig, random_ground_tint
from sim.scenario import HELD_OUT_CATEGORIES, HELD_OUT_COLOURS, random_scenario
from sim.world import ALL_COLOURS, COLOURS, WorldObject

# Scenario seeds apart from collection's, evaluation's and pretrain-size-view's (200_000, 300_000).
TRAIN_SEED_BASE = 400_000
TEST_SEED_BASE = 500_000
ALTITUDE_RANGE_M = (6.0, 30.0)
# FreqNav stops from 8-16 m, where the down view holds a long object only in part and tall ones loom:
# the low views are the hard ones (a verifier taught without LOW_SHARE named the category of 52 % of
# held-out object views from 6-10 m against 80-84 % from higher up), so half of all views are taken that low.
LOW_ALTITUDE_M = (6.0, 14.0)
LOW_SHARE = 0.5
OBJECT_OFFSET_M = 7.0  # FreqNav's right stops lie a median 5.6 m from the target's centre (seen 48..143)
EMPTY_CLEAR_M = 12.0
EMPTY_PER_WORLD = 4
TILT_DEG = 4.0  # roll and pitch of a vehicle that is nearly hovering
# The attribute head is taught on objects repainted in any RGB as well as the 22 named colours: taught only
# those, it reads a silver object as white or as grey, the nearest it knows.
# No paint comes within HELD_OUT_MARGIN of a held-out colour, as rendered or in the lexicon.
PAINT_SHARE = 0.5
HELD_OUT_MARGIN = 60.0
PAINTED = "painted"
ATTRIBUTE_BATCH = 64  # views per step of the attribute head's fit: its attention runs at full resolution


@dataclass(frozen=True)
class _Painted(WorldObject):
    """An object drawn in a colour of its own."""

    paint: tuple[int, int, int] = (0, 0, 0)

    @property
    def rgb(self) -> tuple[int, int, int]:
        return self.paint


def _paint(rng: np.random.Generator) -> tuple[int, int, int]:
    avoid = np.array([COLOURS[c] for c in HELD_OUT_COLOURS]
                     + [255 * np.asarray(LEXICON_RGB[c]) for c in HELD_OUT_COLOURS if c in LEXICON_RGB])
    while True:
        rgb = rng.integers(0, 256, 3)
        if np.linalg.norm(avoid - rgb, axis=1).min() >= HELD_OUT_MARGIN:
            return int(rgb[0]), int(rgb[1]), int(rgb[2])


@dataclass(frozen=True)
class VerifierViews:
    """Metric views (flightapp/policies/landing/verifier.py metric_view, uint8) and what is under each."""

    views: np.ndarray  # (N, VIEW_PX, VIEW_PX, 3) uint8
    altitude_m: np.ndarray  # (N,) float32
    category: np.ndarray  # (N,) int64, index into VerifierConfig.categories
    colour: np.ndarray  # (N,) int64, index into VerifierConfig.colours; -1 for "none"
    raw_category: np.ndarray  # (N,) str: the world's own words, for the score ("" for none)
    raw_colour: np.ndarray
    attributes: np.ndarray  # (N, len(ATTRIBUTES)) float32: the object's rgb / 255 and log size (0 for none)


def _quaternion(yaw: float, roll: float, pitch: float) -> np.ndarray:
    """NED body attitude quaternion (w, x, y, z) from Z-Y-X Euler angles."""
    cy, sy = math.cos(yaw / 2), math.sin(yaw / 2)
    cp, sp = math.cos(pitch / 2), math.sin(pitch / 2)
    cr, sr = math.cos(roll / 2), math.sin(roll / 2)
    return np.array([cr * cp * cy + sr * sp * sy, sr * cp * cy - cr * sp * sy,
                     cr * sp * cy + sr * cp * sy, cr * cp * sy - sr * sp * cy])


def render_views(splits: tuple[str, ...], seed_base: int, worlds: int, rng: np.random.Generator,
                 randomize: bool, progress: bool = False, paint_share: float = 0.0) -> VerifierViews:
    """Views over ``worlds`` scenarios, taken in turn from each of ``splits``; ``paint_share`` of the objects
    repainted in a random RGB (their colour class OTHER, their raw colour PAINTED)."""
    # deferred: torch; tqdm, a [train] extra
    import torch
    from tqdm import tqdm

    from flightapp.policies.landing.verifier import NONE, OTHER, VerifierConfig, metric_view

    cfg = VerifierConfig()
    chunks: list[np.ndarray] = []
    images, alts, cats, cols, raw_cats, raw_cols, attrs = [], [], [], [], [], [], []

    def shoot(rig: CameraRig, north: float, east: float) -> None:
        alt = rng.uniform(*(LOW_ALTITUDE_M if rng.random() < LOW_SHARE else ALTITUDE_RANGE_M))
        tilt = np.radians(rng.uniform(-TILT_DEG, TILT_DEG, 2))
        q = _quaternion(rng.uniform(-math.pi, math.pi), float(tilt[0]), float(tilt[1]))
        images.append(rig.render_view("down", np.array([north, east, -alt]), q)[0])
        alts.append(alt)

    for i in tqdm(range(worlds), desc="render", unit="world", file=sys.stderr, disable=not progress):
        world = random_scenario(seed_base + i, splits[i % len(splits)]).world()
        if paint_share > 0:
            world = replace(world, objects=tuple(
                _Painted(**{f: getattr(o, f) for f in WorldObject.__dataclass_fields__}, paint=_paint(rng))
                if rng.random() < paint_share else o for o in world.objects))
        rig = CameraRig(world, ground_tint=random_ground_tint(rng) if randomize else None)
        centres = np.array([(o.north, o.east) for o in world.objects])
        for obj in world.objects:
            r, a = OBJECT_OFFSET_M * math.sqrt(rng.random()), rng.uniform(-math.pi, math.pi)
            shoot(rig, obj.north + r * math.cos(a), obj.east + r * math.sin(a))
            cats.append(cfg.categories.index(obj.category) if obj.category in cfg.category_words
                        else cfg.categories.index(OTHER))
            painted = isinstance(obj, _Painted)
            cols.append(cfg.colours.index(obj.colour) if obj.colour in cfg.colour_words and not painted
                        else cfg.colours.index(OTHER))
            raw_cats.append(obj.category)
            raw_cols.append(PAINTED if painted else obj.colour)
            attrs.append([*(c / 255.0 for c in obj.rgb), *np.log([obj.length, obj.width, obj.height])])
        shot = 0
        for _ in range(20 * EMPTY_PER_WORLD):
            if shot == EMPTY_PER_WORLD:
                break
            base = centres[rng.integers(len(centres))]
            r, a = rng.uniform(EMPTY_CLEAR_M, 30.0), rng.uniform(-math.pi, math.pi)
            n, e = base[0] + r * math.cos(a), base[1] + r * math.sin(a)
            if np.hypot(centres[:, 0] - n, centres[:, 1] - e).min() < EMPTY_CLEAR_M:
                continue
            shoot(rig, n, e)
            cats.append(cfg.categories.index(NONE))
            cols.append(-1)
            raw_cats.append("")
            raw_cols.append("")
            attrs.append([0.0] * 6)
            shot += 1
        if images and (len(images) >= 512 or i == worlds - 1):
            # resample as they come: 224 px views of 40k objects would not fit in memory
            x = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float()
            m = metric_view(x, torch.tensor(alts[-len(images):], dtype=torch.float32))
            done = m.round().clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1).numpy()
            chunks.append(done)
            images.clear()
    if not chunks:
        raise UserError("no views rendered: ask for at least one world")
    views = np.concatenate(chunks)
    return VerifierViews(views, np.array(alts, np.float32), np.array(cats), np.array(cols),
                         np.array(raw_cats), np.array(raw_cols), np.array(attrs, np.float32))


@dataclass(frozen=True)
class VerifierScore:
    """Held-out figures (percent): the landing decisions the check would take (flightapp/policies/landing/checks.py)."""

    category_accuracy: float  # all views, "none" and "other" included
    colour_accuracy: float  # object views
    own_accepted: float  # seen-vocabulary objects, named by their own colour and category
    other_category_rejected: float  # named by another seen category in their colour
    other_colour_rejected: float  # named by their category in another seen colour
    empty_rejected: float  # "none" views, any named words
    confusions: dict[str, float]  # "named <- shown": acceptance of each pair of seen categories


def predict(model, views: VerifierViews, batch: int = 256) -> tuple[np.ndarray, np.ndarray]:  # type: ignore[no-untyped-def]
    """Category and colour probabilities of every view."""
    import torch  # deferred: torch

    cats, cols = [], []
    with torch.inference_mode():
        for k in range(0, len(views.views), batch):
            x = torch.from_numpy(views.views[k:k + batch]).permute(0, 3, 1, 2).float()
            c, k2 = model.forward_metric(x, torch.from_numpy(views.altitude_m[k:k + batch]))
            cats.append(c.softmax(-1).numpy())
            cols.append(k2.softmax(-1).numpy())
    return np.concatenate(cats), np.concatenate(cols)


def score(model, views: VerifierViews, threshold: float) -> VerifierScore:  # type: ignore[no-untyped-def]
    """How the verifier's answers would decide landings on ``views`` (accept: flightapp/policies/landing/verifier.py Verdict)."""
    # deferred: loads torch
    from flightapp.policies.landing.verifier import NONE, SEEN_CATEGORIES, SEEN_COLOURS

    p_cat, p_col = predict(model, views)
    cfg = model.config
    something = 1.0 - p_cat[:, cfg.categories.index(NONE)]
    obj = views.colour >= 0
    seen = obj & np.isin(views.raw_category, SEEN_CATEGORIES) & np.isin(views.raw_colour, SEEN_COLOURS)
    cat_ok = p_cat[seen] >= threshold  # (n, categories): would accept this category word
    col_ok = p_col[seen] >= threshold
    own_c, own_k = views.category[seen], views.colour[seen]
    rows = np.arange(len(own_c))
    present = something[seen] > 0.5
    own = present & cat_ok[rows, own_c] & col_ok[rows, own_k]
    n_cat, n_col = len(SEEN_CATEGORIES), len(SEEN_COLOURS)
    other_cat = [(~(present[i] & cat_ok[i, j] & col_ok[i, own_k[i]])) for i in rows for j in range(n_cat)
                 if j != own_c[i]]
    other_col = [(~(present[i] & cat_ok[i, own_c[i]] & col_ok[i, j])) for i in rows for j in range(n_col)
                 if j != own_k[i]]
    conf = {}
    for a in range(n_cat):
        for b in range(n_cat):
            sel = own_c == b
            if a != b and sel.any():
                conf[f"{SEEN_CATEGORIES[a]} <- {SEEN_CATEGORIES[b]}"] = 100 * float(cat_ok[sel, a].mean())
    return VerifierScore(
        100 * float((p_cat.argmax(1) == views.category).mean()),
        100 * float((p_col[obj].argmax(1) == views.colour[obj]).mean()) if obj.any() else float("nan"),
        100 * float(own.mean()) if len(own) else float("nan"),
        100 * float(np.mean(other_cat)) if other_cat else float("nan"),
        100 * float(np.mean(other_col)) if other_col else float("nan"),
        100 * float((something[~obj] <= 0.5).mean()) if (~obj).any() else float("nan"),
        conf)


def train_verifier(train: VerifierViews, test: VerifierViews, steps: int, batch: int, lr: float, seed: int,
                   progress: bool = False):  # type: ignore[no-untyped-def]
    """A Verifier fitted to ``train``; prints the held-out category accuracy every 500 steps."""
    # deferred: torch; tqdm, a [train] extra
    import torch
    import torch.nn.functional as F
    from tqdm import tqdm

    from flightapp.policies.landing.verifier import Verifier, VerifierConfig

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    model = Verifier(VerifierConfig())
    opt = torch.optim.AdamW(model.parameters(), lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=max(steps, 20), pct_start=0.1)
    bar = tqdm(range(steps), desc="train", unit="step", file=sys.stderr, disable=not progress)
    model.train()
    for step in bar:
        idx = rng.choice(len(train.views), batch)
        x = torch.from_numpy(train.views[idx]).permute(0, 3, 1, 2).float()
        # any heading is as likely: quarter turns and mirror images are free extra views (the coordinate
        # channels are added after, so they stay put)
        x = torch.rot90(x, int(rng.integers(4)), dims=(2, 3))
        if rng.random() < 0.5:
            x = x.flip(3)
        cat_logits, col_logits = model.forward_metric(x, torch.from_numpy(train.altitude_m[idx]))
        col = torch.from_numpy(train.colour[idx])
        loss = F.cross_entropy(cat_logits, torch.from_numpy(train.category[idx]))
        loss = loss + F.cross_entropy(col_logits, col.clamp(min=0), reduction="none")[col >= 0].mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if (step + 1) % 500 == 0:
            model.eval()
            p_cat, _ = predict(model, test)
            model.train()
            bar.write(f"step {step + 1}: loss {float(loss.detach()):.3f}, held-out category accuracy "
                      f"{100 * float((p_cat.argmax(1) == test.category).mean()):.1f} %", file=sys.stderr)
    model.eval()
    return model


def fit_attribute_head(model, train: VerifierViews, steps: int, seed: int,  # type: ignore[no-untyped-def]
                       progress: bool = False, lr: float = 1e-3):
    """A copy of ``model`` (frozen) with an attribute head fitted to ``train``'s object views."""
    # deferred: torch; tqdm, a [train] extra
    import torch
    from tqdm import tqdm

    from flightapp.policies.landing.verifier import Verifier

    obj = np.flatnonzero(train.colour >= 0)
    if len(obj) == 0:
        raise UserError("no object views rendered: ask for more worlds")
    taught = sorted(set(train.raw_colour[obj]) - {PAINTED})
    out = Verifier(replace(model.config, taught_colours=tuple((n, *ALL_COLOURS[n]) for n in taught)))
    # a head ``model`` already has is not carried over: the fit starts afresh
    frozen = {k: v for k, v in model.state_dict().items() if not k.startswith("attribute_head.")}
    missing, unexpected = out.load_state_dict(frozen, strict=False)
    assert not unexpected and all(k.startswith("attribute_") for k in missing), (missing, unexpected)
    out.eval()
    torch.manual_seed(seed)
    # stem, features and views of three headings of each view (a quarter turn, a half turn mirrored):
    # any is as likely
    cache: list[tuple[torch.Tensor, torch.Tensor, torch.Tensor]] = []
    with torch.inference_mode():
        for turns, flip in ((0, False), (1, False), (2, True)):
            parts = []
            for k in range(0, len(obj), 256):
                x = torch.rot90(torch.from_numpy(train.views[obj[k:k + 256]]).permute(0, 3, 1, 2), turns,
                                dims=(2, 3))
                x = x.flip(3) if flip else x
                f, z = out.stem_and_features(x.float(), torch.from_numpy(train.altitude_m[obj[k:k + 256]]))
                parts.append((f.half(), z, x))
            cache.append(tuple(torch.cat([p[j] for p in parts]) for j in range(3)))  # type: ignore[misc]
    head = out.attribute_head
    head.feature_mean.copy_(cache[0][1].mean(0))
    head.feature_std.copy_(cache[0][1].std(0) + 1e-4)
    y = torch.from_numpy(train.attributes[obj])
    weight = torch.tensor([1.0, 1.0, 1.0, 0.5, 0.5, 0.5])  # a colour is checked more finely than a size
    opt = torch.optim.AdamW(head.parameters(), lr, weight_decay=0.01)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=max(steps, 20))
    gen = torch.Generator().manual_seed(seed)
    for step in tqdm(range(steps), desc="attributes", unit="step", file=sys.stderr, disable=not progress):
        f, z, x = cache[step % len(cache)]
        idx = torch.randint(len(z), (ATTRIBUTE_BATCH,), generator=gen)
        pred = head(f[idx].float(), z[idx], x[idx].float())
        loss = (((pred - y[idx]) ** 2) * weight).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    return out.eval()


def attribute_report(model, test: VerifierViews) -> list[str]:  # type: ignore[no-untyped-def]
    """What the attribute head reads on each held-out colour and kind, next to the lexicons' figures."""
    import torch  # deferred: torch

    attrs = []
    with torch.inference_mode():
        for k in range(0, len(test.views), 256):
            x = torch.from_numpy(test.views[k:k + 256]).permute(0, 3, 1, 2).float()
            attrs.append(model.read_metric(x, torch.from_numpy(test.altitude_m[k:k + 256]))[2].numpy())
    a = np.concatenate(attrs)
    lines = []
    for word in HELD_OUT_COLOURS:
        sel = test.raw_colour == word
        if sel.any():
            rgb, true = 255 * a[sel, :3], 255 * test.attributes[sel, :3]
            lines.append(f"{word} ({sel.sum()} views): read rgb {rgb.mean(0).round().astype(int).tolist()} "
                         f"(rendered {true[0].round().astype(int).tolist()}, lexicon "
                         f"{(255 * np.asarray(LEXICON_RGB[word])).round().astype(int).tolist()}), "
                         f"rms error {np.sqrt(((rgb - true) ** 2).mean()):.0f}")
    for word in HELD_OUT_CATEGORIES:
        sel = test.raw_category == word
        if sel.any():
            read, world = (" x ".join(f"{v:.1f}" for v in np.exp(x[sel, 3:].mean(0)))
                           for x in (a, test.attributes))
            lines.append(f"{word} ({sel.sum()} views): read {read} m (world {world}, lexicon "
                         f"{' x '.join(f'{v:.1f}' for v in SIZES_M[word])}), spread in log length "
                         f"{a[sel, 3].std():.2f}")
    return lines


def run(out: str, worlds: int = 3000, test_worlds: int = 300, splits: tuple[str, ...] = ("seen", "broad"),
        randomize: bool = False, attributes_for: str | None = None, steps: int = 5000, batch_size: int = 64,
        lr: float = 1e-3, seed: int = 0, threads: int = 0) -> int:
    """Render the views, train the verifier (or, given ``attributes_for``, only the attribute head of
    that verifier), write it to ``out`` and print the held-out scores."""
    # deferred: torch
    import torch

    from flightapp.policies.landing.verifier import save_verifier

    if threads:
        torch.set_num_threads(threads)
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    splits = tuple(splits)
    if attributes_for:
        return _fit_attributes(attributes_for, out, splits, worlds, test_worlds, randomize, steps, lr, seed,
                               rng, t0)
    train = render_views(splits, TRAIN_SEED_BASE, worlds, rng, randomize, progress=True)
    test = render_views(splits, TEST_SEED_BASE, test_worlds, rng, False, progress=True)
    print(f"rendered {len(train.views)} training and {len(test.views)} held-out views "
          f"in {time.perf_counter() - t0:.0f} s")
    model = train_verifier(train, test, steps, batch_size, lr, seed, progress=True)
    s = score(model, test, LandingCheckConfig().verifier_threshold)  # the learned check's bar
    save_verifier(model, Path(out), {"splits": " ".join(splits), "worlds": str(worlds),
                                     "steps": str(steps), "randomize": str(randomize)})
    print(f"held out: category {s.category_accuracy:.1f} %, colour {s.colour_accuracy:.1f} %; "
          f"own accepted {s.own_accepted:.1f} %, another category rejected "
          f"{s.other_category_rejected:.1f} %, another colour rejected {s.other_colour_rejected:.1f} %, "
          f"empty ground rejected {s.empty_rejected:.1f} %; {time.perf_counter() - t0:.0f} s in all")
    print("accepted, named <- shown: " + ", ".join(f"{k} {v:.0f} %" for k, v in s.confusions.items()))
    print(f"verifier: {out}")
    return 0


def _fit_attributes(attributes_for: str, out: str, splits: tuple[str, ...], worlds: int, test_worlds: int,
                    randomize: bool, steps: int, lr: float, seed: int, rng: np.random.Generator,
                    t0: float) -> int:
    # deferred: loads torch
    from flightapp.policies.landing.verifier import VerifierError, load_verifier, save_verifier

    try:
        base = load_verifier(attributes_for)
    except VerifierError as e:
        raise UserError(str(e)) from None
    train = render_views(splits, TRAIN_SEED_BASE, worlds, rng, randomize, progress=True,
                         paint_share=PAINT_SHARE)
    test = render_views(("unseen-object",), TEST_SEED_BASE, test_worlds, rng, False, progress=True)
    print(f"rendered {len(train.views)} training and {len(test.views)} unseen-object views "
          f"in {time.perf_counter() - t0:.0f} s")
    model = fit_attribute_head(base, train, steps, seed, progress=True, lr=lr)
    for line in attribute_report(model, test):
        print("held out: " + line)
    save_verifier(model, Path(out), {"attributes_for": str(attributes_for), "splits": " ".join(splits),
                                     "worlds": str(worlds), "steps": str(steps)})
    print(f"verifier with attribute head: {out} ({time.perf_counter() - t0:.0f} s in all)")
    return 0
