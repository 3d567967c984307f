"""Out-of-range arguments: one line naming the argument and exit status 2, before any work starts."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from flightapp.cli.main import main


def _refused(argv: list[str], capsys: pytest.CaptureFixture[str]) -> str:
    with pytest.raises(SystemExit) as exc:
        main(argv)
    assert exc.value.code == 2
    out, err = capsys.readouterr()
    assert out == "" and len(err.strip().splitlines()) == 1 and "Traceback" not in err
    return err


@pytest.mark.parametrize("argv, says", [
    (["bench", "camera", "--frames", "0"], "argument --frames: must be >= 1, got 0"),
    (["collect", "--episodes", "1", "--workers", "0"], "argument --workers: must be >= 1, got 0"),
    (["collect", "--episodes", "1", "--max-steps", "0"], "argument --max-steps: must be >= 1"),
    (["collect", "--episodes", "1", "--start-index", "-1"], "argument --start-index: must be >= 0, got -1"),
    (["eval", "--episodes", "1", "--max-steps", "0"], "argument --max-steps: must be >= 1, got 0"),
    (["eval", "--episodes", "1", "--max-steps", "ten"], "argument --max-steps: not an integer: 'ten'"),
    (["mission", "land on the red truck", "--lockstep", "--monitor-port", "70000"],
     "argument --monitor-port: must be in 1..65535, got 70000"),
    (["sim", "--port", "70000"], "argument --port: must be in 1..65535"),
    (["sim", "--qgc-port", "-1"], "argument --qgc-port: must be in 0..65535"),
    (["train", "--data", "nowhere", "--lr", "-1"], "argument --lr: must be a finite number > 0, got -1"),
    (["train", "--data", "nowhere", "--lr", "nan"], "argument --lr: must be a finite number > 0, got nan"),
    (["train", "--data", "nowhere", "--weight-decay", "-0.1"],
     "argument --weight-decay: must be a finite number >= 0"),
    (["train", "--data", "nowhere", "--save-every", "0"], "argument --save-every: must be >= 1"),
    (["train", "--data", "nowhere", "--threads", "-1"], "argument --threads: must be >= 0"),
    (["train", "--data", "nowhere", "--batch-size", "0"], "argument --batch-size: must be >= 1"),
    (["train-verifier", "--threads", "-2"], "argument --threads: must be >= 0"),
    (["train-verifier", "--lr", "0"], "argument --lr: must be a finite number > 0, got 0"),
    (["pretrain-size-view", "--worlds", "0"], "argument --worlds: must be >= 1, got 0"),
    (["eval", "--episodes", "1", "--workers", "0"], "argument --workers: must be >= 1, got 0"),
    (["bench", "remote", "--vehicles", "0"], "argument --vehicles: must be >= 1, got 0"),
    (["serve", "--max-batch", "0"], "argument --max-batch: must be >= 1, got 0"),
    (["monitor", "--port", "0"], "argument --port: must be in 1..65535, got 0"),
])
def test_an_out_of_range_argument_is_one_line_naming_it(argv: list[str], says: str,
                                                         capsys: pytest.CaptureFixture[str]) -> None:
    assert says in _refused(argv, capsys)


@pytest.mark.parametrize("command", [["eval", "--episodes", "1", "--policy", "random"],
                                     ["bench", "camera", "--frames", "1"],
                                     ["faults", "--only", "wind"]])
def test_an_output_file_that_cannot_be_written_is_refused_before_the_run(
        command: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    not_a_folder = tmp_path / "notes.txt"
    not_a_folder.write_text("a file, not a folder")
    err = _refused([*command, "--json", str(not_a_folder / "out.json")], capsys)
    assert "argument --json: cannot make the folder of" in err
    assert "argument --json: " in _refused([*command, "--json", str(tmp_path)], capsys)  # a folder


def test_a_repaired_log_that_cannot_be_written_is_refused_before_reading(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    not_a_folder = tmp_path / "notes.txt"
    not_a_folder.write_text("a file, not a folder")
    argv = ["log", "repair", str(tmp_path / "flight.mcap"), "-o", str(not_a_folder / "x.mcap")]
    err = _refused(argv, capsys)
    assert "argument -o/--output: cannot make the folder of" in err


def test_an_output_file_in_a_new_folder_is_written_and_an_existing_one_is_kept_until_the_end(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "new" / "deeper" / "eval.json"
    assert main(["eval", "--episodes", "1", "--policy", "random", "--json", str(out)]) == 0
    assert json.loads(out.read_text())["rows"]["random"]["full"]["n"] == 1
    assert "random" in capsys.readouterr().out
    out.write_text("the last run's report")
    # refused for another argument: the file that was there is untouched
    _refused(["eval", "--episodes", "1", "--max-steps", "0", "--json", str(out)], capsys)
    assert out.read_text() == "the last run's report"
