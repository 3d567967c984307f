"""The simulator's camera stub as a camera source: renders the scenario world from the true pose."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from flightapp.flight.cameras.protocol import IMAGE_SIZE, Frames
from sim.camera import CameraRig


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
