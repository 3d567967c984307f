"""`flightapp pretrain-size-view`: pretrain the size view (train --size-view-init) on rendered views."""

from __future__ import annotations

from flightapp.cli.arguments import ArgumentParser, float_above, int_in
from flightapp.training import size_view_pretrain


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp pretrain-size-view", description=size_view_pretrain.__doc__)
    p.add_argument("--init", default="flightapp/checkpoints/freqnav-tiny",
                   help="the checkpoint whose text projection the size view's FiLM reads (and that train "
                        "--init will fine-tune)")
    p.add_argument("--out", default="runs/size-view.safetensors")
    p.add_argument("--split", default="seen", choices=("seen", "wide", "broad"),
                   help="training split whose worlds (ground styles, categories, colours) are rendered")
    p.add_argument("--worlds", type=int_in(1), default=3000,
                   help="worlds to render for training (about 9 objects each)")
    p.add_argument("--test-worlds", type=int_in(1), default=300,
                   help="held-out worlds for the printed accuracy")
    p.add_argument("--randomize", action="store_true",
                   help="recolour each training world's ground, as collect --randomize does (the held-out "
                        "worlds keep their styles' own)")
    p.add_argument("--steps", type=int_in(1), default=3000)
    p.add_argument("--batch-size", type=int_in(1), default=32, help="views per step (each asked three times)")
    p.add_argument("--lr", type=float_above(0.0), default=1e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int_in(0), default=0, help="torch CPU threads (0 = torch's default)")
    a = p.parse_args(argv)
    return size_view_pretrain.run(a.init, a.out, a.split, a.worlds, a.test_worlds, a.randomize, a.steps,
                                  a.batch_size, a.lr, a.seed, a.threads)
