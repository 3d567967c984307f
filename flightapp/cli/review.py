"""`flightapp review FILE.mcap`: post-flight summary and Flight-Review-style plot of a mission log."""

from __future__ import annotations

import argparse
import json

from flightapp.cli.arguments import ArgumentParser
from flightapp.logs import review
from flightapp.logs.plot import plot


def build_parser() -> argparse.ArgumentParser:
    p = ArgumentParser(
        prog="flightapp review", description=review.__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("file", help="mission log (.mcap), finalised or truncated")
    p.add_argument("--plot", metavar="OUT.png", help="also draw a Flight-Review-style figure")
    p.add_argument("--json", action="store_true", help="print the summary as one JSON object")
    return p


def main(argv: list[str]) -> int:
    args = build_parser().parse_args(argv)
    data = review.load(args.file)
    summary = review.summarise_data(data)
    if args.plot:
        summary["plot"] = str(plot(data, args.plot, summary))
    if args.json:
        print(json.dumps(summary))
    else:
        print(review.format_summary(summary))
        if args.plot:
            print(f"  plot      {summary['plot']}")
    return 0
