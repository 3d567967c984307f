"""Shared pytest fixtures, and how the suite shares the cores when it runs in parallel (`pytest -n 2`)."""

from __future__ import annotations

import os
import socket
from collections.abc import Callable

import pytest

from flightapp.common import net
from flightapp.common.workers import THREADS_ENV, share_cores

# Under pytest-xdist every worker is a process of its own: torch on every core in each of them slows all of
# them down many times over (flightapp/common/workers.py), so each worker, and every flightapp it starts, gets its
# share of the cores, as an eval worker does.
_WORKERS = int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))
if _WORKERS > 1:
    share_cores(_WORKERS)
    os.environ.setdefault("OMP_NUM_THREADS", os.environ[THREADS_ENV])  # torch's default in subprocesses
    import torch

    torch.set_num_threads(int(os.environ[THREADS_ENV]))


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The flights through real MAVLink run in real time, one after another on one worker (as the biggest
    group it is handed out first), while the other workers take the lockstep and CPU-bound tests."""
    for item in items:
        if item.get_closest_marker("sitl") is not None:
            item.add_marker(pytest.mark.xdist_group("realtime"))


@pytest.fixture
def free_port() -> Callable[[str], int]:
    """`free_port("udp")` / `free_port("tcp")`: a loopback port free right now (tests run in parallel)."""
    return lambda kind="udp": net.free_port(socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM)
