"""Size lexicon: how big the thing a noun names usually is (length, width, height in metres).

A pretrained vision-language backbone (the paper's Qwen2.5-VL) knows that a bus is long and a
bicycle thin before it ever flies; the ``tiny`` backbone's vision encoder is trained here from
scratch, so a category word it never saw in a demonstration ("boat") is only a MiniLM embedding to
it, and a ridge fit from that embedding to footprint misses "bicycle" by a factor of two (see
sim/world.py BROAD_CATEGORY_SIZES). This table is that outside knowledge, and only that: typical
real-world dimensions written from general knowledge (a 40 ft ISO container, a family saloon, a
small motorboat), not this simulator's size table (sim/world.py); where the world's object is of the
common kind the two agree roughly, elsewhere not (the table's "boat" is 6 m, the world's 7 m). With
``config.size_lexicon`` the tiny backbone adds a learned projection of the named noun's log size to
every instruction token (flightapp/freqnav/backbones.py), as it does for the colour lexicon.
"""

from __future__ import annotations

import math
import re

import numpy as np

# noun: (length, width, height) m, length >= width; the everyday kind of the thing
SIZES_M: dict[str, tuple[float, float, float]] = {
    # road vehicles
    "car": (4.5, 1.8, 1.5), "automobile": (4.5, 1.8, 1.5), "sedan": (4.8, 1.8, 1.45),
    "taxi": (4.7, 1.8, 1.5), "hatchback": (4.0, 1.75, 1.45), "coupe": (4.5, 1.8, 1.35),
    "wagon": (4.8, 1.8, 1.5), "suv": (4.8, 1.9, 1.75), "convertible": (4.5, 1.8, 1.35),
    "roadster": (4.0, 1.75, 1.25), "racecar": (5.0, 1.9, 1.0), "limousine": (6.5, 1.9, 1.5),
    "hearse": (5.8, 2.0, 1.8), "jeep": (4.2, 1.8, 1.8), "humvee": (4.6, 2.2, 1.9),
    "pickup": (5.5, 2.0, 1.85), "van": (5.0, 2.0, 2.2), "minibus": (6.0, 2.0, 2.5),
    "bus": (12.0, 2.5, 3.2), "truck": (8.0, 2.5, 3.5), "lorry": (8.0, 2.5, 3.5),
    "semi": (16.5, 2.5, 4.0), "tanker": (13.0, 2.5, 3.6), "flatbed": (10.0, 2.5, 1.5),
    "trailer": (6.0, 2.4, 2.5), "horsebox": (6.5, 2.3, 3.0), "bicycle": (1.75, 0.6, 1.05),
    "bike": (1.75, 0.6, 1.05), "buggy": (3.0, 1.6, 1.5), "cart": (2.4, 1.2, 1.8),
    "carriage": (4.0, 1.6, 2.2),
    # machines
    "tractor": (4.0, 2.2, 2.8), "forklift": (3.0, 1.2, 2.1), "excavator": (9.5, 3.0, 3.0),
    "digger": (7.0, 2.5, 2.8), "bulldozer": (6.0, 3.5, 3.2), "loader": (7.0, 2.6, 3.3),
    "crane": (13.0, 2.8, 3.8), "roller": (4.5, 2.2, 3.0), "grader": (8.5, 2.5, 3.3),
    "harvester": (9.0, 3.5, 3.8), "plough": (3.0, 2.5, 1.2), "snowplow": (7.0, 2.6, 3.0),
    "snowcat": (6.0, 3.0, 2.7), "mower": (1.8, 1.2, 1.1), "tank": (7.5, 3.6, 2.4),
    "cannon": (4.0, 2.0, 1.5), "generator": (2.5, 1.1, 1.5), "compressor": (3.0, 1.6, 1.5),
    "transformer": (2.5, 2.0, 2.5),
    # aircraft, boats
    "helicopter": (12.0, 2.5, 3.5), "glider": (15.0, 7.0, 1.5), "airplane": (11.0, 8.0, 2.7),
    "rocket": (20.0, 2.0, 2.0), "boat": (6.0, 2.3, 1.5),
    # containers, goods
    "container": (12.2, 2.44, 2.6), "crate": (1.2, 1.0, 1.0), "pallet": (1.2, 1.0, 0.15),
    "barrel": (0.6, 0.6, 0.9), "box": (0.6, 0.4, 0.4), "sandbag": (0.7, 0.4, 0.15),
    "dumpster": (2.0, 1.8, 1.3), "tarp": (5.0, 4.0, 0.05), "haystack": (6.0, 4.0, 3.0),
    "woodpile": (3.0, 1.2, 1.3), "wheelbarrow": (1.5, 0.65, 0.7), "trolley": (1.0, 0.6, 1.0),
    "sled": (2.0, 0.8, 0.5),
    # furniture
    "sofa": (2.1, 0.9, 0.85), "piano": (1.6, 1.5, 1.0), "table": (2.0, 1.0, 0.75),
    "bench": (1.8, 0.6, 0.8), "bed": (2.0, 1.6, 0.6), "mattress": (2.0, 1.5, 0.25),
    "fridge": (0.9, 0.75, 1.8), "cabinet": (1.0, 0.5, 1.8), "desk": (1.5, 0.75, 0.75),
    "trampoline": (4.3, 4.3, 0.9),
    # small buildings, shelters
    "tent": (3.5, 3.0, 2.0), "marquee": (12.0, 6.0, 3.5), "gazebo": (3.5, 3.5, 2.8),
    "awning": (4.0, 2.5, 2.5), "stall": (3.0, 2.0, 2.3), "booth": (1.2, 1.0, 2.3),
    "kiosk": (3.0, 2.0, 2.6), "shed": (3.0, 2.5, 2.3), "hut": (4.0, 3.0, 2.5),
    "cabin": (7.0, 5.0, 3.5), "portacabin": (6.0, 3.0, 2.6), "garage": (6.0, 3.5, 2.8),
    "greenhouse": (6.0, 3.0, 2.5), "pool": (10.0, 5.0, 0.3), "fountain": (5.0, 5.0, 1.5),
}
# log sizes are centred here (a mid-sized thing) so the features are of order 1
_CENTRE_M = (4.0, 2.0, 2.0)
FEATURE_DIM = 4  # log length, width, height about _CENTRE_M, and a "a sized noun was named" flag
MIN_ALTITUDE_M = 1.0  # on the ground the log would run away; nothing is measured from there
ZOOM_RANGE = (1 / 8, 8.0)  # beyond this the magnified view is a few pixels, or one pixel blown up
_WORD = re.compile(r"[a-z]+")


def size_word(instruction: str) -> str | None:
    """The first word of the instruction (or its singular) that the lexicon sizes, None if none."""
    for w in _WORD.findall(instruction.lower()):
        if w in SIZES_M:
            return w
        if w.endswith("s") and w[:-1] in SIZES_M:  # plurals ("trucks")
            return w[:-1]
    return None


def size_features(instructions: list[str], altitude_m: np.ndarray | None = None) -> np.ndarray:
    """(B, FEATURE_DIM) float32: each instruction's named noun as log(size / centre) and a flag (zeros: none);
    with ``altitude_m`` (B,) one more column, log(altitude / 20 m), so that a linear map of the row can
    give the noun's expected log size in pixels (log size - log altitude + log focal length)."""
    out = np.zeros((len(instructions), FEATURE_DIM + (altitude_m is not None)), np.float32)
    for i, text in enumerate(instructions):
        word = size_word(text)
        if word is not None:
            out[i, :3] = [math.log(s / c) for s, c in zip(SIZES_M[word], _CENTRE_M)]
            out[i, 3] = 1.0
    if altitude_m is not None:
        out[:, FEATURE_DIM] = np.log(np.maximum(np.asarray(altitude_m, np.float64), MIN_ALTITUDE_M) / 20.0)
    return out


def view_zoom(instructions: list[str], altitude_m: np.ndarray, focal_px: float,
              length_px: float) -> np.ndarray:
    """(B,) float32 magnification of a nadir view about its centre that makes the named noun's typical
    length span ``length_px`` pixels at this altitude (its top face, altitude minus its typical height,
    is what the camera sees); 1 where the instruction names no sized noun."""
    alt = np.asarray(altitude_m, np.float64).reshape(-1)
    out = np.ones(len(instructions), np.float32)
    for i, text in enumerate(instructions):
        word = size_word(text)
        if word is not None:
            length, _, height = SIZES_M[word]
            px = length * focal_px / max(alt[i] - height, MIN_ALTITUDE_M)
            out[i] = float(np.clip(length_px / px, *ZOOM_RANGE))
    return out
