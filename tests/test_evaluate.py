"""`flightapp eval`: closed-loop episodes in lockstep, the paper's table and its JSON."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.test_mission_cli import assert_one_line_error, flightapp


def test_eval_scores_the_oracle_and_blind_flight_apart(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    proc = flightapp("eval", "--split", "seen", "--episodes", "1", "--policy", "oracle", "--policy", "fixed",
                     "--workers", "1", "--max-steps", "120", "--json", str(out), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "split seen, 1 episodes, prior benchmark" in proc.stdout and "oracle" in proc.stdout
    report = json.loads(out.read_text())
    oracle, fixed = report["rows"]["oracle"], report["rows"]["fixed"]
    for row in (oracle, fixed):
        assert set(row["full"]) >= {"sr", "osr", "spl", "ne", "n"} and row["full"]["n"] == 1
        assert row["easy"]["n"] + row["hard"]["n"] == 1
    # The first seen episode's target is 251 m away and not straight ahead: flying blind misses it.
    assert oracle["full"]["sr"] == 100.0 and oracle["full"]["ne"] < 20.0 and oracle["full"]["spl"] > 50.0
    assert fixed["full"]["sr"] == 0.0 and fixed["full"]["ne"] > 20.0
    detail = {d["policy"]: d for d in report["episodes_detail"]}
    assert detail["oracle"]["stopped"] and not detail["fixed"]["stopped"]
    # Without freqnav in the run the first policy is the reference of the paired footer.
    assert report["paired"] == {"fixed": {"reference": "oracle", "n": 1, "both": 0, "only_reference": 1,
                                          "only_other": 0, "neither": 0, "p_value": 1.0}}
    assert ("oracle vs fixed on the same 1 episodes: both succeed 0, only oracle 1, only fixed 0, neither 0; "
            "sign test p = 1") in proc.stdout


def test_eval_bad_arguments_are_one_line_errors() -> None:
    assert_one_line_error(flightapp("eval", "--policy", "nope", "--episodes", "1"), "nope")
    assert_one_line_error(flightapp("eval", "--episodes", "0"), "--episodes")
    assert_one_line_error(flightapp("eval", "--episodes", "10", "--start-index", "995"), "--start-index")


def test_eval_start_index_flies_the_later_episodes(tmp_path: Path) -> None:
    from flightapp.sitl.episodes import episode_scenario

    out = tmp_path / "eval.json"
    proc = flightapp("eval", "--split", "unseen-map", "--episodes", "2", "--start-index", "5", "--policy", "fixed",
                     "--workers", "1", "--max-steps", "3", "--json", str(out), timeout=300)
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "split unseen-map, 2 episodes (5..6)" in proc.stdout
    detail = json.loads(out.read_text())["episodes_detail"]
    assert [d["index"] for d in detail] == [5, 6]
    for d in detail:
        assert d["target_position"][:2] == pytest.approx(episode_scenario("unseen-map", d["index"]).target_ne)


def test_eval_stop_threshold_is_the_missions(tmp_path: Path) -> None:
    # The baseline answers stop_prob 0.95 over a confirmed target: it lands on seen episode 15 at the
    # default threshold, and never under a mission threshold above 0.95.
    def fly(*extra: str) -> dict:
        out = tmp_path / "eval.json"
        proc = flightapp("eval", "--split", "seen", "--episodes", "1", "--start-index", "15", "--policy", "baseline",
                         "--workers", "1", "--max-steps", "120", "--json", str(out), *extra, timeout=600)
        assert proc.returncode == 0, proc.stderr[-2000:]
        return {"stdout": proc.stdout, **json.loads(out.read_text())}

    default, strict = fly(), fly("--stop-threshold", "0.96")
    assert default["stop_threshold"] == 0.5 and default["episodes_detail"][0]["stopped"]
    assert "stop threshold 0.96" in strict["stdout"] and strict["stop_threshold"] == 0.96
    (detail,) = strict["episodes_detail"]
    assert not detail["stopped"] and detail["reason"].startswith("horizon")
    assert_one_line_error(flightapp("eval", "--stop-threshold", "1.0", "--episodes", "1"), "--stop-threshold")
