"""CameraHealth: black and frozen frames are caught; a hovering vehicle's repeated view is not."""

from __future__ import annotations

import math

import numpy as np

from flightapp.flight.camera_health import CameraHealth

RNG = np.random.default_rng(0)


def img() -> np.ndarray:
    return RNG.integers(20, 230, (224, 224, 3), dtype=np.uint8)


def test_fresh_frames_are_healthy_and_black_ones_are_not() -> None:
    h = CameraHealth()
    for i in range(3):
        assert h.check(img(), img(), np.array([i * 4.0, 0, -20]), 0.0) is None
    assert h.check(np.zeros((224, 224, 3), np.uint8), img(), np.array([12.0, 0, -20]), 0.0) == "front camera black"
    assert h.check(img(), img(), np.array([16.0, 0, -20]), 0.0) is None  # recovers at once


def test_a_repeated_frame_while_hovering_is_fine_but_while_moving_is_frozen() -> None:
    h = CameraHealth()
    f, d = img(), img()
    pos = np.array([0.0, 0.0, -20.0])
    for _ in range(5):  # hovering: the same picture is the truth
        assert h.check(f, d.copy(), pos + 0.2, 0.01) is None
    h = CameraHealth()
    assert h.check(f, img(), pos, 0.0) is None
    assert h.check(f.copy(), img(), pos + np.array([4.0, 0, 0]), 0.0) == "front camera frozen"
    # once frozen, it stays frozen while the vehicle hovers (waiting for a picture that changes)
    assert h.check(f.copy(), img(), pos + np.array([4.0, 0, 0]), 0.0) == "front camera frozen"
    assert h.check(img(), img(), pos + np.array([4.0, 0, 0]), 0.0) is None


def test_turning_in_place_with_a_stuck_picture_is_frozen() -> None:
    h = CameraHealth()
    f, d = img(), img()
    pos = np.array([0.0, 0.0, -20.0])
    assert h.check(f, d, pos, 0.0) is None
    assert h.check(f, d, pos, math.radians(20)) == "front camera frozen, down camera frozen"


def test_a_flat_picture_repeated_while_turning_is_not_frozen() -> None:
    # the down view over one flat shade of ground (unseen-object episode 146: urban, 11 m up)
    h = CameraHealth()
    f, flat = img(), np.full((224, 224, 3), (135, 137, 135), np.uint8)
    pos = np.array([0.0, 0.0, -11.0])
    assert h.check(f, flat, pos, 0.0) is None
    assert h.check(img(), flat.copy(), pos, math.radians(20)) is None
    assert h.check(img(), flat.copy(), pos + np.array([4.0, 0, 0]), math.radians(40)) is None
    # one detail in it, and the same repeat is a stuck stream again
    dotted = flat.copy()
    dotted[100:120, 100:120] = 30
    assert h.check(img(), dotted, pos, 0.0) is None
    assert h.check(img(), dotted.copy(), pos, math.radians(20)) == "down camera frozen"
