"""`flightapp review` on logs of real lockstep missions: the summary agrees with the mission's own
outcome, the figure is a real PNG, a truncated log is reviewed up to where it ends, bad files are
one clear UserError."""

from __future__ import annotations

import json
import struct
from collections import Counter
from pathlib import Path

import pytest

from flightapp.cli import review as review_cli
from flightapp.common.errors import UserError
from flightapp.logs import review
from flightapp.logs.reader import read_events, read_messages
from flightapp.logs.schema import EventKind
from flightapp.logs.writer import FlightLog
from sim.scenario import SCENARIO_DIR
from tests.missions import fly


@pytest.fixture(scope="module")
def flown(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    return fly(tmp_path_factory.mktemp("logs"))


@pytest.fixture(scope="module")
def truncated(flown: tuple[dict, Path], tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The same log cut to 60 % of its bytes, as a kill mid-flight leaves it."""
    data = flown[1].read_bytes()
    cut = tmp_path_factory.mktemp("cut") / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    return cut


def test_summary_matches_the_missions_outcome(flown: tuple[dict, Path]) -> None:
    outcome, path = flown
    s = review.summarise(path)
    assert s["finalised"] is True and s["note"] is None
    assert s["outcome_source"] == "logged"
    assert s["success"] is outcome["success"] is True
    assert s["landed"] is True
    assert s["distance_to_target_m"] == pytest.approx(outcome["distance_to_target_m"], abs=0.05)
    assert s["landing_error_m"] == pytest.approx(outcome["distance_to_target_m"], abs=0.05)
    assert s["duration_s"] == pytest.approx(outcome["duration_s"], abs=0.5)
    assert s["path_length_m"] == pytest.approx(outcome["path_length_m"], abs=1.0)
    assert s["reason"] == outcome["reason"] and s["final_phase"] == outcome["phase"]
    assert 5.0 < s["max_altitude_m"] < 60.0
    assert 0.5 < s["max_speed_m_s"] < 10.0
    assert 0.0 < s["battery"]["end"] < s["battery"]["start"] <= 1.0


def test_phases_are_the_logged_transitions(flown: tuple[dict, Path]) -> None:
    _, path = flown
    logged = [m.data for m in read_messages(path, ["/mission/transition"])]
    s = review.summarise(path)
    assert [(p["from"], p["to"], p["reason"], p["time_s"]) for p in s["phases"]] == [
        (m["from"], m["to"], m["reason"], m["time_s"]) for m in logged
    ]
    assert s["phases"][0]["from"] == "preflight" and s["phases"][-1]["to"] == "landed"


def test_latency_envelope_and_topic_stats(flown: tuple[dict, Path]) -> None:
    outcome, path = flown
    s = review.summarise(path)
    lat = s["latency"]
    n_policy = sum(1 for _ in read_messages(path, ["/policy/output"]))
    assert lat["n"] == n_policy > 0
    assert 0.0 <= lat["p50"] <= lat["p95"] <= lat["max"]
    assert lat["deadline_misses"] == outcome["deadline_misses"]
    assert lat["deadline_s"] == pytest.approx(0.8)
    setpoints = [m.data for m in read_messages(path, ["/setpoint"])]
    env = s["envelope"]
    assert env["setpoints"] == len(setpoints)
    assert env["clipped"] == sum(sp["status"] == "clipped" for sp in setpoints)
    assert env["hard_violation"] == sum(sp["status"] == "hard_violation" for sp in setpoints)
    assert len(env["first"]) == min(env["clipped"] + env["hard_violation"], review.FIRST_N)
    vs = s["topics"]["/vehicle/state"]
    assert vs["rate_hz"] == pytest.approx(10.0, rel=0.3)
    assert vs["max_gap_s"] < 1.0
    assert s["topics"]["/mission/outcome"]["count"] == 1
    assert s["takeovers"] == []


def test_cli_json_and_text(flown: tuple[dict, Path], capsys: pytest.CaptureFixture[str]) -> None:
    _, path = flown
    assert review_cli.main([str(path), "--json"]) == 0
    s = json.loads(capsys.readouterr().out)
    for key in ("success", "distance_to_target_m", "duration_s", "phases", "latency", "finalised", "topics"):
        assert key in s
    assert set(s["latency"]) >= {"p50", "p95", "max", "deadline_misses"}
    assert review_cli.main([str(path)]) == 0
    text = capsys.readouterr().out
    assert text.startswith("SUCCESS: landed") and "touchdown" in text and "latency p50" in text


def _png_size(path: Path) -> tuple[int, int]:
    head = path.read_bytes()[:24]
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


def test_plot_is_a_png(flown: tuple[dict, Path], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _, path = flown
    out = tmp_path / "review.png"
    assert review_cli.main([str(path), "--plot", str(out), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["plot"] == str(out)
    w, h = _png_size(out)
    assert w >= 1200 and h >= 700
    assert 50_000 < out.stat().st_size < 5_000_000


def test_truncated_log_is_reviewed_up_to_where_it_ends(
    flown: tuple[dict, Path], truncated: Path, tmp_path: Path
) -> None:
    full = review.summarise(flown[1])
    s = review.summarise(truncated)
    assert s["finalised"] is False and s["salvaged"] is True
    assert "reviewed up to where it ends" in s["note"]
    assert s["outcome_source"] == "derived"
    assert s["phases"] == full["phases"][: len(s["phases"])] and 0 < len(s["phases"]) < len(full["phases"])
    assert s["duration_s"] < full["duration_s"]
    assert s["distance_to_target_m"] is not None  # from the scenario's ground truth
    assert s["topics"]["/vehicle/state"]["count"] < full["topics"]["/vehicle/state"]["count"]
    assert "/mission/outcome" not in s["topics"]
    text = review.format_summary(s)
    assert "NOTE:" in text and "not finalised" in text
    out = tmp_path / "cut.png"
    assert review_cli.main([str(truncated), "--plot", str(out)]) == 0
    _png_size(out)


def test_not_mcap_or_missing_is_a_user_error(tmp_path: Path) -> None:
    bad = tmp_path / "notes.mcap"
    bad.write_text("this is not a flight log\n")
    with pytest.raises(UserError, match="not an MCAP file") as err:
        review.summarise(bad)
    assert "\n" not in str(err.value)
    with pytest.raises(UserError, match="not found"):
        review_cli.main([str(tmp_path / "nope.mcap")])
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(UserError):
        review.summarise(empty)


def test_absent_target_mission(tmp_path: Path) -> None:
    outcome, path = fly(tmp_path, "--scenario", str(SCENARIO_DIR / "absent_target.json"), "--max-steps", "20")
    s = review.summarise(path)
    assert s["success"] is False is outcome["success"]
    assert s["distance_to_target_m"] is None and s["landing_error_m"] is None
    assert s["reason"] == outcome["reason"]
    assert s["phases"][-1]["to"] == outcome["phase"]
    out = tmp_path / "absent.png"
    from flightapp.logs.plot import plot

    plot(path, out)
    _png_size(out)


def test_a_missions_events_carry_their_kind_and_fields(flown: tuple[dict, Path]) -> None:
    _, path = flown
    events = list(read_events(path))
    assert events and all(isinstance(e.kind, EventKind) for e in events)
    # the Log panel's lines are the same events, one for one
    assert [(m.log_time_ns, m.data.message) for m in read_messages(path, ["/events"])] == [
        (e.log_time_ns, e.text) for e in events
    ]
    logged = [m.data for m in read_messages(path, ["/mission/transition"])]
    typed = [e.fields for e in events if e.kind == EventKind.TRANSITION]
    assert [(f["from"], f["to"], f["reason"], f["step"]) for f in typed] == [
        (m["from"], m["to"], m["reason"], m["step"]) for m in logged
    ]
    assert typed[0]["from"] == "preflight" and typed[-1]["to"] == "landed"
    assert EventKind.OFFBOARD_STARTED in {e.kind for e in events}
    counts = review.summarise(path)["event_kinds"]
    assert counts == dict(Counter(str(e.kind) for e in events)) and counts["transition"] == len(logged)


# What a line says about the landing check, under a kind that is not the check's: counted as nothing.
_CHECK_WORDING = (
    "stop p=0.90 refused: the learned landing check has not confirmed the target below (no views)",
    ("the learned landing check confirmed the target at (1, 2) m after 3 refused stops: the prior's area "
     "moves there"),
    "following a sighting of the target at (1, 2) m (front view, p=0.80)",
)


def test_the_landing_checks_events_are_counted_by_kind_whatever_they_say(tmp_path: Path) -> None:
    with FlightLog.open(tmp_path, "kinds") as log:
        for text in _CHECK_WORDING:
            log.event(EventKind.VEHICLE_STATUS, text, status_text=text)
        log.event(EventKind.LEAD_STARTED, "one")  # before any refusal: the search's lead, not the check's
        for i in range(3):
            log.event(EventKind.STOP_REFUSED, f"two {i}", "WARN", check="learned")
        log.event(EventKind.HANDOVER, "three", check="learned")
        log.event(EventKind.LEAD_STARTED, "four")
        path = log.path
    s = review.summarise(path)
    check = s["landing_check"]
    assert (check["refused"], check["handovers"], check["leads"]) == (3, 1, 1)
    assert [e["kind"] for e in check["first"]] == ["stop_refused"] * 3 + ["handover", "lead_started"]
    assert s["event_kinds"] == {"handover": 1, "lead_started": 2, "stop_refused": 3, "vehicle_status": 3}
    assert "3 stop(s) refused by the landing check, 1 handover(s), 1 lead(s)" in review.format_summary(s)


def test_a_log_without_typed_events_is_reviewed_with_nothing_counted(tmp_path: Path) -> None:
    """A log written before events had kinds holds only the Log panel's lines, whatever their wording."""
    from foxglove_schemas_protobuf.Log_pb2 import Log
    from mcap_protobuf.writer import Writer

    path = tmp_path / "old.mcap"
    with open(path, "wb") as f, Writer(f) as writer:
        for i, text in enumerate(_CHECK_WORDING):
            writer.write_message("/events", Log(level=Log.WARNING, message=text), log_time=i)
    s = review.summarise(path)
    assert s["landing_check"] == {"refused": 0, "handovers": 0, "leads": 0, "first": []}
    assert s["event_kinds"] == {} and s["warnings"]["count"] == len(_CHECK_WORDING)
    assert "refused by the landing check" not in review.format_summary(s)
