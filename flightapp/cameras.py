"""Camera sources: the sim's camera stub, or any OpenCV VideoCapture source on a real vehicle."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from flightapp.errors import UserError

IMAGE_SIZE = 224


@dataclass
class Frames:
    front: np.ndarray  # 224x224x3 RGB uint8
    down: np.ndarray


class CameraSource(Protocol):
    def capture(self) -> Frames: ...

    def close(self) -> None: ...


class SimCameraSource:
    """Renders the sim's two cameras from the vehicle's TRUE pose (what a real camera would see).

    `camera_fault`, when given, is asked after the pose on every capture (so a control-port client
    can answer both from one reply) and says None, "freeze" (repeat the last frames) or "black".
    """

    def __init__(
        self,
        world,  # type: ignore[no-untyped-def]
        true_pose: Callable[[], tuple[np.ndarray, np.ndarray]],
        camera_fault: Callable[[], str | None] | None = None,
    ) -> None:
        from sim.camera import CameraRig

        self.rig = CameraRig(world)
        self._true_pose = true_pose
        self._camera_fault = camera_fault
        self._last: Frames | None = None

    def capture(self) -> Frames:
        position, quaternion = self._true_pose()
        fault = self._camera_fault() if self._camera_fault is not None else None
        if fault == "black":
            black = np.zeros((IMAGE_SIZE, IMAGE_SIZE, 3), dtype=np.uint8)
            return Frames(black, black.copy())
        if fault == "freeze" and self._last is not None:
            # Copies: a consumer scribbling on a frame must not change the frozen picture.
            return Frames(self._last.front.copy(), self._last.down.copy())
        front, down = self.rig.render(position, quaternion)
        self._last = Frames(front, down)
        return Frames(front.copy(), down.copy())

    def close(self) -> None:
        pass


class VideoCaptureSource:
    """Front and down cameras from OpenCV VideoCapture sources (RTSP URL, V4L2 device index or path)."""

    def __init__(self, front: str, down: str) -> None:
        import cv2

        self._caps = []
        for name, src in (("front", front), ("down", down)):
            target: int | str = int(src) if src.isdigit() else src
            cap = cv2.VideoCapture(target)
            if not cap.isOpened():
                for c in self._caps:
                    c.release()
                raise UserError(f"cannot open {name} camera {src!r}")
            self._caps.append(cap)

    def capture(self) -> Frames:
        import cv2

        views = []
        for cap in self._caps:
            ok, bgr = cap.read()
            if not ok:
                raise RuntimeError("camera read failed")
            rgb = cv2.cvtColor(cv2.resize(bgr, (IMAGE_SIZE, IMAGE_SIZE)), cv2.COLOR_BGR2RGB)
            views.append(rgb)
        return Frames(views[0], views[1])

    def close(self) -> None:
        for cap in self._caps:
            cap.release()
