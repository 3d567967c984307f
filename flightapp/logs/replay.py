"""`flightapp replay FILE.mcap [--policy NAME_OR_CHECKPOINT]`: re-ask a policy what it would have done.

Every replanning step of the log is rebuilt as the Observation the flying policy saw (the
/observation record plus the /camera/front and /camera/down JPEGs logged at the same instant),
given to the policy under test in order, and its answer compared with the logged /policy/output:
waypoint difference (dx, dz, dyaw), stop decision (stop_prob > 0.5) agreement and, where banks are
reported, chosen-bank agreement. Nothing flies: this is the regression check a new checkpoint
passes before it does.

Exit status: 0 when the policy agrees with the log within tolerance (a step agrees when
|d dx| <= --tol-dx, |d dz| <= --tol-dz and |d dyaw| <= --tol-dyaw; at least --min-agreement of the
steps must agree, and the stop decision must agree on at least --min-stop-agreement of them),
1 when it does not, 2 for bad input (missing/non-MCAP file, unknown policy, unloadable checkpoint).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from flightapp.common.errors import UserError
from flightapp.common.jpeg import decode_jpeg
from flightapp.logs.reader import NotMcapError, read_messages
from flightapp.policies.protocol import Observation
from mission.angles import wrap_pi_half_open
from mission.spec import DirectionPrior, MissionSpec, direction_prior

__all__ = ["LoggedStep", "compare", "load_policy_arg", "load_steps", "run"]

STOP_THRESHOLD = 0.5


@dataclass
class LoggedStep:
    """One replanning step of a log: the observation as the policy saw it and what it answered."""

    observation: Any  # flightapp.policies.protocol.Observation
    logged: dict[str, Any] | None  # /policy/output record, or None when the log lacks it


def _prior(rec: dict[str, Any], spec) -> Any:  # type: ignore[no-untyped-def]
    """The direction prior at this step: recomputed from the spec's rough target when there is one
    (that is how the runner made it), else rebuilt from the logged fields."""
    pos, yaw = rec.get("position_ned") or [0, 0, 0], float(rec.get("yaw_rad") or 0.0)
    if spec is not None and spec.rough_target is not None:
        return direction_prior(float(pos[0]), float(pos[1]), yaw, spec.rough_target)
    p = rec.get("prior")
    if not p:
        return None
    return DirectionPrior(float(p["eta_rad"]), str(p["label"]), p.get("distance_m"), None)


def load_steps(path: str | Path) -> tuple[list[LoggedStep], dict[str, Any], int]:
    """(steps in order, /mission/config, number of observations skipped for missing images)."""
    path = Path(path)
    if not path.is_file():
        raise UserError(f"log file not found: {path}")
    config: dict[str, Any] = {}
    spec = None
    obs_recs: list[tuple[int, dict[str, Any]]] = []
    images: dict[tuple[str, int], bytes] = {}
    outputs: dict[int, dict[str, Any]] = {}
    try:
        for m in read_messages(
            path,
            [
                "/mission/config",
                "/mission/spec",
                "/observation",
                "/camera/front",
                "/camera/down",
                "/policy/output",
            ],
        ):
            if m.topic == "/mission/config":
                config = m.data
            elif m.topic == "/mission/spec":
                try:
                    spec = MissionSpec.from_dict(m.data)
                except Exception:  # noqa: BLE001 - without the spec the logged prior is used
                    spec = None
            elif m.topic == "/observation":
                obs_recs.append((m.log_time_ns, m.data))
            elif m.topic in ("/camera/front", "/camera/down"):
                images[(m.topic, m.log_time_ns)] = bytes(m.data.data)
            elif m.topic == "/policy/output":
                outputs[int(m.data["step"])] = m.data
    except NotMcapError as e:
        raise UserError(str(e)) from None
    steps: list[LoggedStep] = []
    skipped = 0
    for t_ns, rec in obs_recs:
        front, down = images.get(("/camera/front", t_ns)), images.get(("/camera/down", t_ns))
        if front is None or down is None:
            skipped += 1
            continue
        f, d = decode_jpeg(front), decode_jpeg(down)
        if f is None or d is None:
            skipped += 1
            continue
        obs = Observation(
            step=int(rec["step"]),
            capture_time_s=float(rec["capture_time_s"]),
            front=f,
            down=d,
            instruction=str(rec["instruction"]),
            prior=_prior(rec, spec),
            position_ned=np.asarray(rec["position_ned"], dtype=float),
            velocity_ned=np.asarray(rec["velocity_ned"], dtype=float),
            yaw_rad=float(rec["yaw_rad"]),
            altitude_m=float(rec["altitude_m"]),
        )
        steps.append(LoggedStep(obs, outputs.get(obs.step)))
    return steps, config, skipped


def _is_checkpoint(arg: str) -> bool:
    p = Path(arg)
    return p.is_dir() or arg.endswith((".safetensors", ".pt", ".ckpt")) or "/" in arg or p.exists()


def load_policy_arg(arg: str, config: dict[str, Any]):  # type: ignore[no-untyped-def]
    """A policy by name (flightapp.policies.registry) or from a checkpoint path (flightapp.freqnav.policy)."""
    if _is_checkpoint(arg):
        if not Path(arg).exists():
            raise UserError(f"checkpoint not found: {arg}")
        try:
            from flightapp.freqnav.policy import load_policy  # deferred: torch
        except ImportError as e:
            raise UserError(
                f"cannot load checkpoint {arg}: the FreqNav policy loader is not available ({e})"
            ) from None
        try:
            return load_policy(arg)
        except Exception as e:  # noqa: BLE001 - any failure to load is the user's file, said in one line
            raise UserError(f"cannot load checkpoint {arg}: {type(e).__name__}: {e}") from None
    from flightapp.sitl.policies import make_sim_policy  # deferred: simulator code, not for real-flight logs

    scenario = None
    if config.get("scenario"):
        from sim.scenario import ScenarioError, scenario_from_dict  # deferred: simulated flights only

        try:
            scenario = scenario_from_dict(config["scenario"])
        except ScenarioError:
            scenario = None
    return make_sim_policy(arg, scenario)


def compare(
    steps: list[LoggedStep],
    policy,
    tol_dx: float = 1.0,
    tol_dz: float = 1.0,  # type: ignore[no-untyped-def]
    tol_dyaw: float = 0.2,
) -> tuple[list[dict[str, Any]], dict[str, Any]]:
    """Run the policy on the logged observations in order; per-step rows and the summary."""
    rows: list[dict[str, Any]] = []
    instruction = steps[0].observation.instruction if steps else ""
    policy.reset(instruction)
    for s in steps:
        obs, logged = s.observation, s.logged
        try:
            res = policy.predict(obs)
            err = None
        except Exception as e:  # noqa: BLE001 - report, don't crash: a checkpoint that raises is a failed check
            res, err = None, f"{type(e).__name__}: {e}"
        row: dict[str, Any] = {"step": obs.step, "error": err}
        log_ok = logged is not None and logged.get("answered") and logged.get("waypoint")
        if res is not None:
            row["new"] = {
                "dx": float(res.waypoint.dx),
                "dz": float(res.waypoint.dz),
                "dyaw": float(res.waypoint.dyaw),
                "stop_prob": float(res.stop_prob),
                "bank": res.bank,
            }
        if log_ok:
            wp = logged["waypoint"]
            row["logged"] = {
                "dx": float(wp["dx"]),
                "dz": float(wp["dz"]),
                "dyaw": float(wp["dyaw"]),
                "stop_prob": float(logged.get("stop_prob") or 0.0),
                "bank": logged.get("bank"),
            }
        if res is not None and log_ok:
            n, o = row["new"], row["logged"]
            row["d_dx"], row["d_dz"], row["d_dyaw"] = (
                n["dx"] - o["dx"],
                n["dz"] - o["dz"],
                wrap_pi_half_open(n["dyaw"] - o["dyaw"]),
            )
            row["stop_new"], row["stop_logged"] = (
                n["stop_prob"] > STOP_THRESHOLD,
                o["stop_prob"] > STOP_THRESHOLD,
            )
            row["stop_agree"] = row["stop_new"] == row["stop_logged"]
            row["bank_agree"] = None if (n["bank"] is None and o["bank"] is None) else n["bank"] == o["bank"]
            row["within_tol"] = (
                abs(row["d_dx"]) <= tol_dx and abs(row["d_dz"]) <= tol_dz and abs(row["d_dyaw"]) <= tol_dyaw
            )
        rows.append(row)
    return rows, _summary(rows, tol_dx, tol_dz, tol_dyaw)


def _stats(xs: list[float]) -> dict[str, float | None]:
    if not xs:
        return {"mean_abs": None, "p95_abs": None, "max_abs": None}
    a = np.abs(np.asarray(xs))
    return {
        "mean_abs": round(float(a.mean()), 4),
        "p95_abs": round(float(np.percentile(a, 95)), 4),
        "max_abs": round(float(a.max()), 4),
    }


def _summary(rows: list[dict[str, Any]], tol_dx: float, tol_dz: float, tol_dyaw: float) -> dict[str, Any]:
    cmp_rows = [r for r in rows if "d_dx" in r]
    banks = [r["bank_agree"] for r in cmp_rows if r["bank_agree"] is not None]
    n = len(cmp_rows)
    return {
        "steps": len(rows),
        "compared": n,
        "errors": sum(1 for r in rows if r["error"]),
        "not_compared": len(rows) - n,
        "dx": _stats([r["d_dx"] for r in cmp_rows]),
        "dz": _stats([r["d_dz"] for r in cmp_rows]),
        "dyaw": _stats([r["d_dyaw"] for r in cmp_rows]),
        "waypoint_agreement": None if not n else round(sum(r["within_tol"] for r in cmp_rows) / n, 4),
        "stop_agreement": None if not n else round(sum(r["stop_agree"] for r in cmp_rows) / n, 4),
        "bank_agreement": None if not banks else round(sum(banks) / len(banks), 4),
        "tolerances": {"dx": tol_dx, "dz": tol_dz, "dyaw": tol_dyaw},
        "first_disagreements": [
            {k: r[k] for k in ("step", "d_dx", "d_dz", "d_dyaw", "stop_new", "stop_logged")}
            for r in cmp_rows
            if not (r["within_tol"] and r["stop_agree"])
        ][:10],
    }


def _f(v: float | None, nd: int = 3) -> str:
    return "n/a" if v is None else f"{v:.{nd}f}"


def format_report(
    rows: list[dict[str, Any]],
    summary: dict[str, Any],
    passed: bool,
    policy_name: str,
    logged_policy: str | None,
    path: str,
) -> str:
    out = [
        f"replay of {path}: {policy_name} vs logged {logged_policy}",
        f"  {'step':>5} {'dx new/log':>15} {'dz new/log':>15} {'dyaw new/log':>15} {'stop new/log':>13} {'bank':>9}",
    ]
    for r in rows:
        if "d_dx" not in r:
            why = r["error"] or "no logged answer (deadline miss?)"
            out.append(f"  {r['step']:>5}  -- {why}")
            continue
        n, o = r["new"], r["logged"]
        flag = "" if (r["within_tol"] and r["stop_agree"]) else "  <-- differs"
        out.append(
            f"  {r['step']:>5} {n['dx']:7.2f}/{o['dx']:<7.2f} {n['dz']:7.2f}/{o['dz']:<7.2f} "
            f"{n['dyaw']:7.3f}/{o['dyaw']:<7.3f} {n['stop_prob']:6.2f}/{o['stop_prob']:<6.2f} "
            f"{n['bank']!s:>4}/{o['bank']!s:<4}{flag}"
        )
    s = summary
    out.append(f"  compared {s['compared']} of {s['steps']} steps ({s['errors']} policy errors)")
    for k in ("dx", "dz", "dyaw"):
        st = s[k]
        out.append(
            f"  |d {k:<4}| mean {_f(st['mean_abs'])}  p95 {_f(st['p95_abs'])}  max {_f(st['max_abs'])}"
            f"  (tol {s['tolerances'][k]})"
        )
    pct = lambda v: "n/a" if v is None else f"{100 * v:.1f} %"
    out.append(
        f"  waypoint within tolerance {pct(s['waypoint_agreement'])}, stop agreement {pct(s['stop_agreement'])}, "
        f"bank agreement {pct(s['bank_agreement'])}"
    )
    out.append(f"  {'PASS' if passed else 'FAIL'}: regression check")
    return "\n".join(out)


def run(path: str, policy_name: str | None = None, tol_dx: float = 1.0, tol_dz: float = 1.0,
        tol_dyaw: float = 0.2, min_agreement: float = 0.9, min_stop_agreement: float = 0.9,
        as_json: bool = False) -> int:
    """Replay the log at ``path`` through the named policy (default: the one that flew it) and print the
    report (one JSON object if ``as_json``); 0 when the policy agrees with the log, 1 when it does not."""
    steps, config, skipped = load_steps(path)
    if not steps:
        raise UserError(f"{path} holds no replayable steps (no observations with both camera images)")
    name = policy_name or config.get("policy")
    if not name:
        raise UserError("the log does not say which policy flew it: give --policy")
    policy = load_policy_arg(name, config)
    rows, summary = compare(steps, policy, tol_dx, tol_dz, tol_dyaw)
    summary["skipped_missing_images"] = skipped
    summary["policy"] = getattr(policy, "name", name)
    summary["logged_policy"] = config.get("policy")
    passed = (
        summary["compared"] > 0
        and summary["errors"] == 0
        and (summary["waypoint_agreement"] or 0.0) >= min_agreement
        and (summary["stop_agreement"] or 0.0) >= min_stop_agreement
    )
    summary["pass"] = passed
    if as_json:
        print(json.dumps({"summary": summary, "steps": rows, "pass": passed}))
    else:
        print(format_report(rows, summary, passed, summary["policy"], config.get("policy"), path))
    return 0 if passed else 1
