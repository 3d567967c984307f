"""`flightapp compare`: two eval reports episode by episode, with a sign test."""

from __future__ import annotations

from flightapp.cli.arguments import ArgumentParser
from flightapp.evaluation import compare


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp compare", description=compare.__doc__)
    p.add_argument("--a", nargs="+", required=True, metavar="JSON", help="eval reports of the first side")
    p.add_argument("--b", nargs="+", required=True, metavar="JSON", help="eval reports of the second side")
    p.add_argument("--policy-a", help="which policy of the --a files (needed when they hold several)")
    p.add_argument("--policy-b", help="which policy of the --b files")
    p.add_argument("--name-a", default="A", help="label for the first side (default A)")
    p.add_argument("--name-b", default="B", help="label for the second side (default B)")
    args = p.parse_args(argv)
    return compare.run(args.a, args.b, args.policy_a, args.policy_b, args.name_a, args.name_b)
