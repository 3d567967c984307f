"""What the flight runtime needs of a camera: two 224x224 RGB views (front, down) on request."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

IMAGE_SIZE = 224


@dataclass
class Frames:
    front: np.ndarray  # 224x224x3 RGB uint8
    down: np.ndarray


class CameraSource(Protocol):
    def capture(self) -> Frames: ...

    def close(self) -> None: ...
