"""`flightapp bench camera|policy|remote [--json FILE]`: speed goals, measured side by side in one run."""

from __future__ import annotations

import json
from pathlib import Path

from flightapp.cli.arguments import ArgumentParser, int_in, output_file
from flightapp.common.errors import UserError


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp bench", description=__doc__)
    p.add_argument("what", choices=["camera", "policy", "remote"], help="which benchmark")
    p.add_argument("--json", metavar="FILE", type=output_file, help="also write the results as JSON")
    p.add_argument("--frames", type=int_in(1), default=400, help="camera: frames per view")
    p.add_argument("--steps", type=int_in(1), default=20, help="policy/remote: timed steps per configuration")
    p.add_argument("--vehicles", type=int_in(1), default=4,
                   help="remote: concurrent vehicles for the throughput run")
    args = p.parse_args(argv)
    if args.what == "camera":
        from sim.camera_bench import bench_camera  # deferred: each bench loads only its own code

        res = bench_camera(n_frames=args.frames)
        print(f"camera stub, 224x224, one core: front {res['front_fps']:.0f} fps, down {res['down_fps']:.0f} fps, "
              f"both {res['both_fps']:.0f} pairs/s (goal >= 200 fps per camera: "
              f"{'met' if min(res['front_fps'], res['down_fps']) >= 200 else 'NOT met'})")
    elif args.what == "remote":
        from flightapp.evaluation.bench_remote import bench_remote  # deferred: as above

        res = bench_remote(steps=args.steps, vehicles=args.vehicles)
    else:
        try:
            from flightapp.evaluation.bench_policy import bench_policy  # deferred: torch
        except ImportError as e:
            raise UserError(f"policy benchmark unavailable: {e}") from None
        res = bench_policy(steps=args.steps)  # prints its table as it goes
    if args.json:
        Path(args.json).write_text(json.dumps(res, indent=2, default=float))
    return 0
