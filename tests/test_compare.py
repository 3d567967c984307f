"""`flightapp compare`: two eval reports of the same episodes, episode by episode."""

from __future__ import annotations

import json
from pathlib import Path

from tests.test_mission_cli import assert_one_line_error, flightapp

TARGET = [100.0, 0.0, 0.0]


def episode(policy: str, index: int, outcome: str) -> dict:
    """One episodes_detail entry: 'ok' stops 5 m from the target, 'far' stops 25 m away (outside SR's
    20 m), 'horizon' ends 5 m away without a stop (a near miss is not a success)."""
    final = [95.0, 0.0, 0.0] if outcome != "far" else [75.0, 0.0, 0.0]
    return {"policy": policy, "split": "seen", "index": index, "stopped": outcome != "horizon",
            "final_position": final, "target_position": TARGET}


def report(path: Path, outcomes: dict[int, str], policy: str = "freqnav", split: str = "seen", **extra) -> str:
    detail = [episode(policy, i, o) for i, o in outcomes.items()]
    path.write_text(json.dumps({"split": split, "prior": "benchmark", "landing_check": "none", "rows": {},
                                "episodes_detail": detail, **extra}))
    return str(path)


def test_compare_joins_slices_by_index_and_counts_the_disagreements(tmp_path: Path) -> None:
    # A: episodes 0..3 in one file, 4..7 in another; B: 2..9 in one file, so 6 episodes are shared.
    a1 = report(tmp_path / "a1.json", {0: "ok", 1: "ok", 2: "ok", 3: "far"})
    a2 = report(tmp_path / "a2.json", {4: "ok", 5: "horizon", 6: "far", 7: "ok"})
    b = report(tmp_path / "b.json", {2: "ok", 3: "ok", 4: "ok", 5: "ok", 6: "ok", 7: "far", 8: "ok", 9: "ok"},
               policy="baseline")
    proc = flightapp("compare", "--a", a1, a2, "--b", b, "--name-a", "new", "--name-b", "base")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == "split seen, prior benchmark, landing check none, 6 shared episodes (2..7)"
    assert lines[1].startswith("new (freqnav): SR 50.0 %") and lines[2].startswith("base (baseline): SR 83.3 %")
    # Shared 2..7: A = ok far ok horizon far ok, B = ok ok ok ok ok far.
    # Both 2, 4; only A 7; only B 3, 5, 6: p = 2 * (1 + 4) / 16.
    assert lines[3] == ("new vs base on the same 6 episodes: both succeed 2, only new 1, only base 3, "
                        "neither 0; sign test p = 0.62")


def test_compare_sets_two_landing_checks_side_by_side_on_the_same_flights(tmp_path: Path) -> None:
    a = report(tmp_path / "a.json", {0: "ok", 1: "ok", 2: "far"}, landing_check="learned")
    b = report(tmp_path / "b.json", {0: "ok", 1: "far", 2: "far"})
    proc = flightapp("compare", "--a", a, "--b", b, "--name-a", "check", "--name-b", "plain")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0] == ("split seen, prior benchmark, landing check learned (check) / none (plain), "
                        "3 shared episodes (0..2)")
    assert "both succeed 1, only check 1, only plain 0, neither 1" in lines[3]


def test_compare_bad_input_is_a_one_line_error(tmp_path: Path) -> None:
    a = report(tmp_path / "a.json", {0: "ok"})
    other_split = report(tmp_path / "u.json", {0: "ok"}, split="unseen-object")
    assert_one_line_error(flightapp("compare", "--a", a, "--b", other_split), "seen", "unseen-object")
    other_prior = report(tmp_path / "p.json", {0: "ok"}, prior="scenario")
    assert_one_line_error(flightapp("compare", "--a", a, "--b", other_prior), "benchmark", "scenario")
    disjoint = report(tmp_path / "d.json", {5: "ok"})
    assert_one_line_error(flightapp("compare", "--a", a, "--b", disjoint), "no episode")
    (tmp_path / "bad.json").write_text("{not json")
    assert_one_line_error(flightapp("compare", "--a", a, "--b", str(tmp_path / "bad.json")), "bad.json")
    assert_one_line_error(flightapp("compare", "--a", a, "--b", str(tmp_path / "missing.json")), "missing.json")
    two = tmp_path / "two.json"
    two.write_text(json.dumps({"split": "seen", "rows": {},
                               "episodes_detail": [episode("freqnav", 0, "ok"), episode("baseline", 0, "far")]}))
    assert_one_line_error(flightapp("compare", "--a", a, "--b", str(two)), "--policy-b", "baseline, freqnav")
    proc = flightapp("compare", "--a", a, "--b", str(two), "--policy-b", "baseline")
    assert proc.returncode == 0 and "only A 1, only B 0" in proc.stdout, proc.stdout + proc.stderr
    assert_one_line_error(flightapp("compare", "--a", a, "--b", str(two), "--policy-b", "oracle"), "oracle")
    broken = tmp_path / "broken.json"
    broken.write_text(json.dumps({"split": "seen", "rows": {},
                                  "episodes_detail": [{"policy": "freqnav", "index": 0, "final_position": TARGET}]}))
    assert_one_line_error(flightapp("compare", "--a", a, "--b", str(broken)), "broken.json", "stopped")
