"""`flightapp replay FILE.mcap`: re-run a policy on a log's observations and report where it differs."""

from __future__ import annotations

import argparse

from flightapp.cli.arguments import ArgumentParser
from flightapp.logs import replay


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="flightapp replay", description=replay.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", help="mission log (.mcap)")
    p.add_argument(
        "--policy",
        help="policy name (baseline, oracle, random, fixed) or checkpoint path; "
        "default: the policy that flew the log",
    )
    p.add_argument("--tol-dx", type=float, default=1.0, help="waypoint dx tolerance, m (default 1.0)")
    p.add_argument("--tol-dz", type=float, default=1.0, help="waypoint dz tolerance, m (default 1.0)")
    p.add_argument("--tol-dyaw", type=float, default=0.2, help="waypoint dyaw tolerance, rad (default 0.2)")
    p.add_argument(
        "--min-agreement",
        type=float,
        default=0.9,
        help="fraction of steps whose waypoint must be within tolerance (default 0.9)",
    )
    p.add_argument(
        "--min-stop-agreement",
        type=float,
        default=0.9,
        help="fraction of steps whose stop decision must agree (default 0.9)",
    )
    p.add_argument("--json", action="store_true", help="print {summary, steps, pass} as one JSON object")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    return replay.run(args.file, args.policy, args.tol_dx, args.tol_dz, args.tol_dyaw, args.min_agreement,
                      args.min_stop_agreement, args.json)
