"""Worker pools (collect, eval): each process gets its share of the CPU cores for torch."""

from __future__ import annotations

import os

THREADS_ENV = "FLIGHTAPP_TORCH_THREADS"  # torch CPU threads per policy process (default: up to 4)


def share_cores(workers: int) -> None:
    """Pool initializer: give this worker 1/workers of the cores. Several processes each running
    torch on every core slow each other down ~10x (measured here: a DAgger collection with 2 workers
    ran at 20 s per episode, with 1 worker at 1.8 s)."""
    os.environ[THREADS_ENV] = str(max(1, (os.cpu_count() or 1) // max(1, workers)))
