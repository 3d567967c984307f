"""Where the package keeps the checkpoints it ships (trained by flightapp's own training jobs)."""

from pathlib import Path

CHECKPOINT_DIR = Path(__file__).resolve().parents[1] / "checkpoints"
