"""The colour lexicon (flightapp/lexicon/colours.py) and the tiny backbone's use of it."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from flightapp.freqnav.config import tiny
from flightapp.freqnav.model import FreqNavModel
from flightapp.lexicon.colours import (
    LEXICON_RGB,
    colour_features,
    colour_word,
    look_alike_names,
    rename_colour,
)
from sim.scenario import HELD_OUT_COLOURS, parse_target
from sim.world import ALL_COLOURS

HELD_OUT = {c: ALL_COLOURS[c] for c in HELD_OUT_COLOURS}


def test_colour_word_and_features_come_from_the_lexicon_not_the_world_palette() -> None:
    assert colour_word("go to the orange boat and touch down on it") == "orange"
    assert colour_word("land on the firebrick truck") == "firebrick"
    assert colour_word("land on the truck") is None
    f = colour_features(["land on the orange boat", "land on the truck"])
    assert f.shape == (2, 4) and f.dtype == np.float32
    # CSS orange is (255, 165, 0); the simulator renders (245, 125, 25)
    assert np.allclose(f[0], [1.0, 2 * 165 / 255 - 1, -1.0, 1.0], atol=1e-6)
    assert not f[1].any()


def test_look_alike_names_keep_the_label_true_and_never_show_a_held_out_colour() -> None:
    names = look_alike_names(ALL_COLOURS, HELD_OUT)
    assert "firebrick" in names["red"] and "gray" in names["grey"]
    assert not set(names) & set(HELD_OUT)
    held = [np.asarray(v, float) for v in HELD_OUT.values()] + [np.asarray(LEXICON_RGB[c]) * 255 for c in HELD_OUT]
    for word, offered in names.items():
        for name in offered:
            rgb = np.asarray(LEXICON_RGB[name]) * 255
            assert name not in ALL_COLOURS and "orange" not in name and "silver" not in name
            assert np.linalg.norm(rgb - np.asarray(ALL_COLOURS[word], float)) <= 50
            assert all(np.linalg.norm(rgb - h) > 60 for h in held), (word, name)
    # darkorange and lightgrey look like the held-out colours: no training instruction uses them
    assert all("darkorange" not in v and "lightgrey" not in v for v in names.values())


def test_rename_colour_replaces_only_the_colour_word() -> None:
    names = look_alike_names(ALL_COLOURS, HELD_OUT)
    rng = np.random.default_rng(0)
    out = rename_colour("find the red car and land on it", names, rng)
    assert out is not None and out.replace(colour_word(out) or "", "red") == "find the red car and land on it"
    assert parse_target(out) == (None, "car") and colour_word(out) in names["red"]
    assert rename_colour("land on the black van", names, rng) is None  # black has no look-alike name
    assert rename_colour("land on the van", names, rng) is None


def test_the_lexicon_adds_its_projection_to_every_instruction_token_and_starts_as_the_identity() -> None:
    torch.manual_seed(0)
    plain = FreqNavModel(tiny()).eval()
    lex = FreqNavModel(tiny(colour_lexicon=True)).eval()
    lex.load_state_dict(plain.state_dict(), strict=False)  # only the lexicon's own weights are new
    texts = ["land on the orange boat", "land on the car"]
    with torch.no_grad():
        a, b = plain.backbone.encode_text(texts), lex.backbone.encode_text(texts)
        assert torch.equal(a.tokens, b.tokens)  # zero-initialised: a trained checkpoint keeps its behaviour
        torch.nn.init.normal_(lex.backbone.lexicon.weight)
        torch.nn.init.normal_(lex.backbone.lexicon.bias)
        c = lex.backbone.encode_text(texts)
        feats = torch.from_numpy(colour_features(texts))
        expected = lex.backbone.lexicon(feats)[:, None, :]
        assert torch.allclose(c.tokens - a.tokens, expected.expand_as(a.tokens), atol=1e-5)
        assert not torch.allclose(expected[0], expected[1])  # a colour and no colour differ


def test_the_lexicon_is_refused_for_a_pretrained_backbone() -> None:
    with pytest.raises(ValueError, match="colour_lexicon"):
        tiny(backbone="qwen2.5-vl", colour_lexicon=True)


def test_a_colour_matches_in_light_and_shade_and_not_another_hue() -> None:
    from flightapp.lexicon.colours import colour_mask

    kw = dict(hue_tol_deg=20.0, saturation_ratio=0.5, min_value=0.15, grey_saturation=0.15, grey_value_tol=0.12)
    # a red roof as a camera might see it (not CSS red), lit and in shade, a blue one, grey ground
    pixels = np.array([[(200, 30, 35), (110, 16, 19), (30, 70, 200), (128, 128, 124)]], np.uint8)
    assert colour_mask(pixels, "red", lit_value_ratio=None, **kw)[0].tolist() == [255, 255, 0, 0]
    # counting lit faces only, the shaded side drops out
    assert colour_mask(pixels, "red", lit_value_ratio=0.6, **kw)[0].tolist() == [255, 0, 0, 0]
    assert colour_mask(pixels, "blue", lit_value_ratio=None, **kw)[0].tolist() == [0, 0, 255, 0]
    # a grey has no hue: it matches unsaturated pixels of about its brightness (CSS gray is 128)
    assert colour_mask(pixels, "gray", lit_value_ratio=None, **kw)[0].tolist() == [0, 0, 0, 255]
    assert not colour_mask(pixels, "white", lit_value_ratio=None, **kw).any()


def test_target_words_come_from_the_lexicons() -> None:
    from flightapp.lexicon.target import target_words

    assert target_words("Land on the RED trucks!") == ("red", "truck")
    assert target_words("touch down on the red lorry") == ("red", "lorry")
    assert target_words("fly north-east and land on the tan tent") == ("tan", "tent")
    assert target_words("aterriza en el camión rojo") == (None, None)


def test_the_shipped_css_table_is_matplotlib_s() -> None:
    from matplotlib.colors import CSS4_COLORS, to_rgb

    from flightapp.lexicon.colours import LEXICON_RGB

    assert list(LEXICON_RGB) == list(CSS4_COLORS)
    for name, hex_ in CSS4_COLORS.items():
        assert LEXICON_RGB[name] == to_rgb(hex_), name
