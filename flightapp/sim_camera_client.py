"""The camera stub of an external `flightapp sim`: the true pose comes over its control port and the
app renders the same scenario world locally, so both cameras see what the simulated vehicle sees."""

from __future__ import annotations

import numpy as np

from flightapp.errors import UserError


class SimPoseClient:
    def __init__(self, port: int) -> None:
        from sim.control_port import ControlClient

        try:
            self._client = ControlClient(port)
            self._client.call({"cmd": "ping"})
        except OSError as e:
            raise UserError(f"cannot reach the sim's control port 127.0.0.1:{port}: {e.strerror or e}") from None

    def pose(self) -> tuple[np.ndarray, np.ndarray]:
        reply = self._client.call({"cmd": "state"})
        return np.array(reply["position_ned"], dtype=float), np.array(reply["quaternion"], dtype=float)
