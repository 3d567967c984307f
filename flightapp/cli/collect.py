"""`flightapp collect`: expert demonstrations (noise injection, DAgger) for `flightapp train`."""

from __future__ import annotations

import argparse
from pathlib import Path

from flightapp.cli.arguments import ArgumentParser, int_in
from flightapp.common.errors import UserError
from flightapp.training import collect
from flightapp.training.collect import COLLECT_SEED_BASE


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp collect", description=collect.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", default="data/seen", help="dataset directory (shards are appended)")
    p.add_argument("--split", default="seen", choices=list(COLLECT_SEED_BASE),
                   help="wide: the seen words and many more; broad: wide and ~60 more categories (training "
                        "only; none held out)")
    p.add_argument("--episodes", type=int, default=400)
    p.add_argument("--start-index", type=int_in(0), default=0,
                   help="first episode index (to extend a dataset)")
    p.add_argument("--workers", type=int_in(1), default=2)
    p.add_argument("--noise", type=float, default=0.3, help="probability of a perturbed executed action")
    p.add_argument("--dagger", metavar="CHECKPOINT", help="execute this learner's actions (DAgger)")
    p.add_argument("--beta", type=float, default=0.5, help="DAgger: probability of executing the expert")
    p.add_argument("--max-steps", type=int_in(1), default=150)
    p.add_argument("--search-fraction", type=float, default=0.0,
                   help="share of episodes flown without an area prior: the mission's search pattern, "
                        "labelled by an expert that searches until it sees the target")
    p.add_argument("--randomize", action="store_true",
                   help="domain randomisation: random ground colour gains per episode")
    args = p.parse_args(argv)
    if args.episodes < 1 or not all(0 <= v <= 1 for v in (args.noise, args.beta, args.search_fraction)):
        raise UserError("--episodes >= 1; --noise, --beta and --search-fraction in [0, 1]")
    meta = collect.collect(Path(args.out), args.split, args.episodes, args.workers, args.noise,
                           args.beta if args.dagger else 1.0, args.dagger, args.max_steps, args.start_index,
                           args.search_fraction, args.randomize)
    print(f"{args.out}: {meta['samples']} samples in all ({meta['runs'][-1]['samples']} new, "
          f"{meta['runs'][-1]['seconds']} s)")
    return 0
