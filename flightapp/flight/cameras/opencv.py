"""Front and down cameras of a real vehicle: any OpenCV VideoCapture source (RTSP, V4L2, a file)."""

from __future__ import annotations

import cv2

from flightapp.common.errors import UserError
from flightapp.flight.cameras.protocol import IMAGE_SIZE, Frames


class VideoCaptureSource:
    """Front and down cameras from OpenCV VideoCapture sources (RTSP URL, V4L2 device index or path)."""

    def __init__(self, front: str, down: str) -> None:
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
