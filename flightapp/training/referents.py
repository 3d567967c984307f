"""Referring-expression labels: which colour-category pairs each cell of the stacked views shows.

`flightapp collect` stores, per sample, a (16, 8) uint64 grid (front on top, 8 x 8 cells of 28 px per
view, the grounding queries' grid) whose bit ``pair_bit(colour, category)`` is set where an object of
that colour and category has a visible pixel in the cell. Training turns a share of each batch into
*referent* samples: the instruction is rewritten to name another object in view, and the target
mask becomes that object's cells. One image then teaches "the red car is here, the blue car is
there", the binding of words to objects that a from-scratch encoder does not get from one target
per episode.
"""

from __future__ import annotations

import numpy as np

from sim.scenario import SPLITS
from sim.world import CATEGORIES, COLOUR_NAMES, WorldObject

PAIRS: tuple[tuple[str, str], ...] = tuple((c, k) for c in COLOUR_NAMES for k in CATEGORIES)
if len(PAIRS) > 64:  # one uint64 bit per pair
    raise RuntimeError(f"{len(PAIRS)} colour-category pairs do not fit a uint64 cell")
_PAIR_BIT = {pair: bit for bit, pair in enumerate(PAIRS)}


def pair_bit(colour: str, category: str) -> int:
    """The bit of a colour-category pair in a cell (ValueError for words outside the vocabulary)."""
    try:
        return _PAIR_BIT[(colour, category)]
    except KeyError:
        raise ValueError(f"{colour} {category} is not a colour-category pair of the vocabulary") from None


def pair_cells_grid(front: np.ndarray, down: np.ndarray, objects: tuple[WorldObject, ...],
                    cols: int = 8) -> np.ndarray:
    """(16, 8) uint64 from the two label images (0 = none, i + 1 = objects[i]; larger labels are
    clutter and ignored): each cell ORs the bits of the objects with a visible pixel in it. Objects of
    the "wide" training words (sim/world.py) have no bit: referents name benchmark pairs only."""
    bits = np.zeros(len(objects) + 1, np.uint64)
    for i, o in enumerate(objects):
        bit = _PAIR_BIT.get((o.colour, o.category))
        if bit is not None:
            bits[i + 1] = np.uint64(1) << np.uint64(bit)
    out = []
    for lab in (front, down):
        h, w = lab.shape
        cell = np.where(lab <= len(objects), lab, 0).astype(np.intp)
        out.append(np.bitwise_or.reduce(bits[cell].reshape(cols, h // cols, cols, w // cols), axis=(1, 3)))
    return np.concatenate(out)


# The category head's classes (FreqNavConfig.category_classes): the seen split's categories.
CATEGORY_CLASSES: tuple[str, ...] = SPLITS["seen"]["categories"]
_CLASS_BITS = np.array([sum(1 << _PAIR_BIT[(c, k)] for c in COLOUR_NAMES) for k in CATEGORY_CLASSES], np.uint64)


def category_cells(cells: np.ndarray) -> np.ndarray:
    """(..., 16, 8, len(CATEGORY_CLASSES)) float32 from (..., 16, 8) pair cells: 1 where an object of
    that category, whatever its colour, has a visible pixel in the cell."""
    cells = np.asarray(cells, np.uint64)[..., None]
    return ((cells & _CLASS_BITS) != 0).astype(np.float32)


def visible_pairs(cells: np.ndarray) -> list[tuple[str, str]]:
    """The colour-category pairs with a pixel in any cell of one sample's (16, 8) grid."""
    union = int(np.bitwise_or.reduce(cells.ravel()))
    return [p for b, p in enumerate(PAIRS) if union >> b & 1]


def pair_mask(cells: np.ndarray, colour: str, category: str) -> np.ndarray:
    """(16, 8) float32: 1 where the pair has a visible pixel (the target-mask label for it)."""
    bit = np.uint64(pair_bit(colour, category))
    return ((cells >> bit) & np.uint64(1)).astype(np.float32)
