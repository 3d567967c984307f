"""Angle wrapping, shared by mission, the onboard code and the simulator (pure math, no imports of ours).

Two forms, kept apart on purpose: they differ in the last bit for most inputs (the floor-mod form rounds
``a + pi`` before wrapping), and each flight path's floating-point results depend on the one it uses.
"""

from __future__ import annotations

import math


def wrap_pi(angle_rad: float) -> float:
    """Wrap to [-pi, pi], exactly (``math.remainder``): the mission logic's and the runner's form."""
    return math.remainder(angle_rad, math.tau)


def wrap_pi_half_open(angle_rad: float) -> float:
    """Wrap to [-pi, pi) by floor modulo: the form of waypoint headings, the baseline, the simulator."""
    return (angle_rad + math.pi) % (2 * math.pi) - math.pi


__all__ = ["wrap_pi", "wrap_pi_half_open"]
