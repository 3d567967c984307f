"""Camera health: is a frame fit to steer by? (pure logic, no I/O)

Two faults a policy cannot see for itself: a black frame (a dead sensor or a lens cap: the policy
would search forever, or worse, ground on noise) and a frozen stream (a stuck driver repeating its
last frame: the policy would keep steering toward where the target *was*). A hovering vehicle can
legitimately see the same picture twice, so a repeat counts as frozen only if the vehicle moved or
turned since that picture was first seen; once frozen, it stays so until the picture changes. A
picture with no detail (one flat shade: the down view over a bare car park) looks the same after any
move or turn, so its repeats prove nothing: counted, a vehicle turning over one would be handed to
the operator as "down camera frozen".
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from mission.angles import wrap_pi

BLACK_MEAN = 3.0  # mean 8-bit intensity below which a frame is black
MOVED_M = 1.5  # motion since the repeated frame was first seen that proves the stream is stuck
TURNED_RAD = math.radians(8.0)
FLAT_STD = 1.0  # a frame whose every channel varies less than this (8-bit levels) over the image is flat


@dataclass
class _ViewState:
    frame: np.ndarray | None = None
    first_pose: tuple[np.ndarray, float] | None = None
    frozen: bool = False


class CameraHealth:
    """Feed every captured pair with the vehicle pose; ``check`` says what is wrong, or None."""

    def __init__(self) -> None:
        self._views = {"front": _ViewState(), "down": _ViewState()}

    def check(self, front: np.ndarray, down: np.ndarray, position_ned: np.ndarray, yaw_rad: float) -> str | None:
        faults = []
        for name, img in (("front", front), ("down", down)):
            st = self._views[name]
            if float(np.mean(img)) < BLACK_MEAN:
                faults.append(f"{name} camera black")
                st.frame, st.first_pose, st.frozen = None, None, False
                continue
            if st.frame is not None and st.frame.shape == img.shape and np.array_equal(st.frame, img):
                assert st.first_pose is not None
                p0, y0 = st.first_pose
                moved = float(np.linalg.norm(np.asarray(position_ned, float)[:2] - p0[:2]))
                turned = abs(wrap_pi(yaw_rad - y0))
                if st.frozen or ((moved > MOVED_M or turned > TURNED_RAD) and not _flat(img)):
                    st.frozen = True
                    faults.append(f"{name} camera frozen")
            else:
                st.frame = img.copy()
                st.first_pose = (np.asarray(position_ned, float).copy(), float(yaw_rad))
                st.frozen = False
        return ", ".join(faults) or None


def _flat(img: np.ndarray) -> bool:
    """Whether a frame is one shade all over (the same after any move or turn)."""
    return bool((img.reshape(-1, img.shape[-1]).std(axis=0) < FLAT_STD).all())
