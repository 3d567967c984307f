"""Event kinds: every kind the app writes is an EventKind and every EventKind is written somewhere, and
the fault matrix's judge knows a fault from an event's kind, not from the wording of a line."""

from __future__ import annotations

import ast
from pathlib import Path

from flightapp.evaluation.fault_cases import CASES, judge
from flightapp.logs.schema import EventKind
from flightapp.logs.writer import FlightLog
from mission import leads
from mission.spec import MissionSpec

REPO = Path(__file__).resolve().parents[1]


def _kinds_named(path: Path, call: str) -> tuple[set[str], list[str]]:
    """The string constants passed as the kind (first argument) of each ``<x>.<call>(...)`` in a module,
    and the source of every kind that is not a constant."""
    named, other = set(), []
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == call:
            kind = node.args[0]
            if isinstance(kind, ast.Constant) and isinstance(kind.value, str):
                named.add(kind.value)
            else:
                other.append(ast.unparse(kind))
    return named, other


def test_every_kind_written_is_an_event_kind_and_every_event_kind_is_written() -> None:
    runner, computed = _kinds_named(REPO / "flightapp/flight/runner.py", "_event")
    assert len(runner) >= 18
    assert computed == ["event.kind"]  # the leads' events, from mission/leads.py
    written = runner | {leads.LEAD_STARTED, leads.LEAD_DROPPED}
    assert written - {k.value for k in EventKind} == set()
    matrix = _kinds_named(REPO / "flightapp/evaluation/fault_matrix.py", "event")
    assert matrix == (set(), ["EventKind.FAULT_START"])
    assert {k.value for k in EventKind} - written == {EventKind.FAULT_START.value}


def _judge_log(tmp_path: Path, kind: EventKind, text: str) -> bool:
    """Whether the judge finds the GPS-loss fault in a log that holds one event of this kind."""
    case = next(c for c in CASES if c.name == "gps_loss")
    with FlightLog.open(tmp_path, f"judge-{kind}") as log:
        log.event(kind, f"vehicle: {text}", "WARN", status_text=text)
        path = log.path
    spec = MissionSpec("land on the red truck")
    return judge(case, path, "landed", "landed", None, ["HOLD"], True, spec).fault_logged


def test_the_judge_finds_a_fault_the_vehicle_announced_by_the_events_kind(tmp_path: Path) -> None:
    said = "Fault start: gps_loss for 5 s"
    assert _judge_log(tmp_path, EventKind.VEHICLE_STATUS, said)
    assert not _judge_log(tmp_path, EventKind.VEHICLE_STATUS, "Fault start: motor index=2")
    # the same words under another kind are not the vehicle's announcement
    assert not _judge_log(tmp_path, EventKind.POLICY_ERROR, said)
