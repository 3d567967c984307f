"""The fault-injection matrix: every fault, one short seeded mission, the expected outcome.

Lockstep cases run the in-process simulator faster than real time; the MAVLink cases (the link
itself, the app killed and restarted) fly the real-time SITL through MAVSDK.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from flightapp.evaluation.fault_matrix import CASES, FaultCase, format_table, run_case

LOCKSTEP = [c for c in CASES if not c.mavlink]
MAVLINK = [c for c in CASES if c.mavlink]


def check(case: FaultCase, tmp_path: Path) -> None:
    outcome = run_case(case, tmp_path)
    detail = format_table([outcome])
    assert outcome.observed == case.expected, detail
    assert outcome.envelope_ok, detail  # no setpoint outside the limits, the vehicle inside the envelope
    assert outcome.steps_lost == 0 and outcome.steps_logged > 0, detail  # every step up to the fault is logged
    assert outcome.fault_logged, detail  # and the fault itself
    assert outcome.passed, detail  # ... and the reaction came within the case's bound


@pytest.mark.parametrize("case", LOCKSTEP, ids=[c.name for c in LOCKSTEP])
def test_fault_in_lockstep(case: FaultCase, tmp_path: Path) -> None:
    check(case, tmp_path)


@pytest.mark.sitl
@pytest.mark.flaky(reruns=1)
@pytest.mark.parametrize("case", MAVLINK, ids=[c.name for c in MAVLINK])
def test_fault_through_mavlink(case: FaultCase, tmp_path: Path) -> None:
    check(case, tmp_path)


def test_the_matrix_covers_every_fault_the_issue_names() -> None:
    kinds = {c.sim_fault["kind"] for c in CASES if c.sim_fault} | {c.app_fault for c in CASES if c.app_fault}
    assert kinds >= {"wind", "gps_glitch", "gps_loss", "position_drift", "motor", "battery", "link_loss",
                     "link_degrade", "camera_freeze", "camera_black", "pilot_switch", "policy_stall", "policy_nan",
                     "policy_huge", "policy_exception", "server_restart", "app_restart", "disk_full"}
    assert {c.expected for c in CASES} == {"continue", "hover", "yield", "land", "return"}


def test_faults_cli_prints_the_table_and_rejects_unknown_faults(tmp_path: Path, capsys) -> None:  # type: ignore[no-untyped-def]
    import json

    from flightapp.cli.faults import main
    from flightapp.common.errors import UserError

    with pytest.raises(UserError, match="unknown fault"):
        main(["--only", "meteor_strike"])
    out = tmp_path / "faults.json"
    assert main(["--only", "wind", "policy_nan", "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "wind" in table and "policy_nan" in table and "2/2 faults survived" in table
    rows = json.loads(out.read_text())
    assert [r["name"] for r in rows] == ["wind", "policy_nan"] and all(r["passed"] for r in rows)
