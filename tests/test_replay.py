"""`flightapp replay` on the log of a real lockstep oracle mission: the oracle agrees with itself,
a different policy is caught as a regression, bad input is one clear UserError."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flightapp.cli import replay as replay_cli
from flightapp.common.errors import UserError
from flightapp.logs import replay
from flightapp.logs.reader import read_messages
from tests.missions import fly


@pytest.fixture(scope="module")
def oracle_log(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return fly(tmp_path_factory.mktemp("logs"))[1]


def run_json(argv: list[str], capsys: pytest.CaptureFixture[str]) -> tuple[int, dict]:
    rc = replay_cli.main([*argv, "--json"])
    return rc, json.loads(capsys.readouterr().out)


def test_observations_are_rebuilt_as_flown(oracle_log: Path) -> None:
    steps, config, skipped = replay.load_steps(oracle_log)
    logged_obs = [m.data for m in read_messages(oracle_log, ["/observation"])]
    assert skipped == 0 and len(steps) == len(logged_obs) > 10
    assert config["policy"] == "oracle"
    first = steps[0].observation
    assert first.front.shape == (224, 224, 3) and first.down.shape == (224, 224, 3)
    assert first.front.dtype.name == "uint8" and first.front.std() > 1.0  # a real picture, not blank
    assert first.step == logged_obs[0]["step"]
    assert [round(float(x), 6) for x in first.state_vector()] == pytest.approx(
        logged_obs[0]["state"], abs=1e-5
    )
    assert all(s.logged is not None for s in steps)


def test_oracle_agrees_with_its_own_log(oracle_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = run_json([str(oracle_log), "--policy", "oracle"], capsys)
    s = out["summary"]
    assert rc == 0 and out["pass"] is True
    assert s["compared"] == s["steps"] > 10
    assert s["stop_agreement"] == 1.0 and s["waypoint_agreement"] == 1.0
    for k in ("dx", "dz", "dyaw"):
        assert s[k]["max_abs"] < 1e-6
    assert s["first_disagreements"] == []


def test_default_policy_is_the_one_that_flew(oracle_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert replay_cli.main([str(oracle_log)]) == 0
    text = capsys.readouterr().out
    assert "oracle vs logged oracle" in text and "PASS" in text


def test_fixed_policy_is_caught(oracle_log: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc, out = run_json([str(oracle_log), "--policy", "fixed"], capsys)
    s = out["summary"]
    assert rc == 1 and out["pass"] is False
    assert s["dx"]["max_abs"] > 1.0
    assert s["waypoint_agreement"] < 0.9
    assert s["first_disagreements"]
    # fixed never stops, the oracle stopped at the end: at least that step disagrees
    assert s["stop_agreement"] < 1.0
    rc, _ = run_json(
        [
            str(oracle_log),
            "--policy",
            "fixed",
            "--tol-dx",
            "10",
            "--tol-dz",
            "10",
            "--tol-dyaw",
            "1",
            "--min-stop-agreement",
            "0.5",
        ],
        capsys,
    )
    assert rc == 0  # the tolerances are what decide


def test_truncated_log_replays_what_it_holds(
    oracle_log: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    data = oracle_log.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    full = len(replay.load_steps(oracle_log)[0])
    rc, out = run_json([str(cut), "--policy", "oracle"], capsys)
    assert rc == 0 and 0 < out["summary"]["compared"] < full


def test_bad_input_is_a_user_error(oracle_log: Path, tmp_path: Path) -> None:
    bad = tmp_path / "x.mcap"
    bad.write_text("not a log")
    with pytest.raises(UserError, match="not an MCAP file"):
        replay_cli.main([str(bad)])
    with pytest.raises(UserError, match="not found"):
        replay_cli.main([str(tmp_path / "missing.mcap")])
    with pytest.raises(UserError, match="unknown policy"):
        replay_cli.main([str(oracle_log), "--policy", "nonsense"])
    with pytest.raises(UserError, match="checkpoint not found"):
        replay_cli.main([str(oracle_log), "--policy", str(tmp_path / "model.safetensors")])
    ckpt = tmp_path / "broken.safetensors"
    ckpt.write_bytes(b"\x00" * 16)
    with pytest.raises(UserError, match="cannot load checkpoint") as err:
        replay_cli.main([str(oracle_log), "--policy", str(ckpt)])
    assert "\n" not in str(err.value)
