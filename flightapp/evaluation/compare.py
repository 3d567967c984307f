"""`flightapp compare`: two evaluations of the same episodes, episode by episode.

A 48-episode slice moves SR by 2 points per episode, so two checkpoints (or a policy and the
baseline) are compared on the episodes both flew: where they agree, where each alone lands on the
target, and the exact sign test on the disagreements (mission/metrics.py). Reads the JSON that
`flightapp eval --json` writes; several files per side (slices of a split) are joined by index.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from flightapp.common.errors import UserError
from mission.metrics import PairedComparison, episode_success, paired_comparison, wilson_interval


def successes(report: dict[str, Any], policy: str) -> dict[int, bool]:
    """Episode index -> whether this policy succeeded there (SR's test), from a report's episodes_detail."""
    return {int(d["index"]): episode_success(bool(d["stopped"]), d["final_position"], d["target_position"])
            for d in report["episodes_detail"] if d["policy"] == policy}


def sr_interval(flags: list[bool]) -> str:
    """'SR 86.8 % (95 % interval 80.3-91.4)' for a list of success flags."""
    lo, hi = wilson_interval(sum(flags), len(flags))
    return f"SR {100.0 * sum(flags) / len(flags):.1f} % (95 % interval {100 * lo:.1f}-{100 * hi:.1f})"


def format_pair(name_a: str, name_b: str, n: int, c: PairedComparison) -> str:
    """One line: what two policies did on the same n episodes."""
    return (f"{name_a} vs {name_b} on the same {n} episodes: both succeed {c.both}, only {name_a} {c.only_a}, "
            f"only {name_b} {c.only_b}, neither {c.neither}; sign test p = {c.p_value:.2g}")


def paired_line(name: str, row: dict[str, Any]) -> str:
    """format_pair for one entry of a report's `paired` (as paired_rows writes it)."""
    c = PairedComparison(row["both"], row["only_reference"], row["only_other"], row["neither"], row["p_value"])
    return format_pair(row["reference"], name, row["n"], c)


def paired_rows(report: dict[str, Any], reference: str) -> dict[str, dict[str, Any]]:
    """The reference policy against every other policy of one evaluation (the same episodes by construction)."""
    ref = successes(report, reference)
    out = {}
    for name in report["rows"]:
        if name == reference:
            continue
        other = successes(report, name)
        idx = sorted(ref.keys() & other.keys())
        c = paired_comparison([ref[i] for i in idx], [other[i] for i in idx])
        out[name] = {"reference": reference, "n": len(idx), "both": c.both, "only_reference": c.only_a,
                     "only_other": c.only_b, "neither": c.neither, "p_value": c.p_value}
    return out


def _load(paths: list[str]) -> list[dict[str, Any]]:
    reports = []
    for p in paths:
        try:
            r = json.loads(Path(p).read_text())
            if not isinstance(r, dict) or not isinstance(r.get("episodes_detail"), list) or "split" not in r:
                raise ValueError("no split or episodes_detail")
        except (OSError, ValueError) as e:
            raise UserError(f"{p}: not a readable `flightapp eval --json` report ({e})") from None
        reports.append(r)
    return reports


def _side(paths: list[str], policy: str | None, label: str) -> tuple[str, str, str, str, dict[int, bool]]:
    """(split, prior, landing check, policy, index -> success) of one side, its files joined."""
    reports = _load(paths)
    keys = {(r["split"], r.get("prior", "benchmark"), r.get("landing_check", "none")) for r in reports}
    if len(keys) > 1:
        raise UserError(f"--{label}: the files are of different splits, priors or landing checks: {sorted(keys)}")
    names = {d["policy"] for r in reports for d in r["episodes_detail"]
             if isinstance(d, dict) and isinstance(d.get("policy"), str)}
    if policy is None:
        if len(names) != 1:
            raise UserError(f"--{label}: the files hold {', '.join(sorted(names))}; name one with --policy-{label}")
        policy = names.pop()
    elif policy not in names:
        raise UserError(f"--{label}: no episodes of policy {policy!r} (the files hold {', '.join(sorted(names))})")
    flags: dict[int, bool] = {}
    for path, r in zip(paths, reports, strict=True):
        try:
            flags.update(successes(r, policy))
        except (KeyError, TypeError, ValueError) as e:
            raise UserError(f"{path}: an episode entry cannot be read (missing or bad {e})") from None
    split, prior, check = keys.pop()
    return split, prior, check, policy, flags


def run(paths_a: list[str], paths_b: list[str], policy_a: str | None = None, policy_b: str | None = None,
        name_a: str = "A", name_b: str = "B") -> int:
    """Print the comparison of two sides' eval reports on the episodes both flew."""
    split_a, prior_a, check_a, pol_a, a = _side(paths_a, policy_a, "a")
    split_b, prior_b, check_b, pol_b, b = _side(paths_b, policy_b, "b")
    # Another split or prior is another set of flights; another landing check is the same flights
    # judged by another veto, which is what comparing two checks is for.
    if (split_a, prior_a) != (split_b, prior_b):
        raise UserError(f"the sides were evaluated differently: {split_a} (prior {prior_a}) against "
                        f"{split_b} (prior {prior_b})")
    checks = check_a if check_a == check_b else f"{check_a} ({name_a}) / {check_b} ({name_b})"
    idx = sorted(a.keys() & b.keys())
    if not idx:
        raise UserError("the two sides share no episode index")
    c = paired_comparison([a[i] for i in idx], [b[i] for i in idx])
    print(f"split {split_a}, prior {prior_a}, landing check {checks}, {len(idx)} shared episodes "
          f"({idx[0]}..{idx[-1]})")
    print(f"{name_a} ({pol_a}): {sr_interval([a[i] for i in idx])}")
    print(f"{name_b} ({pol_b}): {sr_interval([b[i] for i in idx])}")
    print(format_pair(name_a, name_b, len(idx), c))
    return 0
