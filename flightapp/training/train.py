"""`flightapp train`: FreqNav's two training stages on `flightapp collect` shards.

Stage 1 trains perception (backbone or its LoRA, the router, the grounding queries and heads);
stage 2 freezes those features and trains the DiT flow-matching head and the stop head. AdamW,
lr 1e-4, weight decay 0.01 by default, as in the preprint. Checkpoints are safetensors plus the
config (flightapp/freqnav/checkpoint.py); the optimiser state and the data order position go into
`train_state.safetensors` + `train_state.json` beside it, so `--resume` continues exactly where a run
stopped. Deterministic for a seed on one process. Distributed with torchrun (DDP; gloo on CPU).
"""

from __future__ import annotations

import json
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.common.jpeg import decode_jpeg
from flightapp.freqnav.config import PRESETS
from flightapp.lexicon.colours import look_alike_names, rename_colour
from flightapp.training.collect import COLLECT_SEED_BASE
from flightapp.training.referents import category_cells, pair_mask, visible_pairs
from flightapp.training.size_view_pretrain import load_size_view
from mission.metrics import SUCCESS_RADIUS_M
from sim.scenario import (
    HELD_OUT_COLOURS,
    absent_target_instruction,
    parse_target,
    random_scenario,
    retarget_instruction,
)
from sim.world import ALL_COLOURS


class ShardDataset:
    """All shards of one or more dataset directories in memory (JPEG bytes + arrays); decodes per batch.

    ``stop_radius_m`` > 0 widens the stop label to every sample within that horizontal distance of
    the target (shards with ``target_distance``): the expert stops at 3 m, but a stop anywhere inside
    the 20 m success radius succeeds, and one positive per episode is too sparse for a small model.

    ``negatives`` > 0 turns that share of each batch into absent-target negatives: the instruction
    names a colour-category pair that exists nowhere in the episode's world (rebuilt from the
    collection seed), so target-visible and stop are 0 and there is no heatmap target; the action
    (unknown for such a target) is left out of the flow loss. Without them the model learns that the
    object of the named category in view is the target, whatever its colour.

    ``referents`` > 0 (shards with ``pair_cells``; flightapp/freqnav/referents.py) rewrites that share of the
    rest to name another object in view: target-visible 1, its cells as the target mask, no heatmap,
    stop or flow label (the expert flew to the real target). Stage 1 only, as it labels perception.
    ``referent_contrast`` > 0 makes that share of them name an object of the instruction's own colour
    and another category when one is in view: here categories differ only in size, and the closed-loop
    failures were landings on such an object, so that is the contrast the mask must learn.

    ``stop_referents`` > 0 (stage 2, the stop head) renames that share of the stop samples (the
    vehicle within the stop radius of the target) to another object of the world, one whose every
    copy lies over the success radius away from the vehicle: stop 0, no flow label. Closed loop, the
    failures were landings on a distractor that shares one attribute with the target; these samples
    are that state turned round (over one object, told the name of another).
    All three kinds are flagged ``negative`` (no expert action for the instruction as rewritten).
    """

    def __init__(self, directories: Path | list[Path], stop_radius_m: float = 0.0, negatives: float = 0.0,
                 referents: float = 0.0, stop_referents: float = 0.0, referent_contrast: float = 0.0,
                 colour_synonyms: float = 0.0) -> None:
        dirs = [Path(d) for d in (directories if isinstance(directories, list) else [directories])]
        shards = [(d, s) for d in dirs for s in sorted(d.glob("shard-*.npz"))]
        if not shards:
            raise UserError(f"no shard-*.npz in {', '.join(map(str, dirs))} (run flightapp collect first)")
        self.negatives = negatives
        self.referents = referents
        self.stop_referents = stop_referents
        self.referent_contrast = referent_contrast
        self.colour_synonyms = colour_synonyms
        self._look_alikes: dict[str, tuple[str, ...]] = {}
        if colour_synonyms > 0:
            self._look_alikes = look_alike_names(ALL_COLOURS, {c: ALL_COLOURS[c] for c in HELD_OUT_COLOURS})
        self._front: list[bytes] = []
        self._down: list[bytes] = []
        arrays: dict[str, list[np.ndarray]] = {}
        split_of = {d: _collected_split(d) for d in dirs}
        splits: list[str] = []
        for d, path in shards:
            with np.load(path, allow_pickle=False) as z:
                for view, store in (("front", self._front), ("down", self._down)):
                    data, off = z[f"{view}_jpeg"], z[f"{view}_offsets"]
                    store.extend(data[off[i]:off[i + 1]].tobytes() for i in range(len(off) - 1))
                for key in ("instruction", "state", "history", "action", "stop", "heatmap", "target_visible"):
                    arrays.setdefault(key, []).append(z[key])
                n = len(z["stop"])
                arrays.setdefault("episode", []).append(z["episode"] if "episode" in z.files else np.full(n, -1))
                dist = z["target_distance"] if "target_distance" in z.files else np.full(n, np.inf, np.float32)
                arrays.setdefault("target_distance", []).append(dist)
                has = "target_mask" in z.files
                arrays.setdefault("target_mask", []).append(z["target_mask"] if has else np.zeros((n, 16, 8), np.float32))
                arrays.setdefault("has_mask", []).append(np.full(n, float(has), np.float32))
                has_pairs = "pair_cells" in z.files
                arrays.setdefault("pair_cells", []).append(z["pair_cells"] if has_pairs
                                                           else np.zeros((n, 16, 8), np.uint64))
                arrays.setdefault("has_pairs", []).append(np.full(n, has_pairs))
                splits.extend([split_of[d]] * n)
        self.arrays = {k: np.concatenate(v) for k, v in arrays.items()}
        self._split = splits
        self._worlds: dict[tuple[str, int], Any] = {}
        if stop_radius_m > 0:
            near = self.arrays["target_distance"] <= stop_radius_m
            self.arrays["stop"] = np.maximum(self.arrays["stop"], near.astype(np.float32))
        self.size = len(self._front)

    def __len__(self) -> int:
        return self.size

    def _world(self, i: int):  # type: ignore[no-untyped-def]
        """Sample i's world (None when its collection seed does not give back its instruction)."""
        key = (self._split[i], int(self.arrays["episode"][i]))
        if key[1] < 0:
            return None
        if key not in self._worlds:
            scenario = random_scenario(COLLECT_SEED_BASE[key[0]] + key[1], key[0])
            ok = scenario.instruction == str(self.arrays["instruction"][i])
            self._worlds[key] = scenario.world() if ok else None
        return self._worlds[key]

    def batch(self, idx: np.ndarray, rng: np.random.Generator | None = None,
              negatives: bool = True, referents: bool = True, stop_referents: bool = True) -> dict[str, Any]:
        """Decoded samples idx; with `rng`, some become absent-target negatives (``self.negatives`` > 0),
        referent samples (``self.referents`` > 0) and stop referents (``self.stop_referents`` > 0), each
        kind unless its argument is False."""
        def decode(buf: bytes) -> np.ndarray:
            rgb = decode_jpeg(buf)
            if rgb is None:
                raise ValueError("a dataset frame is not a decodable JPEG")
            return rgb

        out: dict[str, Any] = {
            "front": np.stack([decode(self._front[i]) for i in idx]),
            "down": np.stack([decode(self._down[i]) for i in idx]),
            "instruction": [str(s) for s in self.arrays["instruction"][idx]],
        }
        for key in ("state", "history", "action", "stop", "heatmap", "target_visible", "target_mask", "has_mask"):
            out[key] = self.arrays[key][idx].copy()
        # what each cell shows, whatever the instruction names: negatives and referents leave it as is
        out["category_cells"] = category_cells(self.arrays["pair_cells"][idx])
        out["has_pairs"] = self.arrays["has_pairs"][idx].astype(np.float32)
        if rng is not None and negatives and self.negatives > 0:
            negative = np.zeros(len(idx), dtype=bool)
            for j, i in enumerate(idx):
                if rng.uniform() >= self.negatives or (world := self._world(int(i))) is None:
                    continue
                swapped = absent_target_instruction(out["instruction"][j], world, self._split[int(i)], rng)
                if swapped is not None:
                    out["instruction"][j], negative[j] = swapped, True
            out["stop"][negative] = 0.0
            out["target_visible"][negative] = 0.0
            out["heatmap"][negative] = 0.0  # no target to point at: heatmap_loss skips these
            out["target_mask"][negative] = 0.0  # the named object is in no cell: a label, whatever the shard
            out["has_mask"][negative] = 1.0
            out["negative"] = negative
        if rng is not None and referents and self.referents > 0:
            self._add_referents(idx, out, rng)
        if rng is not None and stop_referents and self.stop_referents > 0:
            self._add_stop_referents(idx, out, rng)
        if rng is not None and self.colour_synonyms > 0:
            self._rename_colours(out, rng)
        return out

    def _rename_colours(self, out: dict[str, Any], rng: np.random.Generator) -> None:
        """Name a share of the colours by a lexicon name of the same look (labels stay true): the model
        must then read the colour from the lexicon's RGB (config.colour_lexicon), as it has to for a
        colour word it never flew with."""
        for j, text in enumerate(out["instruction"]):
            if rng.uniform() < self.colour_synonyms and (renamed := rename_colour(text, self._look_alikes, rng)):
                out["instruction"][j] = renamed

    def _add_referents(self, idx: np.ndarray, out: dict[str, Any], rng: np.random.Generator) -> None:
        negative = out.get("negative", np.zeros(len(idx), dtype=bool))
        referent = np.zeros(len(idx), dtype=bool)
        for j, i in enumerate(idx):
            if negative[j] or not self.arrays["has_pairs"][i] or rng.uniform() >= self.referents:
                continue
            cells = self.arrays["pair_cells"][i]
            own = parse_target(out["instruction"][j])
            names = [p for p in visible_pairs(cells) if p != own]
            same_colour = [p for p in names if p[0] == own[0]]
            # No draw at 0: the batches (and so earlier recipes) stay what they were before the option.
            if same_colour and self.referent_contrast > 0 and rng.uniform() < self.referent_contrast:
                names = same_colour
            named = _rename(out["instruction"], j, names, rng)
            if named is None:
                continue
            referent[j] = True
            out["target_mask"][j] = pair_mask(cells, *named)
        out["stop"][referent] = 0.0  # not learnt from (stage 1), but no stale label either
        out["target_visible"][referent] = 1.0
        out["heatmap"][referent] = 0.0
        out["has_mask"][referent] = 1.0
        out["negative"] = negative | referent

    def _add_stop_referents(self, idx: np.ndarray, out: dict[str, Any], rng: np.random.Generator) -> None:
        negative = out.get("negative", np.zeros(len(idx), dtype=bool))
        renamed = np.zeros(len(idx), dtype=bool)
        for j, i in enumerate(idx):
            if negative[j] or out["stop"][j] < 0.5 or rng.uniform() >= self.stop_referents:
                continue
            if (world := self._world(int(i))) is None:
                continue
            own = parse_target(out["instruction"][j])
            # The vehicle is within target_distance of the target: a pair with a copy inside `reach` of
            # the target may be within the success radius of the vehicle, so it is no name to refuse.
            reach = SUCCESS_RADIUS_M + float(self.arrays["target_distance"][i])
            pairs = [(o.colour, o.category) for o in world.objects]
            near = {p for p, o in zip(pairs, world.objects)
                    if math.hypot(o.north - world.target_north, o.east - world.target_east) <= reach}
            named = _rename(out["instruction"], j, [p for p in dict.fromkeys(pairs) if p != own and p not in near], rng)
            if named is None:
                continue
            renamed[j] = True
            if self.arrays["has_pairs"][i]:
                out["target_mask"][j] = pair_mask(self.arrays["pair_cells"][i], *named)
                out["target_visible"][j] = float(out["target_mask"][j].any())
            else:  # where the named object is in view is not known: no perception label
                out["target_mask"][j], out["has_mask"][j], out["target_visible"][j] = 0.0, 0.0, 0.0
        out["stop"][renamed] = 0.0
        out["heatmap"][renamed] = 0.0
        out["negative"] = negative | renamed


def _rename(instructions: list[str], j: int, names: list[tuple[str, str]],
            rng: np.random.Generator) -> tuple[str, str] | None:
    """Rewrite instruction j to name one of `names` (colour, category), picked by rng; that pair, or
    None (no names, or an instruction whose words the rewrite cannot replace)."""
    if not names:
        return None
    colour, category = names[int(rng.integers(len(names)))]
    rewritten = retarget_instruction(instructions[j], colour, category)
    if rewritten is None:
        return None
    instructions[j] = rewritten
    return colour, category


def _collected_split(directory: Path) -> str:
    """The split a `flightapp collect` directory was collected from (its meta.json), "seen" if unrecorded."""
    meta = directory / "meta.json"
    runs = json.loads(meta.read_text()).get("runs", []) if meta.exists() else []
    found = {r.get("split", "seen") for r in runs} or {"seen"}
    if len(found) > 1:
        raise UserError(f"{directory} mixes splits {sorted(found)}: collect each split into its own directory")
    return found.pop()


@dataclass
class TrainArgs:
    data: Path | list[Path]
    out: Path
    preset: str = "tiny"
    routed: bool = True
    stage1_steps: int = 2000
    stage2_steps: int = 2000
    batch_size: int = 32
    lr: float = 1e-4
    weight_decay: float = 0.01
    seed: int = 0
    save_every: int = 500
    resume: bool = False
    threads: int = 0
    stop_after: int | None = None  # steps this invocation; then save and exit (--resume continues)
    init: Path | None = None  # fine-tune from this checkpoint's weights and config (e.g. after DAgger)
    stop_radius_m: float = 0.0  # widen the stop label (ShardDataset)
    negatives: float = 0.0  # share of absent-target negatives per batch (ShardDataset)
    referents: float = 0.0  # share of the rest rewritten to name another object in view (stage 1)
    stop_referents: float = 0.0  # share of the stop samples renamed to an object elsewhere: stop 0 (stage 2)
    referent_contrast: float = 0.0  # share of the referents naming a same-colour other-category object in view
    grid_mask_queries: bool = False  # feed the grid mask head's logits into the grounding queries (config)
    film: bool = False  # FiLM-condition the tiny vision encoder on the instruction (added to --init too)
    colour_lexicon: bool = False  # add the colour lexicon's RGB to the instruction tokens (added to --init too)
    size_altitude: bool = False  # the size lexicon's projection also reads log altitude (config)
    size_lexicon: bool = False  # add the named noun's log size to the text tokens (added to --init too)
    colour_synonyms: float = 0.0  # share of instructions whose colour is renamed by a look-alike lexicon name
    target_mask: float = 0.0  # > 0: add the target-mask head with this loss weight (grounding.py)
    grounded_source: str | None = None  # set config.grounded_source ("head" | "heatmap" | "mask")
    new_lr: float | None = None  # lr of the modules --init's checkpoint lacks (zero-initialised ones learn slowly)
    grid_mask: float = 0.0  # > 0: add the grid target-mask head with this loss weight (model.py)
    route_info: float = 0.0  # > 0: the routing information loss with this weight (stage 1; config)
    router_lr: float | None = None  # lr of the router's text projection (default: lr)
    joint: bool = False  # stage 1 trains everything on all losses (model stage 0), so the action losses shape perception
    near_weight: float = 1.0  # stage 1 draws samples within the success radius W times as often
    grid_attention: bool = False  # add the self-attention block over the view grids (added to --init too)
    size_view: bool = False  # add the size-normalised second look at the down view (added to --init too)
    size_view_init: Path | None = None  # its CNN and FiLM from flightapp pretrain-size-view, frozen
    category: float = 0.0  # > 0: add the per-cell category head with this loss weight (config.category_weight)
    ema: float = 0.0  # > 0: each stage ends on the exponential moving average of its weights, this decay


def _init_config(init: Path) -> dict[str, Any]:
    """--init's config.json as written (an unreadable one is load_checkpoint's to report)."""
    try:
        return json.loads((init / "config.json").read_text())
    except (OSError, ValueError):
        return {}


def _dist():  # type: ignore[no-untyped-def]
    """(rank, world_size, is_distributed) from torchrun's environment."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    return rank, world, world > 1


def train(args: TrainArgs) -> Path:
    """Run both stages (resuming if asked); returns the final checkpoint directory."""
    if args.size_view_init and args.init is None:  # here, not in main: TrainArgs callers too
        raise UserError("--size-view-init's FiLM reads a trained text projection: "
                        "add the --init it was pretrained on")
    # deferred: torch
    import torch
    import torch.distributed as dist

    from flightapp.freqnav.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
    from flightapp.freqnav.model import FreqNavModel

    rank, world, distributed = _dist()
    if distributed:
        dist.init_process_group("gloo" if not torch.cuda.is_available() else "nccl")
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    torch.use_deterministic_algorithms(True, warn_only=True)
    data = ShardDataset(args.data, args.stop_radius_m, args.negatives, args.referents, args.stop_referents,
                        args.referent_contrast, args.colour_synonyms)
    out = args.out
    try:  # now, not when stage 1 first saves
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise UserError(f"cannot create the checkpoint folder {out}: {e.strerror}") from None
    state_path = out / "train_state.json"
    new_names: set[str] = set()  # parameters --init's checkpoint lacks (they train at --new-lr)
    if args.resume and state_path.exists():
        state = json.loads(state_path.read_text())
        try:
            model = load_checkpoint(out, verify_hash=False)
        except CheckpointError as e:
            raise UserError(f"--resume: {e}") from None
        new_names = set(state.get("new_params", []))
    else:
        state = {"stage": 1, "step": 0, "history": []}
        changes: dict[str, Any] = {}
        if args.film:
            changes["film"] = True
        if args.colour_lexicon:
            changes["colour_lexicon"] = True
        if args.size_lexicon:
            changes["size_lexicon"] = True
        if args.size_altitude:
            changes["size_altitude"] = True
        if args.target_mask > 0:
            changes["target_mask_weight"] = args.target_mask
        if args.grid_mask > 0:
            changes["grid_mask_weight"] = args.grid_mask
        if args.grid_mask_queries:
            changes["grid_mask_to_queries"] = True
        if args.grounded_source:
            changes["grounded_source"] = args.grounded_source
        if args.route_info > 0:
            changes["route_info_weight"] = args.route_info
        if args.category > 0:
            changes["category_weight"] = args.category
        if args.grid_attention:
            changes["grid_attention"] = True
        if args.size_view or args.size_view_init:
            changes["size_view"] = True
        if args.size_view_init:
            changes["size_view_frozen"] = True
        if args.init is not None:
            from safetensors import safe_open  # deferred: safetensors, a [policy] extra

            init_config = _init_config(args.init)
            narrower = init_config.get("size_lexicon") and not init_config.get("size_altitude")
            if args.size_altitude and narrower:
                raise UserError(f"--size-altitude widens the size lexicon {args.init} already has: "
                                "start from a checkpoint without it")
            try:
                model = load_checkpoint(args.init, config_changes=changes or None)
            except CheckpointError as e:
                raise UserError(f"--init: {e}") from None
            if args.size_view_init:
                from flightapp.freqnav.checkpoint import read_meta  # deferred: loads torch

                load_size_view(model, args.size_view_init, read_meta(args.init).get("sha256"))
            with safe_open(str(args.init / "model.safetensors"), framework="pt") as f:
                new_names = set(model.state_dict()) - set(f.keys()) - model.extra_weight_exclusions()
        elif args.preset not in PRESETS:
            raise UserError(f"unknown preset {args.preset!r} (choose from {', '.join(PRESETS)})")
        else:
            model = FreqNavModel(PRESETS[args.preset](routed=args.routed, **changes))
        if args.route_info > 0 and not model.config.routed:
            raise UserError("--route-info shapes the router's choice: the unrouted model has none")
        # Stop labels are rare (one per episode, more with --stop-radius): weight them up by the
        # imbalance so the head learns them; predict() subtracts log(weight) again.
        pos = float(data.arrays["stop"].mean())
        model.config = model.config.replace(stop_pos_weight=float(min(50.0, (1 - pos) / max(pos, 1e-3))))
        state["new_params"] = sorted(new_names)
    device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    model.to(device)
    steps_for = {1: args.stage1_steps, 2: args.stage2_steps}
    # Where landing is decided (within the success radius) is ~14 % of the samples, and the closed-loop
    # failures are landings there on the wrong object: stage 1 (perception) can see those frames more often.
    near_weights = None
    if args.near_weight != 1.0:
        near_weights = np.where(data.arrays["target_distance"] <= SUCCESS_RADIUS_M, args.near_weight, 1.0)
    t0 = time.perf_counter()
    done_here = 0
    while state["stage"] <= 2:
        stage = state["stage"]
        model.set_stage(0 if args.joint and stage == 1 else stage)
        params = [p for p in model.parameters() if p.requires_grad]
        # three learning rates: --new-lr for what --init lacked, --router-lr for the routing projection
        # (a 6 x 384 linear map that moves too slowly at the backbone's rate), --lr for the rest
        def group(name: str) -> str:
            return "fresh" if name in new_names else "router" if name.startswith("router.route.") else "rest"

        named = [(n, p) for n, p in model.named_parameters() if p.requires_grad]
        lrs = {"rest": args.lr, "fresh": args.new_lr or args.lr, "router": args.router_lr or args.lr}
        groups = [{"params": [p for n, p in named if group(n) == g], "lr": lr} for g, lr in lrs.items()]
        groups = [g for g in groups if g["params"]]
        opt = torch.optim.AdamW(groups, lr=args.lr, weight_decay=args.weight_decay)
        if args.resume and state["step"] > 0:
            _load_opt(opt, out / "train_state.safetensors")
        ema = _ema(model, args.ema, out / EMA_STATE if args.resume and state["step"] > 0 else None)
        net = model
        if distributed:
            net = torch.nn.parallel.DistributedDataParallel(model, find_unused_parameters=True)
        total = steps_for[stage]
        bar = _bar(total, state["step"], f"stage {stage}", rank == 0)
        model.train()
        while state["step"] < total:
            idx = _batch_indices(len(data), args.batch_size, args.seed, stage, state["step"], rank, world,
                                 near_weights if stage == 1 else None)
            # Noise (Gumbel, flow time, eps) is a function of (seed, stage, step, rank) too: resumes are exact.
            torch.manual_seed(((args.seed * 7 + stage) * 1_000_003 + state["step"]) * 16 + rank)
            batch = data.batch(idx, np.random.default_rng([args.seed, stage, state["step"], rank]),
                               referents=stage == 1, stop_referents=stage == 2)
            # Under DDP the gradient all-reduce hooks into the wrapper's forward (= forward_train).
            losses = net(batch) if distributed else model.forward_train(batch)
            opt.zero_grad(set_to_none=True)
            losses["total"].backward()
            torch.nn.utils.clip_grad_norm_(params, 1.0)
            opt.step()
            if ema is not None:
                ema.update_parameters(model)
            state["step"] += 1
            if state["step"] % 25 == 0 or state["step"] == total:
                rec = {k: round(float(v.detach()), 4) for k, v in losses.items()}
                rec.update(stage=stage, step=state["step"], seconds=round(time.perf_counter() - t0, 1))
                state["history"].append(rec)
                bar.set_postfix({k: rec[k] for k in ("flow", "stop", "heatmap") if k in rec})
            bar.update(1)
            done_here += 1
            budget_spent = args.stop_after is not None and done_here >= args.stop_after
            if rank == 0 and (state["step"] % args.save_every == 0 or state["step"] == total or budget_spent):
                _save(model, opt, state, out, args, save_checkpoint, ema)
            if budget_spent and state["step"] < total:
                bar.close()
                if distributed:
                    dist.destroy_process_group()
                return out
        bar.close()
        if ema is not None:
            # What the next stage builds on (stage 2's frozen features) and what the checkpoint holds.
            model.load_state_dict(ema.module.state_dict())
        state["stage"] += 1
        state["step"] = 0
        if rank == 0:
            _save(model, None, state, out, args, save_checkpoint)
    if distributed:
        dist.barrier()
        dist.destroy_process_group()
    return out


def _batch_indices(n: int, bs: int, seed: int, stage: int, step: int, rank: int, world: int,
                   weights: np.ndarray | None = None) -> np.ndarray:
    """The data order is a pure function of (seed, stage, epoch, step): resuming replays it exactly.
    With `weights` an epoch is n draws with replacement in proportion to them, not a permutation."""
    per_epoch = max(1, n // (bs * world))
    epoch, pos = divmod(step, per_epoch)
    rng = np.random.default_rng([seed, stage, epoch])
    order = rng.permutation(n) if weights is None else rng.choice(n, size=n, p=weights / weights.sum())
    start = (pos * world + rank) * bs
    return order[start:start + bs] if start + bs <= n else order[:bs]


EMA_STATE = "train_state_ema.safetensors"


def _ema(model, decay: float, resume_from: Path | None):  # type: ignore[no-untyped-def]
    """The stage's weight average (torch's AveragedModel), or None without --ema; restored on a resume."""
    if decay <= 0:
        return None
    # deferred: safetensors, a [policy] extra; torch
    from safetensors.torch import load_file
    from torch.optim.swa_utils import AveragedModel, get_ema_multi_avg_fn

    ema = AveragedModel(model, multi_avg_fn=get_ema_multi_avg_fn(decay))
    if resume_from is not None and resume_from.exists():
        tensors = load_file(str(resume_from))
        tensors["n_averaged"] = tensors["n_averaged"].reshape(())  # safetensors keeps no 0-d tensors
        ema.load_state_dict(tensors)
    return ema


def _save(model, opt, state: dict[str, Any], out: Path, args: TrainArgs, save_checkpoint,  # type: ignore[no-untyped-def]
          ema=None) -> None:
    from safetensors.torch import save_file  # deferred: safetensors, a [policy] extra

    meta = {"trained_by": "flightapp train", "preset": args.preset, "routed": model.config.routed, "seed": args.seed,
            "data": ",".join(map(str, args.data)) if isinstance(args.data, list) else str(args.data),
            "init": str(args.init) if args.init else None, "stop_radius_m": args.stop_radius_m, "stage1_steps": args.stage1_steps, "stage2_steps": args.stage2_steps,
            "batch_size": args.batch_size, "lr": args.lr, "weight_decay": args.weight_decay,
            "new_lr": args.new_lr, "router_lr": args.router_lr, "negatives": args.negatives, "referents": args.referents,
            "stop_referents": args.stop_referents, "referent_contrast": args.referent_contrast,
            "joint": args.joint, "colour_synonyms": args.colour_synonyms, "near_weight": args.near_weight,
            "category": args.category, "grid_attention": args.grid_attention, "ema": args.ema,
            "size_view": args.size_view,
            "size_view_init": str(args.size_view_init) if args.size_view_init else None,
            "train_seconds": state["history"][-1]["seconds"] if state["history"] else 0.0}
    save_checkpoint(model, out, meta)
    if opt is not None:
        tensors = {}
        for i, (pid, st) in enumerate(opt.state_dict()["state"].items()):
            for k, v in st.items():
                tensors[f"{pid}.{k}"] = v.detach().reshape(-1).clone() if v.ndim == 0 else v.detach().clone()
        save_file(tensors, str(out / "train_state.safetensors"))
    if ema is not None:
        averaged = {k: v.detach().reshape(1) if v.ndim == 0 else v.detach().contiguous() for k, v in ema.state_dict().items()}
        save_file(averaged, str(out / EMA_STATE))
    (out / "train_state.json").write_text(json.dumps(state))


def _load_opt(opt, path: Path) -> None:  # type: ignore[no-untyped-def]
    from safetensors.torch import load_file  # deferred: safetensors, a [policy] extra

    if not path.exists():
        return
    tensors = load_file(str(path))
    sd = opt.state_dict()
    params = [p for group in opt.param_groups for p in group["params"]]
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        pid, name = key.split(".", 1)
        # safetensors keeps no 0-d tensors: restore each buffer to its parameter's shape.
        state.setdefault(int(pid), {})[name] = v.reshape(()) if name == "step" else v.reshape(params[int(pid)].shape)
    sd["state"] = state
    opt.load_state_dict(sd)


def _bar(total: int, initial: int, desc: str, enabled: bool):  # type: ignore[no-untyped-def]
    from tqdm import tqdm  # deferred: tqdm, a [train] extra

    return tqdm(total=total, initial=initial, desc=desc, unit="step", file=sys.stderr, disable=not enabled)


def run(args: TrainArgs) -> Path:
    """`train`, then print the checkpoint's directory (once, from the first process under torchrun)."""
    out = train(args)
    if _dist()[0] == 0:
        print(f"checkpoint: {out}")
    return out
