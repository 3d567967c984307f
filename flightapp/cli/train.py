"""`flightapp train`: FreqNav's two training stages on `flightapp collect` shards."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from flightapp.cli.arguments import ArgumentParser, float_above, int_in
from flightapp.common.errors import UserError
from flightapp.training import train
from flightapp.training.train import TrainArgs


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp train", description=train.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", nargs="+", default=["data/seen"],
                   help="dataset directories from flightapp collect")
    p.add_argument("--init", help="fine-tune from this checkpoint (its config, e.g. routed, is kept)")
    p.add_argument("--stop-radius", type=float, default=0.0,
                   help="also label stop within this horizontal distance of the target (m; 0 = expert's)")
    p.add_argument("--negatives", type=float, default=0.0,
                   help="share of each batch turned into absent-target negatives (0..0.9; see ShardDataset)")
    p.add_argument("--referents", type=float, default=0.0,
                   help="share of the rest rewritten to name another object in view, with its cells as the "
                        "target mask (stage 1; shards with pair_cells; see ShardDataset)")
    p.add_argument("--near-weight", type=float, default=1.0,
                   help="stage 1 draws samples within the success radius W times as often (1..10)")
    p.add_argument("--referent-contrast", type=float, default=0.0,
                   help="share of the referents that name an object of the instruction's colour and another "
                        "category when one is in view (0..1; see ShardDataset)")
    p.add_argument("--stop-referents", type=float, default=0.0,
                   help="share of the stop samples renamed to an object elsewhere in the world, stop 0 "
                        "(stage 2; see ShardDataset)")
    p.add_argument("--colour-lexicon", action="store_true",
                   help="add the named colour's RGB from a colour lexicon (CSS4) to the instruction tokens "
                        "(new, or added to --init; tiny backbone)")
    p.add_argument("--size-lexicon", action="store_true",
                   help="add the named noun's typical size from a general size lexicon to the instruction "
                        "tokens (new, or added to --init; tiny backbone)")
    p.add_argument("--size-altitude", action="store_true",
                   help="the size lexicon's projection also reads log altitude, so the named size can be "
                        "put into pixels (needs --size-lexicon; not added to an --init that has the lexicon)")
    p.add_argument("--colour-synonyms", type=float, default=0.0,
                   help="share of instructions whose colour word is renamed by a lexicon name of the same "
                        "look (needs --colour-lexicon)")
    p.add_argument("--film", action="store_true",
                   help="FiLM-condition the tiny vision encoder on the instruction (new, or added to --init)")
    p.add_argument("--target-mask", type=float, default=0.0,
                   help="add the per-cell target-mask head with this loss weight (needs shards with "
                        "target_mask)")
    p.add_argument("--grid-mask", type=float, default=0.0,
                   help="add the target-mask head on the view grids (before the router) with this loss "
                        "weight")
    p.add_argument("--grid-attention", action="store_true",
                   help="add self-attention over each view's 8 x 8 cells after the CNN (new, or added to "
                        "--init; tiny backbone)")
    p.add_argument("--size-view", action="store_true",
                   help="add a second look at the down view magnified so the named noun's typical size is "
                        "always the same in pixels (new, or added to --init; tiny backbone)")
    p.add_argument("--size-view-init", metavar="FILE",
                   help="--size-view with its CNN and FiLM from flightapp pretrain-size-view (kept frozen; "
                        "needs the --init it was pretrained on)")
    p.add_argument("--category", type=float, default=0.0,
                   help="add a head on the view grids naming the category of each cell that shows one "
                        "(softmax; shards with pair_cells), with this loss weight (stage 1; new, or added to "
                        "--init)")
    p.add_argument("--ema", type=float, default=0.0,
                   help="keep an exponential moving average of the weights with this decay (e.g. 0.998); "
                        "each stage ends on it (0 = off; it holds a second copy of the whole model)")
    p.add_argument("--grounded-source", choices=("head", "heatmap", "mask"),
                   help="what the policy's grounded signal comes from (default: the checkpoint's / head)")
    p.add_argument("--grid-mask-queries", action="store_true",
                   help="each grounding query also gets its cell's grid-mask logit (needs a grid mask head)")
    p.add_argument("--route-info", type=float, default=0.0,
                   help="stage 1: add log K - I(instruction; bank) with this weight, so the router's bank "
                        "choice depends on the target (not in the preprint; routed only)")
    p.add_argument("--router-lr", type=float,
                   help="learning rate of the router's text projection (default: --lr)")
    p.add_argument("--new-lr", type=float, help="learning rate of modules --init lacks (default: --lr)")
    p.add_argument("--joint", action="store_true",
                   help="stage 1 trains the whole model on all losses (not the preprint's split; stage 2 "
                        "follows)")
    p.add_argument("--out", default="runs/freqnav-tiny", help="checkpoint directory")
    p.add_argument("--preset", default="tiny")
    p.add_argument("--unrouted", action="store_true", help="the ablation: all 128 visual tokens")
    p.add_argument("--stage1-steps", type=int_in(0), default=2000)
    p.add_argument("--stage2-steps", type=int_in(0), default=2000)
    p.add_argument("--batch-size", type=int_in(1), default=32)
    p.add_argument("--lr", type=float_above(0.0), default=1e-4)
    p.add_argument("--weight-decay", type=float_above(0.0, inclusive=True), default=0.01)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--save-every", type=int_in(1), default=500)
    p.add_argument("--resume", action="store_true", help="continue the run in --out")
    p.add_argument("--threads", type=int_in(0), default=0, help="torch CPU threads (0 = torch's default)")
    p.add_argument("--stop-after", type=int_in(1), help="train this many steps now, then save (resume later)")
    a = p.parse_args(argv)
    if not 0 <= a.stop_radius < 20:
        raise UserError("--stop-radius must be in [0, 20) m (the success radius)")
    if not 0 <= a.negatives <= 0.9:
        raise UserError("--negatives must be in [0, 0.9]")
    if not 0 <= a.referents <= 0.9:
        raise UserError("--referents must be in [0, 0.9]")
    if not 0 <= a.referent_contrast <= 1:
        raise UserError("--referent-contrast must be in [0, 1]")
    if a.referent_contrast > 0 and a.referents <= 0:
        raise UserError("--referent-contrast weights the referents: add --referents F")
    if not (math.isfinite(a.near_weight) and 1 <= a.near_weight <= 10):
        raise UserError("--near-weight must be in [1, 10]")
    if not (math.isfinite(a.category) and 0 <= a.category <= 10):
        raise UserError("--category must be in [0, 10]")
    if not (math.isfinite(a.ema) and 0 <= a.ema < 1):
        raise UserError("--ema must be in [0, 1)")
    if not 0 <= a.stop_referents <= 0.9:
        raise UserError("--stop-referents must be in [0, 0.9]")
    if a.router_lr is not None and not (math.isfinite(a.router_lr) and a.router_lr > 0):
        raise UserError("--router-lr must be a positive number")
    if not 0 <= a.route_info <= 10:
        raise UserError("--route-info must be in [0, 10]")
    if not 0 <= a.colour_synonyms <= 1:
        raise UserError("--colour-synonyms must be in [0, 1]")
    if a.size_altitude and not a.size_lexicon:
        raise UserError("--size-altitude scales the size lexicon: add --size-lexicon")
    if a.colour_synonyms > 0 and not a.colour_lexicon:
        raise UserError("--colour-synonyms renames colours the model can then only read from "
                        "--colour-lexicon")
    if a.referents > 0 and a.target_mask <= 0 and a.grid_mask <= 0 and not a.init:
        raise UserError("--referents labels the target mask: add --target-mask W (or --grid-mask W)")
    args = TrainArgs([Path(d) for d in a.data], Path(a.out), a.preset, not a.unrouted, a.stage1_steps,
                     a.stage2_steps, a.batch_size, a.lr, a.weight_decay, a.seed, a.save_every, a.resume,
                     a.threads, a.stop_after, Path(a.init) if a.init else None, a.stop_radius, a.negatives,
                     film=a.film, target_mask=a.target_mask, grounded_source=a.grounded_source,
                     new_lr=a.new_lr,
                     colour_lexicon=a.colour_lexicon, size_lexicon=a.size_lexicon,
                     size_altitude=a.size_altitude, colour_synonyms=a.colour_synonyms,
                     grid_mask=a.grid_mask, joint=a.joint, referents=a.referents,
                     grid_mask_queries=a.grid_mask_queries, stop_referents=a.stop_referents,
                     referent_contrast=a.referent_contrast, route_info=a.route_info,
                     router_lr=a.router_lr, near_weight=a.near_weight, category=a.category,
                     grid_attention=a.grid_attention, ema=a.ema, size_view=a.size_view,
                     size_view_init=Path(a.size_view_init) if a.size_view_init else None)
    train.run(args)
    return 0
