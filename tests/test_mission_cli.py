"""`flightapp mission`: bad input is one clear line and exit 2; lockstep missions end as they should."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from flightapp.logs.reader import inspect, read_messages
from sim.scenario import SCENARIO_DIR

REPO = Path(__file__).resolve().parents[1]


def flightapp(*args: str, timeout: float = 120.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "flightapp.cli.main", *args], capture_output=True, text=True,
                          timeout=timeout, cwd=REPO, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def assert_one_line_error(proc: subprocess.CompletedProcess[str], *needles: str) -> None:
    assert proc.returncode == 2, (proc.returncode, proc.stdout, proc.stderr)
    assert "Traceback" not in proc.stderr
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, proc.stderr
    for needle in needles:
        assert needle in lines[0], lines[0]


@pytest.mark.parametrize("instruction", ["", "   ", "land", "land on the"])
def test_empty_or_targetless_instruction(instruction: str, tmp_path: Path) -> None:
    assert_one_line_error(flightapp("mission", instruction, "--lockstep", "--log-dir", str(tmp_path)), "instruction")


@pytest.mark.parametrize("argv, needle", [
    (("mission",), "instruction"),
    (("mission", "land on the red truck", "--speed", "fast"), "--speed"),
    (("eval", "--split", "nope"), "--split"),
    (("train", "--bogus"), "--bogus"),
    (("sim", "--bogus"), "--bogus"),
    (("bench", "nope"), "nope"),
    (("serve", "--port", "x"), "--port"),
    (("review",), "file"),
])
def test_bad_arguments_give_one_line_and_point_at_help(argv: tuple[str, ...], needle: str) -> None:
    # argparse's own error prints the whole usage block first; ours is one line naming --help.
    proc = flightapp(*argv)
    assert_one_line_error(proc, needle, f"flightapp {argv[0]} --help")


def test_unknown_scenario_file(tmp_path: Path) -> None:
    proc = flightapp("mission", "land on the red truck", "--scenario", str(tmp_path / "nope.json"))
    assert_one_line_error(proc, "nope.json")


def test_unwritable_log_dir(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "oracle",
                     "--log-dir", str(blocker / "logs"))
    assert_one_line_error(proc, "log")


def test_unreachable_vehicle_url(tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    port = free_port("udp")
    proc = flightapp("mission", "land on the red truck", "--connect", f"udpin://127.0.0.1:{port}",
                     "--scenario", str(SCENARIO_DIR / "red_truck.json"), "--sim-control", str(free_port("tcp")),
                     "--connect-timeout", "2", "--log-dir", str(tmp_path))
    assert_one_line_error(proc)


def test_unsupported_vehicle_url(tmp_path: Path) -> None:
    proc = flightapp("mission", "land on the red truck", "--connect", "http://example", "--log-dir", str(tmp_path))
    assert_one_line_error(proc, "URL")


def test_camera_that_cannot_be_opened(tmp_path: Path, free_port) -> None:  # type: ignore[no-untyped-def]
    proc = flightapp("mission", "land on the red truck", "--connect", f"udpin://127.0.0.1:{free_port('udp')}",
                     "--front-camera", str(tmp_path / "no-such-camera"), "--down-camera", "/dev/video-nope",
                     "--connect-timeout", "2", "--log-dir", str(tmp_path))
    assert_one_line_error(proc, "camera")


def test_unknown_policy(tmp_path: Path) -> None:
    assert_one_line_error(flightapp("mission", "land on the red truck", "--lockstep", "--policy", "magic",
                                    "--log-dir", str(tmp_path)), "policy")


def test_lockstep_oracle_mission_lands_on_the_target_and_logs_every_step(tmp_path: Path) -> None:
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "oracle", "--json",
                     "--log-dir", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    out = json.loads(proc.stdout)
    assert out["success"] and out["landed"] and out["distance_to_target_m"] <= 20.0
    assert out["reason"] == "touchdown" and out["path_length_m"] > 100
    log = Path(out["log_path"])
    assert log.parent == tmp_path and log.suffix == ".mcap"
    info = inspect(log)
    assert info.finalised
    msgs = list(read_messages(log))
    topics = [m.topic for m in msgs]
    policy_steps = [m.data["step"] for m in msgs if m.topic == "/policy/output"]
    observations = [m.data["step"] for m in msgs if m.topic == "/observation"]
    # Every replanning step has its images, observation and policy output, in order.
    assert policy_steps == observations == sorted(policy_steps) and len(policy_steps) >= 20
    assert topics.count("/camera/front") == topics.count("/camera/down") == len(policy_steps)
    transitions = [(m.data["from"], m.data["to"]) for m in msgs if m.topic == "/mission/transition"]
    assert transitions[0] == ("preflight", "takeoff") and transitions[-1] == ("land", "landed")
    setpoints = [m.data for m in msgs if m.topic == "/setpoint"]
    assert len(setpoints) >= 10 * (len(policy_steps) - 1)
    assert all(abs(s["sent"]["forward_m_s"]) <= 5.0 + 1e-6 for s in setpoints)
    outcome = [m.data for m in msgs if m.topic == "/mission/outcome"]
    assert outcome and outcome[0]["success"] is True
    times = [m.log_time_ns for m in msgs]
    assert times == sorted(times)


def test_absent_target_ends_at_the_horizon_without_landing_on_a_distractor(tmp_path: Path) -> None:
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "oracle", "--json",
                     "--scenario", str(SCENARIO_DIR / "absent_target.json"), "--max-steps", "30",
                     "--log-dir", str(tmp_path))
    assert proc.returncode == 1, proc.stderr
    out = json.loads(proc.stdout)
    assert not out["success"] and out["reason"] == "horizon" and out["phase"] == "abort"
    assert out["target"] is None and not out["policy_stopped"]
    # The abort returns home and lands there (RTL), not on anything it flew over.
    x, y, _ = out["final_position_ned"]
    assert (x * x + y * y) ** 0.5 < 5.0 and out["landed"]


def test_missing_or_corrupt_checkpoint(tmp_path: Path) -> None:
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "freqnav",
                     "--checkpoint", str(tmp_path / "none"), "--log-dir", str(tmp_path))
    assert_one_line_error(proc, "none")
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "config.json").write_text("{}")
    (bad / "model.safetensors").write_bytes(b"not a safetensors file")
    proc = flightapp("mission", "land on the red truck", "--lockstep", "--policy", "freqnav",
                     "--checkpoint", str(bad), "--log-dir", str(tmp_path))
    assert_one_line_error(proc)


def test_a_policy_landing_where_the_known_world_has_no_such_target_is_no_success() -> None:
    import numpy as np

    from flightapp.cli.mission import Target, outcome_dict
    from flightapp.flight.runner import MissionResult
    from mission.spec import MissionSpec
    from mission.state_machine import MissionOutcome, Phase

    landed = MissionResult(MissionOutcome(Phase.LANDED, True, "touchdown", True, True), True,
                           np.array([84.7, 49.6, 0.0]), reason="touchdown", policy_stopped=True)
    spec = MissionSpec("land on the red truck")
    # the simulated absent-target world: it landed on something, and nothing there is a red truck
    assert outcome_dict(spec, landed, None, "x.mcap", world_known=True)["success"] is False
    # a real vehicle: the app cannot know, so the landing the policy chose counts
    assert outcome_dict(spec, landed, None, "x.mcap", world_known=False)["success"] is True
    near, far = Target(80.0, 50.0, "red truck"), Target(0.0, 0.0, "red truck")
    assert outcome_dict(spec, landed, near, "x.mcap", world_known=True)["success"] is True
    assert outcome_dict(spec, landed, far, "x.mcap", world_known=True)["success"] is False
