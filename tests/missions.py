"""Shared by the log tests: fly a real lockstep oracle mission and hand back its outcome and log."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

from flightapp.cli import mission as mission_cli


def fly(log_dir: Path, *extra: str) -> tuple[dict, Path]:
    """Fly a real lockstep oracle mission; return its --json outcome and its log."""
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        mission_cli.main(["land on the red truck", "--lockstep", "--policy", "oracle", "--log-dir", str(log_dir),
                          "--json", *extra])
    outcome = json.loads(out.getvalue().strip().splitlines()[-1])
    return outcome, Path(outcome["log_path"])
