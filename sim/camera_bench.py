"""Camera stub throughput benchmark (frames per second per camera, single-threaded OpenCV)."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np

from sim.camera import CameraRig, euler_to_quat
from sim.world import generate_world


def bench_camera(
    n_frames: int = 500,
    seed: int = 0,
    ground_style: str = "urban",
    altitude_m: float = 25.0,
    threads: int = 1,
) -> dict[str, float]:
    """Render n_frames per camera along a circling flight over a generated world.

    Returns {"front_fps", "down_fps", "both_fps", "n_frames", "n_boxes", "setup_s"}; OpenCV
    runs with `threads` threads during the measurement (1 = one core), restored afterwards.
    """
    if n_frames < 1:
        raise ValueError("n_frames must be >= 1")
    t0 = time.perf_counter()
    world = generate_world(seed, ground_style, "truck", "red", 150.0, 0.0)
    rig = CameraRig(world)
    setup_s = time.perf_counter() - t0

    # A circle of radius 150 m around the start, with some roll/pitch as in real flight.
    poses = []
    for i in range(n_frames):
        a = 2 * math.pi * i / n_frames
        pos = np.array([150 * math.cos(a), 150 * math.sin(a), -altitude_m])
        q = euler_to_quat(math.radians(5) * math.sin(3 * a), math.radians(-8), a + math.pi / 2)
        poses.append((pos, q))

    old_threads = cv2.getNumThreads()
    cv2.setNumThreads(threads)
    try:
        rig.render_view("front", *poses[0])  # warm caches
        result: dict[str, float] = {}
        for which in ("front", "down"):
            t = time.perf_counter()
            for pos, q in poses:
                rig.render_view(which, pos, q)
            result[f"{which}_fps"] = n_frames / (time.perf_counter() - t)
        t = time.perf_counter()
        for pos, q in poses:
            rig.render(pos, q)
        result["both_fps"] = n_frames / (time.perf_counter() - t)
    finally:
        cv2.setNumThreads(old_threads)
    result["n_frames"] = float(n_frames)
    result["n_boxes"] = float(len(rig.boxes))
    result["setup_s"] = setup_s
    return result


if __name__ == "__main__":
    for style in ("urban", "forest"):
        print(style, {k: round(v, 1) for k, v in bench_camera(ground_style=style).items()})
