"""`flightapp train-verifier`: train the learned landing verifier (--landing-check learned)."""

from __future__ import annotations

from flightapp.cli.arguments import ArgumentParser, float_above, int_in
from flightapp.training import verifier_train


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp train-verifier", description=verifier_train.__doc__)
    p.add_argument("--out", default="runs/verifier", help="checkpoint directory")
    p.add_argument("--worlds", type=int_in(1), default=3000,
                   help="training worlds (about 13 views each; 3000, with 5000 steps, made the shipped one)")
    p.add_argument("--test-worlds", type=int_in(1), default=300)
    p.add_argument("--splits", nargs="+", default=["seen", "broad"], choices=("seen", "wide", "broad"),
                   help="training splits, taken in turn (broad's other categories teach 'other')")
    p.add_argument("--randomize", action="store_true", help="recolour each training world's ground")
    p.add_argument("--attributes-for", metavar="DIR",
                   help="fit only the attribute head, on DIR's frozen verifier (held out: unseen-object)")
    p.add_argument("--steps", type=int_in(1), default=5000)
    p.add_argument("--batch-size", type=int_in(1), default=64,
                   help="the classifier's (the attribute head fits batches of 256)")
    p.add_argument("--lr", type=float_above(0.0), default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int_in(0), default=0, help="torch CPU threads (0 = torch's default)")
    a = p.parse_args(argv)
    return verifier_train.run(a.out, a.worlds, a.test_worlds, tuple(a.splits), a.randomize, a.attributes_for,
                              a.steps, a.batch_size, a.lr, a.seed, a.threads)
