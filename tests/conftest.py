"""Shared pytest fixtures."""

from __future__ import annotations

import socket
from collections.abc import Callable

import pytest


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def free_port() -> Callable[[str], int]:
    """`free_port("udp")` / `free_port("tcp")`: a loopback port free right now (tests run in parallel)."""
    return lambda kind="udp": _free_port(socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
