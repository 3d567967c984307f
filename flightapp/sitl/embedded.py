"""The embedded SITL: `flightapp sim` started as a child process on free loopback ports.

A separate process, not a thread, so the simulator's physics never competes with the app for the
GIL, and the app talks to it exactly as it would to PX4 SITL: MAVLink over UDP, plus the sim's
control port for the camera stub's true pose.
"""

from __future__ import annotations

import ctypes
import os
import re
import signal
import socket
import subprocess
import sys
import threading
from pathlib import Path

from flightapp.common.errors import UserError
from flightapp.common.net import free_port


class EmbeddedSitl:
    """Start with `start()`, stop with `stop()` (SIGINT, then kill); `url` and `control_port` once up."""

    def __init__(self, scenario_path: Path, speed: float = 1.0, seed: int = 0) -> None:
        self.scenario_path = scenario_path
        self.speed = speed
        self.seed = seed
        self.url = ""
        self.control_port = 0
        self._proc: subprocess.Popen[str] | None = None

    def start(self, timeout_s: float = 30.0) -> None:
        port = free_port(socket.SOCK_DGRAM)
        cmd = [sys.executable, "-m", "flightapp.cli", "sim", "--scenario", str(self.scenario_path),
               "--port", str(port), "--bind-port", "0", "--qgc-port", "0", "--control-port", "0",
               "--speed", f"{self.speed:g}", "--seed", str(self.seed)]
        self._proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                      env={**os.environ, "PYTHONUNBUFFERED": "1"}, preexec_fn=_die_with_parent)
        line = _readline_with_timeout(self._proc, timeout_s)
        match = re.search(r"udpin://[0-9.]+:(\d+).*?tcp 127\.0\.0\.1:(\d+)", line or "")
        if match is None:
            err = self._proc.stderr.read() if self._proc.poll() is not None and self._proc.stderr else ""
            self.stop()
            raise UserError(f"embedded SITL did not start: {(err or line or 'no output').strip()[:200]}")
        self.url = f"udpin://127.0.0.1:{match.group(1)}"
        self.control_port = int(match.group(2))
        # Keep draining its pipes so a chatty SITL never blocks on a full pipe.
        for stream in (self._proc.stdout, self._proc.stderr):
            threading.Thread(target=_drain, args=(stream,), daemon=True).start()

    def stop(self, timeout_s: float = 5.0) -> None:
        proc, self._proc = self._proc, None
        if proc is None or proc.poll() is not None:
            return
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

    def __enter__(self) -> EmbeddedSitl:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


def _die_with_parent() -> None:
    """In the child: ask Linux to SIGTERM it when the app dies, even by SIGKILL (no orphaned SITL)."""
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)  # PR_SET_PDEATHSIG
    except OSError:
        pass


def _readline_with_timeout(proc: subprocess.Popen[str], timeout_s: float) -> str | None:
    out: list[str] = []
    reader = threading.Thread(target=lambda: out.append(proc.stdout.readline() if proc.stdout else ""), daemon=True)
    reader.start()
    reader.join(timeout_s)
    return out[0] if out else None


def _drain(stream) -> None:  # type: ignore[no-untyped-def]
    if stream is None:
        return
    for _ in stream:
        pass
