"""A Li-ion pack model: state of charge from drawn current, voltage with internal-resistance sag."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sim.state import BatteryState


@dataclass(frozen=True)
class BatteryParams:
    cells: int = 4
    capacity_mah: float = 5000.0
    internal_resistance_ohm: float = 0.04
    avionics_current_a: float = 0.6
    # Electrical power per motor ~ T^1.5 (momentum theory); this folds disk area, figure of merit
    # and motor efficiency together so a 1.5 kg hover draws ~11 A from a 4S pack.
    power_per_thrust15_w: float = 5.9


class Battery:
    """Integrates consumed charge; `sag` scales capacity down to inject a weak or failing pack."""

    def __init__(self, params: BatteryParams | None = None, initial_soc: float = 1.0) -> None:
        self.params = params or BatteryParams()
        self.consumed_mah = (1.0 - initial_soc) * self.params.capacity_mah
        self.capacity_scale = 1.0
        self._current = 0.0
        self._voltage = self._open_circuit(initial_soc) * self.params.cells

    @property
    def remaining(self) -> float:
        cap = self.params.capacity_mah * self.capacity_scale
        return float(np.clip(1.0 - self.consumed_mah / cap, 0.0, 1.0))

    def update(self, motor_thrust_n: np.ndarray, dt: float) -> None:
        p = self.params
        soc = self.remaining
        v_oc = self._open_circuit(soc) * p.cells
        power = p.power_per_thrust15_w * float(np.sum(np.clip(motor_thrust_n, 0, None) ** 1.5))
        self._current = p.avionics_current_a + power / max(v_oc, 1.0)
        self._voltage = v_oc - self._current * p.internal_resistance_ohm
        self.consumed_mah += self._current * dt / 3.6

    def force_remaining(self, fraction: float) -> None:
        """Set the state of charge directly (fault injection: battery low / critical)."""
        cap = self.params.capacity_mah * self.capacity_scale
        self.consumed_mah = (1.0 - float(np.clip(fraction, 0.0, 1.0))) * cap

    def state(self) -> BatteryState:
        return BatteryState(self._voltage, self._current, self.remaining, self.consumed_mah)

    @staticmethod
    def _open_circuit(soc: float) -> float:
        """Per-cell open-circuit voltage: flat plateau, steep knee below 15 %."""
        knee = max(0.0, 0.15 - soc) / 0.15
        return 3.5 + 0.7 * soc - 0.35 * knee
