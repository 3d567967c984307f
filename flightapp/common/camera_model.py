"""The pinhole model of the vehicle's two cameras: intrinsics and mounting, from their calibration.

Policies and checks project pixels to the ground through these. The default calibration is the one
of the cameras `flightapp mission` flies with (the simulator's stub, and a real vehicle fitted to
match it): 224 x 224 px, 90 deg horizontal field of view, the front camera pitched 25 deg down, the
down camera at nadir; tests/test_camera.py checks it against the stub the simulator renders.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics and mounting of one camera."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_body_cam: np.ndarray = field(repr=False)  # camera -> body rotation (columns: camera x, y, z in body)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])


# Camera axes (x right, y down, z optical) as columns in the body frame (x forward, y right, z down).
_FORWARD = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_NADIR = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def _pitch_down(angle_rad: float) -> np.ndarray:
    c, s = math.cos(-angle_rad), math.sin(-angle_rad)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def pinhole(name: str, size_px: int, hfov_deg: float, mounting: np.ndarray) -> CameraModel:
    """A square pinhole camera, principal point at the image centre (pixel centres at integers)."""
    focal = (size_px / 2) / math.tan(math.radians(hfov_deg) / 2)
    c = (size_px - 1) / 2.0
    return CameraModel(name, size_px, size_px, focal, focal, c, c, mounting)


IMAGE_PX = 224
HFOV_DEG = 90.0
FRONT_PITCH_DEG = 25.0
FRONT_CAMERA = pinhole("front", IMAGE_PX, HFOV_DEG, _pitch_down(math.radians(FRONT_PITCH_DEG)) @ _FORWARD)
DOWN_CAMERA = pinhole("down", IMAGE_PX, HFOV_DEG, _NADIR)
