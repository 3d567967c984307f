"""The camera stub of an external `flightapp sim`: the true pose comes over its control port and the
app renders the same scenario world locally, so both cameras see what the simulated vehicle sees."""

from __future__ import annotations

import numpy as np

from flightapp.common.errors import UserError
from sim.control_port import ControlClient


class SimPoseClient:
    """The sim's true pose over its control port; `camera_fault()` answers from the same reply, so
    `SimCameraSource(world, client.pose, client.camera_fault)` renders the sim's camera faults."""

    def __init__(self, port: int) -> None:
        self._camera_fault: str | None = None
        try:
            self._client = ControlClient(port)
            self._client.call({"cmd": "ping"})
        except OSError as e:
            raise UserError(f"cannot reach the sim's control port 127.0.0.1:{port}: {e.strerror or e}") from None

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        reply = self._client.call({"cmd": "state"})
        fault = reply.get("camera_fault")
        self._camera_fault = fault if fault in ("freeze", "black") else None
        return np.array(reply["position_ned"], dtype=float), np.array(reply["quaternion"], dtype=float)

    def camera_fault(self) -> str | None:
        """The camera fault ("freeze", "black" or None) in the last `pose()` reply."""
        return self._camera_fault
