"""`flightapp eval`: the closed-loop evaluation table over a split."""

from __future__ import annotations

from flightapp.cli.arguments import ArgumentParser, int_in, output_file
from flightapp.common.errors import UserError
from flightapp.evaluation import evaluate
from flightapp.evaluation.evaluate import DEFAULT_POLICIES, PRIOR_MODES
from flightapp.policies.landing.checks import LANDING_CHECKS
from flightapp.sitl.episodes import MAX_EVAL_EPISODES
from flightapp.sitl.policies import sim_policy_names
from mission.spec import MissionSpecError, Thresholds
from sim.scenario import SPLITS


def main(argv: list[str]) -> int:
    p = ArgumentParser(prog="flightapp eval", description=evaluate.__doc__)
    p.add_argument("--split", default="seen", choices=list(SPLITS),
                   help="wide, broad: the training-only vocabularies (sim/scenario.py), to check what "
                        "was learnt")
    p.add_argument("--episodes", type=int, default=20)
    p.add_argument("--start-index", type=int, default=0,
                   help="first episode (default 0; the README's tables use episodes 0..N-1)")
    p.add_argument("--policy", action="append", help=f"repeatable; default: {' '.join(DEFAULT_POLICIES)}")
    p.add_argument("--workers", type=int_in(1), default=2)
    p.add_argument("--max-steps", type=int_in(1), default=200, help="horizon per episode (TravelUAV: 200)")
    p.add_argument("--checkpoint", help="FreqNav checkpoint directory (default: the shipped one)")
    p.add_argument("--prior", default="benchmark", choices=PRIOR_MODES,
                   help="benchmark: a rough target area every episode (default); scenario: only the "
                        "scenario's own hints (often none: the policy must search)")
    p.add_argument("--stop-threshold", type=float, default=Thresholds.stop_threshold,
                   help="land when stop_prob is above this (a mission file's thresholds.stop_threshold; "
                        f"default {Thresholds.stop_threshold})")
    p.add_argument("--landing-check", default="none", choices=LANDING_CHECKS,
                   help="colour: a stop lands only where the colour baseline's detector confirms the named "
                        "object (flightapp mission's default); learned: where the learned verifier sees it; "
                        "none (default here): the policy's own stop, "
                        "as the policies are compared")
    p.add_argument("--json", metavar="FILE", type=output_file,
                   help="write rows (and per-episode details) as JSON")
    args = p.parse_args(argv)
    try:
        Thresholds(stop_threshold=args.stop_threshold)
    except MissionSpecError as e:
        raise UserError(f"--stop-threshold: {e}") from None
    if args.episodes < 1 or args.start_index < 0 or args.start_index + args.episodes > MAX_EVAL_EPISODES:
        raise UserError(f"--episodes >= 1 and --start-index >= 0, within the first {MAX_EVAL_EPISODES} "
                        "episodes")
    policies = args.policy or list(DEFAULT_POLICIES)

    for name in policies:
        if name not in sim_policy_names():
            raise UserError(f"unknown policy {name!r} (choose from {', '.join(sim_policy_names())})")
    evaluate.run(policies, args.split, args.episodes, args.workers, args.max_steps, args.checkpoint,
                 prior=args.prior, start_index=args.start_index, stop_threshold=args.stop_threshold,
                 landing_check=args.landing_check, json_path=args.json)
    return 0
