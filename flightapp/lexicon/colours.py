"""Colour lexicon: the RGB value a colour word names, from the CSS4 colour table (148 names, in
css4_colours.json as matplotlib ships it; tests/test_lexicon.py checks the two agree).

A pretrained vision-language backbone (the paper's Qwen2.5-VL) knows what "orange" looks like
before it ever flies; the ``tiny`` backbone's vision encoder is trained here from scratch, so a
colour word it never saw in a demonstration is only a MiniLM embedding to it. The lexicon is that
missing outside knowledge, and only that: a general colour-name table, not this simulator's palette
(CSS "orange" is (255, 165, 0), the world renders (245, 125, 25)). With ``config.colour_lexicon``
the tiny backbone adds a learned projection of the named colour's lexicon RGB to every instruction
token (flightapp/freqnav/backbones.py), and training renames a share of the colours to CSS names of
about the same look (``--colour-synonyms``), so the model has to read the RGB and not the word.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path

import cv2
import numpy as np

# A table of data, not matplotlib's module: an onboard install has no plotting library.
CSS4_HEX: dict[str, str] = json.loads((Path(__file__).with_name("css4_colours.json")).read_text())


def _rgb(hex_: str) -> tuple[float, float, float]:
    return (int(hex_[1:3], 16) / 255.0, int(hex_[3:5], 16) / 255.0, int(hex_[5:7], 16) / 255.0)


LEXICON_RGB: dict[str, tuple[float, float, float]] = {name: _rgb(hex_) for name, hex_ in CSS4_HEX.items()}
FEATURE_DIM = 4  # centred RGB in [-1, 1] and a "a colour was named" flag
_WORD = re.compile(r"[a-z]+")


def colour_word(instruction: str) -> str | None:
    """The first word of the instruction that names a lexicon colour, None if it names none."""
    return next((w for w in _WORD.findall(instruction.lower()) if w in LEXICON_RGB), None)


def colour_features(instructions: list[str]) -> np.ndarray:
    """(B, FEATURE_DIM) float32: each instruction's named colour as 2 * rgb - 1 and a flag (zeros: none)."""
    out = np.zeros((len(instructions), FEATURE_DIM), np.float32)
    for i, text in enumerate(instructions):
        word = colour_word(text)
        if word is not None:
            out[i, :3] = 2.0 * np.asarray(LEXICON_RGB[word], np.float32) - 1.0
            out[i, 3] = 1.0
    return out


def look_alike_names(rendered: Mapping[str, tuple[int, int, int]], held_out: Mapping[str, tuple[int, int, int]],
                     max_rgb_distance: float = 50.0, held_out_margin: float = 60.0) -> dict[str, tuple[str, ...]]:
    """For each rendered colour word (0-255 RGB as the camera shows it), the lexicon names whose RGB is
    within ``max_rgb_distance`` of that look: renames that keep a training label true.

    Never offered: a name the world itself renders (it has its own look), a name containing a
    held-out word, or one within ``held_out_margin`` of a held-out colour's rendered or lexicon RGB,
    so that training never shows what a held-out colour looks like.
    """
    def rgb255(name: str) -> np.ndarray:
        return np.asarray(LEXICON_RGB[name]) * 255.0

    avoid = [np.asarray(v, float) for v in held_out.values()] + [rgb255(h) for h in held_out if h in LEXICON_RGB]
    out: dict[str, tuple[str, ...]] = {}
    for word, look in rendered.items():
        if word in held_out:
            continue
        names = []
        for name in LEXICON_RGB:
            if name in rendered or any(h in name for h in held_out):
                continue
            v = rgb255(name)
            if np.linalg.norm(v - np.asarray(look, float)) <= max_rgb_distance and \
                    all(np.linalg.norm(v - a) > held_out_margin for a in avoid):
                names.append(name)
        out[word] = tuple(names)
    return out


def rename_colour(instruction: str, names: Mapping[str, tuple[str, ...]], rng: np.random.Generator) -> str | None:
    """The instruction with its colour word replaced by one of its look-alike names, picked by rng;
    None when its colour word has none."""
    word = colour_word(instruction)
    choices = names.get(word, ()) if word is not None else ()
    if not choices:
        return None
    return re.sub(rf"\b{word}\b", choices[int(rng.integers(len(choices)))], instruction, count=1)


def colour_mask(img: np.ndarray, name: str, *, hue_tol_deg: float, saturation_ratio: float, min_value: float,
                lit_value_ratio: float | None, grey_saturation: float, grey_value_tol: float) -> np.ndarray:
    """uint8 mask (255 = match) of the pixels of an RGB image that look like the lexicon colour `name`.

    Light and shade scale a surface's brightness and keep its hue and saturation, so a chromatic
    colour matches on hue (within ``hue_tol_deg``), saturation (at least ``saturation_ratio`` of the
    named colour's) and a floor on brightness below which hue is noise; with ``lit_value_ratio`` only
    faces lit to at least that share of the named colour's brightness match (a top view's roofs, not
    their shaded sides). A grey (white, silver, black: saturation below ``grey_saturation``) has no
    hue: it matches unsaturated pixels within ``grey_value_tol`` of its brightness."""
    h_c, s_c, v_c = (float(x) for x in cv2.cvtColor(np.asarray(LEXICON_RGB[name], np.float32).reshape(1, 1, 3),
                                                    cv2.COLOR_RGB2HSV)[0, 0])
    hsv = cv2.cvtColor(np.asarray(img, np.float32) / 255.0, cv2.COLOR_RGB2HSV)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    if s_c < grey_saturation:
        m = (s < grey_saturation) & (np.abs(v - v_c) <= grey_value_tol)
    else:
        dh = np.abs((h - h_c + 180.0) % 360.0 - 180.0)
        m = (dh <= hue_tol_deg) & (s >= saturation_ratio * s_c) & (v >= min_value)
        if lit_value_ratio is not None:
            m &= v >= lit_value_ratio * v_c
    return m.astype(np.uint8) * 255
