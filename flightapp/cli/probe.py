"""`flightapp probe`: open-loop check of whether FreqNav grounds the described object or its category."""

from __future__ import annotations

import argparse

from flightapp.cli.arguments import ArgumentParser
from flightapp.common.errors import UserError
from flightapp.policies.registry import SHIPPED_CHECKPOINTS
from flightapp.training import grounding_probe


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp probe", description=grounding_probe.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--checkpoint", default=str(SHIPPED_CHECKPOINTS["freqnav"]),
                   help="FreqNav checkpoint directory (default: the shipped routed one)")
    p.add_argument("--data", nargs="+", required=True, help="dataset directories from flightapp collect")
    p.add_argument("--samples", type=int, default=96, help="visible-target samples to probe")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--max-distance", type=float, default=float("inf"),
                   help="only samples within this horizontal distance of the target, m (where landing is "
                        "decided)")
    a = p.parse_args(argv)
    if a.samples < 1:
        raise UserError("--samples must be at least 1")
    return grounding_probe.run(a.checkpoint, a.data, a.samples, a.seed, a.max_distance)
