"""A learned landing verifier: "what is under the vehicle?" read from the down view at a fixed ground scale.

FreqNav's remaining failures are stops over the wrong object (a same-colour object of another
category, or another colour's object of the named category) or over empty ground. Its own features
are conditioned on the instruction from the first layer on (FiLM), so they echo the named word
rather than check it. This network reads no text at all: the
down view is resampled so one pixel is always GROUND_M_PER_PX of ground around the nadir, whatever
the altitude, and a small CNN that keeps the layout names the category (or "other" object, or
"none") and the colour of what lies under the vehicle. The named words are compared with its answer
only afterwards, so a wrong word cannot steer what it sees. Trained by `flightapp train-verifier`
on views rendered by the camera stub (flightapp/training/verifier_train.py).

A word it never learnt (the unseen-object split's orange, silver, boat, bicycle) it cannot name; an
optional attribute head, fitted afterwards on the frozen network, reads what such a word can still be
checked against: the rendered colour and the size in metres of the object under the vehicle. The
named word's look then comes from the general tables a pretrained model would know (the CSS colour
lexicon, flightapp/lexicon/colours.py, and the size lexicon, flightapp/lexicon/sizes.py), never
from the simulator's palette or size table.
"""

from __future__ import annotations

import json
from collections.abc import Collection
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from flightapp.common.camera_model import DOWN_CAMERA
from flightapp.lexicon.colours import LEXICON_RGB
from flightapp.lexicon.sizes import SIZES_M

GROUND_M_PER_PX = 0.25  # metric view resolution: a car is ~18 px long, a bus ~48
VIEW_PX = 128  # 32 m of ground about the nadir: FreqNav stops a median 5-6 m from an object's centre
ATTRIBUTES = ("red", "green", "blue", "log length", "log width", "log height")  # rgb in 0..1, sizes in m
# The attribute head's spread on held-out objects: ~20 RGB units on an orange object, 0.2-0.3 in log length
# (flightapp/training/verifier_train.py attribute_report). 0.2 in log size, not 0.3: a boat's views then pass
# 78 % (54) and a van's 45 % (18); 0.15-0.25 differ little (same report).
COLOUR_SIGMA_RGB = 30.0
SIZE_SIGMA_LOG = 0.2
NONE = "none"
SHOWS_OBJECT = 0.5  # a view, or a place's views averaged, shows an object when P(NONE) is below this
OTHER = "other"
SEEN_CATEGORIES = ("truck", "car", "van", "bus", "tent", "container")
SEEN_COLOURS = ("red", "blue", "white", "yellow", "green", "black")


@dataclass(frozen=True)
class VerifierConfig:
    """The classes a verifier names; its checkpoint's config.json."""

    categories: tuple[str, ...] = (*SEEN_CATEGORIES, OTHER, NONE)
    colours: tuple[str, ...] = (*SEEN_COLOURS, OTHER)
    channels: tuple[int, ...] = (32, 64, 96, 128)
    hidden: int = 256
    # (name, r, g, b) of the colours the attribute head was taught, as rendered; () = no attribute head.
    # An unlearnt colour word competes with these for the colour the head reads.
    taught_colours: tuple[tuple[str, int, int, int], ...] = ()

    @property
    def category_words(self) -> tuple[str, ...]:
        """The categories an instruction can name (OTHER and NONE are answers, not words)."""
        return self.categories[:-2]

    @property
    def colour_words(self) -> tuple[str, ...]:
        return self.colours[:-1]

    @property
    def has_attributes(self) -> bool:
        return bool(self.taught_colours)


def metric_view(images: torch.Tensor, altitude_m: torch.Tensor) -> torch.Tensor:
    """(B, 3, VIEW_PX, VIEW_PX) views, GROUND_M_PER_PX per pixel of ground about the nadir, from (B, 3, 224,
    224) float down views taken level at these altitudes (black beyond the camera's view)."""
    cam = DOWN_CAMERA
    # align_corners: -1 and +1 are the centres of the first and last pixels, so a ground offset of
    # x metres is (f x / alt) px from the principal point, ((f x / alt) / c) in grid units.
    half_m = GROUND_M_PER_PX * (VIEW_PX - 1) / 2
    s = cam.fx * half_m / (altitude_m.clamp(min=1.0) * cam.cx)
    theta = torch.zeros(len(images), 2, 3, dtype=images.dtype)
    theta[:, 0, 0] = s
    theta[:, 1, 1] = s
    grid = F.affine_grid(theta, [len(images), 3, VIEW_PX, VIEW_PX], align_corners=True)
    return F.grid_sample(images, grid, mode="bilinear", padding_mode="zeros", align_corners=True)


class Verifier(nn.Module):
    """Category and colour logits of what lies under the vehicle (text-free)."""

    def __init__(self, config: VerifierConfig) -> None:
        super().__init__()
        self.config = config
        layers: list[nn.Module] = []
        c_in = 5  # RGB and where each pixel is (x, y): "under the vehicle" is a place in the view
        for c in config.channels:
            layers += [nn.Conv2d(c_in, c, 3, stride=2, padding=1), nn.BatchNorm2d(c), nn.GELU()]
            c_in = c
        # two more 3 x 3 stages at 1/16 scale: a bus (~48 px) must fit in one feature's receptive field
        for _ in range(2):
            layers += [nn.Conv2d(c_in, c_in, 3, padding=1), nn.BatchNorm2d(c_in), nn.GELU()]
        self.stem = nn.Sequential(*layers)
        self.trunk = nn.Sequential(nn.Linear(2 * c_in + 1, config.hidden), nn.GELU())
        self.category_head = nn.Linear(config.hidden, len(config.categories))
        self.colour_head = nn.Linear(config.hidden, len(config.colours))
        self.attribute_head: AttributeHead | None = None
        if config.has_attributes:
            self.attribute_head = AttributeHead(config.hidden + 2 * c_in + 1, c_in)
        self.register_buffer("mean", torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1))
        self.register_buffer("std", torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1))
        ramp = torch.linspace(-1.0, 1.0, VIEW_PX)
        self.register_buffer("coords", torch.stack(torch.meshgrid(ramp, ramp, indexing="ij"))[None],
                             persistent=False)

    def forward(self, images: torch.Tensor, altitude_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """uint8 (B, 224, 224, 3) level down views and (B,) altitudes -> (category, colour) logits."""
        return self.forward_metric(metric_view(images.permute(0, 3, 1, 2).float(), altitude_m), altitude_m)

    def forward_metric(self, views: torch.Tensor, altitude_m: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """(B, 3, VIEW_PX, VIEW_PX) metric views (0..255) -> (category, colour) logits."""
        h = self.stem_and_features(views, altitude_m)[1][:, :self.config.hidden]
        return self.category_head(h), self.colour_head(h)

    def stem_and_features(self, views: torch.Tensor, altitude_m: torch.Tensor
                          ) -> tuple[torch.Tensor, torch.Tensor]:
        """The stem's (B, C, 8, 8) map and the (B, hidden + 2 C + 1) features: the trunk's, then the pooled
        stem and the altitude."""
        x = (views / 255.0 - self.mean) / self.std
        f = self.stem(torch.cat([x, self.coords.expand(len(x), -1, -1, -1)], dim=1))
        # the top of a 3 m bus is nearer the camera than the ground is: the altitude sets how much bigger
        pooled = torch.cat([f.mean((2, 3)), f.amax((2, 3)), (altitude_m / 20.0).unsqueeze(1)], dim=1)
        return f, torch.cat([self.trunk(pooled), pooled], dim=1)

    def read_metric(self, views: torch.Tensor, altitude_m: torch.Tensor, attributes: bool = True
                    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor | None]:
        """Category and colour logits, and the ATTRIBUTES (None without an attribute head or when not
        asked for), in one pass."""
        f, z = self.stem_and_features(views, altitude_m)
        h = z[:, :self.config.hidden]
        attrs = None if self.attribute_head is None or not attributes else self.attribute_head(f, z, views)
        return self.category_head(h), self.colour_head(h), attrs


class AttributeHead(nn.Module):
    """The ATTRIBUTES of what lies under the vehicle, fitted on a frozen Verifier's stem and features. The
    colour is the view's own pixels where a learnt attention puts the object, corrected: from the pooled
    features alone, taught to name colours rather than to measure them, a silver object reads as white or
    as grey. The attention is per pixel (0.25 m): no 2 m cell of a bicycle is the bicycle alone, and a
    correction unmixing such cells would read held-out orange with an rms error of 19 RGB units, against 9 per
    pixel (`flightapp train-verifier --attributes-for DIR` prints the held-out errors)."""

    PIXEL_CHANNELS = 8

    def __init__(self, n_features: int, channels: int) -> None:
        super().__init__()
        c = self.PIXEL_CHANNELS
        self.attend_features = nn.Conv2d(channels, 1, 1)
        self.attend_pixels = nn.Sequential(nn.Conv2d(3, c, 3, padding=1), nn.GELU(),
                                           nn.Conv2d(c, c, 3, padding=1), nn.GELU(), nn.Conv2d(c, 1, 1))
        self.mlp = nn.Sequential(nn.Linear(n_features + 3, 256), nn.GELU(), nn.Linear(256, len(ATTRIBUTES)))
        self.register_buffer("feature_mean", torch.zeros(n_features))
        self.register_buffer("feature_std", torch.ones(n_features))

    def forward(self, stem: torch.Tensor, features: torch.Tensor, views: torch.Tensor) -> torch.Tensor:
        """(B, C, 8, 8) stem map, (B, n_features) features, (B, 3, VIEW_PX, VIEW_PX) views -> (B, 6)."""
        rgb = (views / 255.0).contiguous(memory_format=torch.channels_last)  # 2-3x faster convolutions on CPU
        logits = F.interpolate(self.attend_features(stem), size=rgb.shape[-2:], mode="bilinear",
                               align_corners=False)
        w = (logits + self.attend_pixels(rgb)).flatten(1).softmax(-1)
        colour = (rgb.flatten(2) * w[:, None]).sum(-1)
        out = self.mlp(torch.cat([(features - self.feature_mean) / self.feature_std, colour], dim=1))
        return torch.cat([colour + out[:, :3], out[:, 3:]], dim=1)


@dataclass(frozen=True)
class Verdict:
    """What the verifier says of one view, or of several views' average read, for the named words
    (probabilities)."""

    something: float  # 1 - P(none)
    category: float | None  # P(named category); None when the verifier does not know the word
    colour: float | None

    def matches(self, threshold: float) -> bool:
        """An object is there and neither known word is refused (below ``threshold``)."""
        return self.something > 1.0 - SHOWS_OBJECT and all(p is None or p >= threshold
                                            for p in (self.category, self.colour))


@dataclass(frozen=True)
class Reading:
    """What the verifier reads in one view, before any word is judged: its class probabilities and, when the
    attribute head ran, the ATTRIBUTES."""

    category: np.ndarray  # (len(categories),) float64
    colour: np.ndarray  # (len(colours),) float64
    attributes: np.ndarray | None  # (len(ATTRIBUTES),) float64; None: the head did not run


def mean_reading(readings: list[Reading]) -> Reading:
    """The average of several views' reads of one place (the head ran for all of them or for none). Averaged
    before judging, a colour or size read off by a few views' noise still lands near the true one: judged
    view by view and then averaged, a silver boat reads 0.28 on average, below the bar, for 100 answers.

    Where the head ran (a word the classifier never learnt) the place is read from the views that show an
    object (the classifier's NONE below SHOWS_OBJECT) where any does: the head was taught on object views
    only, and what it reads of bare ground (a snowfield's colour, the size of nothing) would pass for the
    object's; and the views within a stop's radius that miss a small object (a bicycle is under the
    vehicle only within a metre or so) say nothing of it, so one view that shows a matching object speaks
    for the place. For learnt words every view is averaged, so most must show the named object: read from
    the object views alone, 5 seen and unseen-map flights of 288 would land on another object (read
    offline from those flights' views)."""
    if readings[0].attributes is not None:
        # NONE is the last category (VerifierConfig.category_words)
        readings = [r for r in readings if r.category[-1] < SHOWS_OBJECT] or readings
    attrs = None if readings[0].attributes is None else np.mean([r.attributes for r in readings], axis=0)
    return Reading(np.mean([r.category for r in readings], axis=0),
                   np.mean([r.colour for r in readings], axis=0), attrs)


def knows_words(config: VerifierConfig, colour: str, category: str) -> bool:
    """Whether the verifier learnt every word the instruction names ("" names none)."""
    return ((not colour or colour in config.colour_words)
            and (not category or category in config.category_words))


def judges_words(config: VerifierConfig, colour: str, category: str) -> bool:
    """Whether every named word is learnt or, with an attribute head, in the colour or size lexicon.
    Objects in a colour or of a kind the classifier never saw it mostly calls OTHER: a check on the known
    word alone loses 5 unseen-object landings of 144 and wins 1 (`flightapp eval --split unseen-object
    --episodes 144 --landing-check learned`)."""
    def judged(word: str, learnt: tuple[str, ...], lexicon: Collection[str]) -> bool:
        return not word or word in learnt or (config.has_attributes and word in lexicon)

    return (judged(colour, config.colour_words, LEXICON_RGB)
            and judged(category, config.category_words, SIZES_M))


def _last_candidate_share(read: np.ndarray, candidates: np.ndarray, sigma: float) -> float:
    """The softmax share of the last candidate by squared distance to ``read`` (a Gaussian per candidate)."""
    d2 = ((candidates - read) ** 2).sum(1)
    e = np.exp(-(d2 - d2.min()) / (2 * sigma ** 2))
    return float(e[-1] / e.sum())


def colour_probability(rgb: np.ndarray, named_rgb: np.ndarray, taught_rgb: np.ndarray) -> float:
    """How surely a read colour (0..255) is the named one rather than any taught colour: a softmax over
    squared RGB distances (COLOUR_SIGMA_RGB)."""
    return _last_candidate_share(rgb, np.vstack([taught_rgb, named_rgb]), COLOUR_SIGMA_RGB)


def size_probability(log_size: np.ndarray, named_size_m: tuple[float, float, float],
                     taught_sizes_m: np.ndarray) -> float:
    """How surely a read footprint (log length, log width) is the named kind's rather than a taught kind's
    (sizes in m, all from the lexicon): a softmax over squared log-size distances (SIZE_SIGMA_LOG). Alone,
    a Gaussian about the lexicon's boat (6.0 x 2.3 m) accepts 96 % of views of a van (5.3 x 2.0) and 90 %
    of a car's; the height is left out: the head reads it poorly, and a lexicon's heights are loosest."""
    ref = np.log(np.vstack([np.asarray(taught_sizes_m, float).reshape(-1, 3), named_size_m])[:, :2])
    return _last_candidate_share(log_size[:2], ref, SIZE_SIGMA_LOG)


@lru_cache(maxsize=8)
def _taught_looks(config: VerifierConfig) -> tuple[np.ndarray, np.ndarray]:
    """The taught colours' RGB and the taught kinds' lexicon sizes: what an unlearnt word competes with."""
    rgb = np.array([rgb for _, *rgb in config.taught_colours], np.float64).reshape(-1, 3)
    sizes = np.array([SIZES_M[w] for w in config.category_words if w in SIZES_M]).reshape(-1, 3)
    return rgb, sizes


def judge(config: VerifierConfig, reading: Reading, colour: str, category: str) -> Verdict:
    """The verdict of one reading (a view's, or several views' ``mean_reading``) on the named words."""
    p_cat, a = reading.category, reading.attributes
    learnt_colour = colour in config.colour_words
    cat: float | None = None
    if category in config.category_words:
        cat = float(p_cat[config.categories.index(category)])
        if colour and not learnt_colour:
            # an object in an unlearnt colour reads OTHER (that class spans every untaught look), so its
            # kind is read among the taught kinds
            cat /= float(p_cat[:len(config.category_words)].sum())
    elif a is not None and category in SIZES_M:
        cat = size_probability(a[3:], SIZES_M[category], _taught_looks(config)[1])
    col: float | None = None
    if learnt_colour:
        col = float(reading.colour[config.colours.index(colour)])
    elif a is not None and colour in LEXICON_RGB:
        named = 255.0 * np.asarray(LEXICON_RGB[colour])
        col = colour_probability(255.0 * a[:3], named, _taught_looks(config)[0])
    return Verdict(1.0 - float(p_cat[config.categories.index(NONE)]), cat, col)


def read_views(model: Verifier, images: np.ndarray, altitude_m: np.ndarray, colour: str,
               category: str) -> list[Reading]:
    """The verifier's reading of each uint8 (B, 224, 224, 3) level down view; the attribute head runs only
    when a named word is not one the classifier learnt."""
    alt = torch.from_numpy(np.asarray(altitude_m, np.float32))
    with torch.inference_mode():
        views = metric_view(torch.from_numpy(np.ascontiguousarray(images)).permute(0, 3, 1, 2).float(), alt)
        cat_logits, col_logits, attrs = model.read_metric(
            views, alt, attributes=not knows_words(model.config, colour, category))
    p_cat = cat_logits.softmax(-1).double().numpy()
    p_col = col_logits.softmax(-1).double().numpy()
    a = None if attrs is None else attrs.double().numpy()
    return [Reading(p_cat[i], p_col[i], None if a is None else a[i]) for i in range(len(images))]


def verdicts(model: Verifier, images: np.ndarray, altitude_m: np.ndarray, colour: str,
             category: str) -> list[Verdict]:
    """The verifier's answer for each view about one (colour, category) pair."""
    readings = read_views(model, images, altitude_m, colour, category)
    return [judge(model.config, r, colour, category) for r in readings]


class VerifierError(ValueError):
    """A verifier checkpoint is missing or unreadable; the message is one line."""


def save_verifier(model: Verifier, out: Path, meta: dict[str, str]) -> None:
    """``out``/weights.safetensors and ``out``/config.json."""
    from safetensors.torch import save_file  # deferred: [policy] extra, needed only to write or read

    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()},
              str(out / "weights.safetensors"), metadata=meta)
    (out / "config.json").write_text(json.dumps(asdict(model.config), indent=1) + "\n")


def load_verifier(path: str | Path) -> Verifier:
    """A verifier from a checkpoint directory (VerifierError with a one-line message if it cannot)."""
    from safetensors import SafetensorError  # deferred: [policy] extra, needed only to write or read
    from safetensors.torch import load_file

    path = Path(path)
    try:
        raw = json.loads((path / "config.json").read_text())
        cfg = VerifierConfig(**{k: tuple(tuple(x) if isinstance(x, list) else x for x in v)
                                if isinstance(v, list) else v for k, v in raw.items()})
        model = Verifier(cfg)
        model.load_state_dict(load_file(str(path / "weights.safetensors")))
    except (OSError, ValueError, TypeError, KeyError, RuntimeError, SafetensorError) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise VerifierError(f"verifier {path}: cannot load ({why})") from None
    model.eval()
    return model
