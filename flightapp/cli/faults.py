"""`flightapp faults`: the fault-injection matrix, one short mission per fault."""

from __future__ import annotations

import argparse

from flightapp.cli.arguments import ArgumentParser, output_file
from flightapp.common.errors import UserError
from flightapp.evaluation import fault_matrix
from flightapp.evaluation.fault_cases import CASES


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp faults", description=fault_matrix.__doc__,
                       formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--json", metavar="FILE", type=output_file, help="also write the outcomes as JSON")
    p.add_argument("--only", nargs="+", metavar="FAULT", help="run only these cases")
    p.add_argument("--no-mavlink", action="store_true", help="skip the real-time MAVLink cases")
    p.add_argument("--log-dir", help="keep each case's MCAP here (default: a temporary directory)")
    a = p.parse_args(argv)
    names = {c.name for c in CASES}
    if a.only:
        unknown = [n for n in a.only if n not in names]
        if unknown:
            raise UserError(f"unknown fault {unknown[0]!r} (choose from {', '.join(sorted(names))})")
    return fault_matrix.run(a.only, a.no_mavlink, a.log_dir, a.json)
