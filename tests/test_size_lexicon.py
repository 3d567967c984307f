"""The size lexicon (flightapp/lexicon/sizes.py) and the tiny backbone's use of it."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from flightapp.freqnav.backbones import magnify
from flightapp.freqnav.config import tiny
from flightapp.freqnav.model import FreqNavModel
from flightapp.lexicon.sizes import SIZES_M, size_features, size_word, view_zoom
from sim.scenario import _DIRECTION_TEMPLATES, _TEMPLATES, make_instruction
from sim.world import ALL_CATEGORY_SIZES


def test_every_world_category_is_sized_and_no_template_word_is() -> None:
    assert set(ALL_CATEGORY_SIZES) <= set(SIZES_M)  # held-out boat and bicycle too: general knowledge
    for template in (*_TEMPLATES, *_DIRECTION_TEMPLATES):
        assert size_word(template.format(colour="red", category="thing", direction="north")) is None
    rng = np.random.default_rng(0)
    for category in ALL_CATEGORY_SIZES:
        assert size_word(make_instruction("blue", category, rng, direction="west")) == category
    assert all(length >= width > 0 and height > 0 for length, width, height in SIZES_M.values())


def test_size_features_are_log_sizes_with_a_flag_and_plurals_count() -> None:
    f = size_features(["land on the red trucks", "land on the blue bicycle", "fly north and land"])
    assert f.shape == (3, 4) and f.dtype == np.float32
    assert f[0, 3] == f[1, 3] == 1.0 and not f[2].any()
    # a bus is longer than a bicycle by the ratio of their lexicon lengths, in log units
    bus, bike = size_features(["the bus", "the bicycle"])
    assert math.isclose(bus[0] - bike[0], math.log(SIZES_M["bus"][0] / SIZES_M["bicycle"][0]), rel_tol=1e-5)


def test_the_size_lexicon_adds_its_projection_to_every_instruction_token_and_starts_as_the_identity() -> None:
    torch.manual_seed(0)
    plain = FreqNavModel(tiny()).eval()
    sized = FreqNavModel(tiny(size_lexicon=True)).eval()
    sized.load_state_dict(plain.state_dict(), strict=False)  # only the lexicon's own weights are new
    texts = ["land on the orange boat", "land on the silver bicycle"]
    with torch.no_grad():
        a, b = plain.backbone.encode_text(texts), sized.backbone.encode_text(texts)
        assert torch.equal(a.tokens, b.tokens)  # zero-initialised: a trained checkpoint keeps its behaviour
        torch.nn.init.normal_(sized.backbone.size_lexicon.weight)
        torch.nn.init.normal_(sized.backbone.size_lexicon.bias)
        c = sized.backbone.encode_text(texts)
        expected = sized.backbone.size_lexicon(torch.from_numpy(size_features(texts)))[:, None, :]
        assert torch.allclose(c.tokens - a.tokens, expected.expand_as(a.tokens), atol=1e-5)
        assert not torch.allclose(expected[0], expected[1])  # a boat and a bicycle differ


def test_the_size_lexicon_is_refused_for_a_pretrained_backbone() -> None:
    with pytest.raises(ValueError, match="size_lexicon"):
        tiny(backbone="qwen2.5-vl", size_lexicon=True)


def test_with_altitude_a_linear_map_of_the_features_gives_the_size_in_pixels() -> None:
    texts = ["land on the red bus", "land on the red car", "land on the red bus"]
    altitude = np.array([20.0, 20.0, 10.0])
    f = size_features(texts, altitude)
    assert f.shape == (3, 5) and np.allclose(f[:, :4], size_features(texts))
    assert np.allclose(f[:, 4], np.log(altitude / 20.0))
    # log length in pixels = log length - log altitude + const: one fixed linear map of the row
    w = np.array([1.0, 0.0, 0.0, 0.0, -1.0])
    px = np.exp(f @ w)
    assert math.isclose(px[2] / px[0], 2.0, rel_tol=1e-5)  # the bus from half the height: twice as long
    assert math.isclose(px[0] / px[1], SIZES_M["bus"][0] / SIZES_M["car"][0], rel_tol=1e-5)


def test_the_altitude_column_reaches_the_tokens_and_the_state_is_required() -> None:
    torch.manual_seed(0)
    model = FreqNavModel(tiny(size_lexicon=True, size_altitude=True)).eval()
    with torch.no_grad():
        torch.nn.init.normal_(model.backbone.size_lexicon.weight)
    texts = ["land on the orange boat"] * 2
    state = torch.zeros(2, 6)
    state[:, 0] = torch.tensor([10.0, 20.0]) / 30.0  # state_vector's altitude scale
    with torch.no_grad():
        tokens = model.backbone.encode_text(texts, state).tokens
        expected = model.backbone.size_lexicon.weight[:, 4] * math.log(2.0)
        assert torch.allclose(tokens[1, 0] - tokens[0, 0], expected, atol=1e-5)
        with pytest.raises(ValueError, match="needs the UAV state"):
            model.backbone.encode_text(texts)
    with pytest.raises(ValueError, match="needs size_lexicon"):
        tiny(size_altitude=True)


def test_the_size_view_zoom_puts_the_named_length_at_the_same_pixel_count() -> None:
    texts = ["land on the red bus", "land on the red bus", "land on the blue bicycle", "fly north and land"]
    altitude = np.array([20.0, 10.0, 20.0, 20.0])
    zoom = view_zoom(texts, altitude, focal_px=112.0, length_px=42.0)
    for i in range(3):
        length, _, height = SIZES_M[size_word(texts[i])]
        native_px = length * 112.0 / (altitude[i] - height)
        assert math.isclose(native_px * zoom[i], 42.0, rel_tol=1e-5)
    assert zoom[1] < zoom[0] < 1.0 < zoom[2]  # lower is larger in the view; a bicycle is magnified
    assert zoom[3] == 1.0  # no sized noun: the native view


def test_magnify_scales_about_the_centre_and_undoes_itself() -> None:
    img = torch.zeros(1, 1, 224, 224)
    img[0, 0, 110:114, 72:152] = 1.0  # an 80 px bar through the centre
    out = magnify(img, torch.tensor([0.525]))
    cols = (out[0, 0, 112] > 0.5).nonzero().flatten()
    assert int(cols.max() - cols.min() + 1) == 42 and abs(float(cols.float().mean()) - 111.5) < 1.0
    ramp = torch.linspace(0.0, 1.0, 224).expand(1, 1, 224, 224)  # bilinear sampling is exact on it
    back = magnify(magnify(ramp, torch.tensor([2.0])), torch.tensor([0.5]))
    assert torch.allclose(back[0, 0, 60:164, 60:164], ramp[0, 0, 60:164, 60:164], atol=1e-5)
    assert magnify(img, torch.tensor([0.5]))[0, 0, :40].abs().max() == 0  # beyond the native view: zeros


def test_the_size_view_starts_as_the_identity_needs_the_state_and_reaches_only_the_down_view() -> None:
    torch.manual_seed(0)
    plain = FreqNavModel(tiny(film=True)).eval()
    viewed = FreqNavModel(tiny(film=True, size_view=True)).eval()
    assert set(viewed.state_dict()) - set(plain.state_dict()) == {
        k for k in viewed.state_dict() if k.startswith("backbone.vision.size_view.")}
    viewed.load_state_dict(plain.state_dict(), strict=False)
    texts = ["land on the red bus", "land on the orange boat"]
    state = torch.zeros(2, 6)
    state[:, 0] = torch.tensor([12.0, 25.0]) / 30.0
    stacked = torch.randint(0, 256, (2, 448, 224, 3), dtype=torch.uint8)
    with torch.no_grad():
        a = plain.backbone.encode_vision(stacked, plain.backbone.encode_text(texts, state))
        text = viewed.backbone.encode_text(texts, state)
        b = viewed.backbone.encode_vision(stacked, text)
        assert all(torch.equal(x, y) for x, y in zip(a, b))  # zero-initialised: a checkpoint flies as before
        torch.nn.init.normal_(viewed.backbone.vision.size_view.out.weight)
        c = viewed.backbone.encode_vision(stacked, text)
        assert torch.equal(c[0], a[0]) and not torch.allclose(c[1], a[1])  # the front grid is untouched
        with pytest.raises(ValueError, match="size_view needs the UAV state"):
            viewed.backbone.encode_text(texts)
    with pytest.raises(ValueError, match="size_view is for the tiny backbone"):
        tiny(backbone="qwen2.5-vl", size_view=True)
