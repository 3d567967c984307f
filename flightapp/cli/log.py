"""`flightapp log info FILE` and `flightapp log repair FILE [-o OUT]`: inspect or salvage an MCAP log."""

from __future__ import annotations

import json
from pathlib import Path

from flightapp.cli.arguments import ArgumentParser, output_file
from flightapp.common.errors import UserError
from flightapp.logs.reader import NotMcapError, inspect, repair


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp log", description=__doc__)
    sub = p.add_subparsers(dest="action", required=True)
    info = sub.add_parser("info", help="topics, message counts, finalised or truncated")
    info.add_argument("file")
    info.add_argument("--json", action="store_true")
    rep = sub.add_parser("repair", help="rewrite a truncated log (killed process) as an indexed, finalised file")
    rep.add_argument("file")
    rep.add_argument("-o", "--output", type=output_file,
                     help="output path (default FILE with .repaired.mcap)")
    args = p.parse_args(argv)

    src = Path(args.file)
    if not src.is_file():
        raise UserError(f"no such file: {src}")
    try:
        if args.action == "info":
            li = inspect(src)
            if args.json:
                print(json.dumps({"finalised": li.finalised, "message_count": li.message_count, "topics": li.topics,
                                  "duration_s": _duration(li), "note": li.truncated_note}))
            else:
                state = "finalised" if li.finalised else f"NOT finalised ({li.truncated_note})"
                print(f"{src}: {li.message_count} messages, {_duration(li):.1f} s, {state}")
                for topic, n in sorted(li.topics.items()):
                    print(f"  {topic:24s} {n}")
            return 0
        dst = Path(args.output) if args.output else src.with_suffix(".repaired.mcap")
        li = repair(src, dst)
        print(f"repaired {src} -> {dst}: {li.message_count} messages recovered")
        return 0
    except NotMcapError as e:
        raise UserError(str(e)) from None


def _duration(li) -> float:  # type: ignore[no-untyped-def]
    if li.start_ns is None or li.end_ns is None:
        return 0.0
    return (li.end_ns - li.start_ns) / 1e9
