"""A learned landing verifier: "what is under the vehicle?" read from the down view at a fixed ground scale.

FreqNav's remaining failures are stops over the wrong object (a same-colour object of another
category, or another colour's object of the named category) or over empty ground. Its own features
are conditioned on the instruction from the first layer on (FiLM), so they echo the named word
rather than check it (docs/experiments.md, sessions 27-31). This network reads no text at all: the
down view is resampled so one pixel is always GROUND_M_PER_PX of ground around the nadir, whatever
the altitude, and a small CNN that keeps the layout names the category (or "other" object, or
"none") and the colour of what lies under the vehicle. The named words are compared with its answer
only afterwards, so a wrong word cannot steer what it sees. Trained by `flightapp train-verifier`
on views rendered by the camera stub (flightapp/verifier_train.py).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import nn

from sim.camera import DOWN_CAMERA

GROUND_M_PER_PX = 0.25  # metric view resolution: a car is ~18 px long, a bus ~48
VIEW_PX = 128  # 32 m of ground about the nadir: FreqNav stops a median 5-6 m from an object's centre
# A named word is refused below this probability (bus and container stay ~0.5 each). 0.3, not 0.2: with
# the runner sending FreqNav to what the check confirmed, the wrong landings 0.2 let through (0.20-0.28)
# are refused at a cost of no right one (docs/experiments.md, session 35).
DEFAULT_THRESHOLD = 0.3
NONE = "none"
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

    @property
    def category_words(self) -> tuple[str, ...]:
        """The categories an instruction can name (OTHER and NONE are answers, not words)."""
        return self.categories[:-2]

    @property
    def colour_words(self) -> tuple[str, ...]:
        return self.colours[:-1]


def metric_view(images: torch.Tensor, altitude_m: torch.Tensor) -> torch.Tensor:
    """(B, 3, VIEW_PX, VIEW_PX) views, GROUND_M_PER_PX per pixel of ground about the nadir, from (B, 3, 224,
    224) float down views taken level at these altitudes (black beyond the camera's view)."""
    import torch.nn.functional as F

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
        x = (views / 255.0 - self.mean) / self.std
        f = self.stem(torch.cat([x, self.coords.expand(len(x), -1, -1, -1)], dim=1))
        # the top of a 3 m bus is nearer the camera than the ground is: the altitude sets how much bigger
        h = self.trunk(torch.cat([f.mean((2, 3)), f.amax((2, 3)), (altitude_m / 20.0).unsqueeze(1)], dim=1))
        return self.category_head(h), self.colour_head(h)


@dataclass(frozen=True)
class Verdict:
    """What the verifier says of one view, for the named words (probabilities)."""

    something: float  # 1 - P(none)
    category: float | None  # P(named category); None when the verifier does not know the word
    colour: float | None

    def matches(self, threshold: float) -> bool:
        """An object is there and neither known word is refused (below ``threshold``)."""
        return self.something > 0.5 and all(p is None or p >= threshold
                                            for p in (self.category, self.colour))


def mean_verdict(views: list[Verdict]) -> Verdict:
    """The average of several views' verdicts on the same words (a word judged in one is judged in all)."""
    def mean(ps: list[float | None]) -> float | None:
        return None if ps[0] is None else float(np.mean(ps))

    return Verdict(float(np.mean([v.something for v in views])), mean([v.category for v in views]),
                   mean([v.colour for v in views]))


def knows_words(config: VerifierConfig, colour: str, category: str) -> bool:
    """Whether the verifier learnt every word the instruction names ("" names none). Objects in a colour
    or of a kind it never saw it mostly calls OTHER, and "something" is weaker on them: a check on the
    known word alone lost 5 unseen-object landings of 144 and won 1 (docs/experiments.md, session 33)."""
    return ((not colour or colour in config.colour_words)
            and (not category or category in config.category_words))


def verdicts(model: Verifier, images: np.ndarray, altitude_m: np.ndarray, colour: str,
             category: str) -> list[Verdict]:
    """The verifier's answer for each view about one (colour, category) pair."""
    cfg = model.config
    with torch.inference_mode():
        cat_logits, col_logits = model(torch.from_numpy(np.ascontiguousarray(images)),
                                       torch.from_numpy(np.asarray(altitude_m, np.float32)))
    p_cat = cat_logits.softmax(-1).numpy()
    p_col = col_logits.softmax(-1).numpy()
    # a word not named ("") or never learnt is not judged (OTHER is any object outside its vocabulary;
    # the learned landing check does not ask at all about an instruction with an unlearnt word)
    ci = cfg.categories.index(category) if category in cfg.category_words else None
    ki = cfg.colours.index(colour) if colour in cfg.colour_words else None
    none = cfg.categories.index(NONE)
    return [Verdict(1.0 - float(p_cat[i, none]), None if ci is None else float(p_cat[i, ci]),
                    None if ki is None else float(p_col[i, ki])) for i in range(len(images))]


class VerifierError(ValueError):
    """A verifier checkpoint is missing or unreadable; the message is one line."""


def save_verifier(model: Verifier, out: Path, meta: dict[str, str]) -> None:
    """``out``/weights.safetensors and ``out``/config.json."""
    from safetensors.torch import save_file

    out.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().contiguous().cpu() for k, v in model.state_dict().items()},
              str(out / "weights.safetensors"), metadata=meta)
    (out / "config.json").write_text(json.dumps(asdict(model.config), indent=1) + "\n")


def load_verifier(path: str | Path) -> Verifier:
    """A verifier from a checkpoint directory (VerifierError with a one-line message if it cannot)."""
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    try:
        raw = json.loads((path / "config.json").read_text())
        cfg = VerifierConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in raw.items()})
        model = Verifier(cfg)
        model.load_state_dict(load_file(str(path / "weights.safetensors")))
    except (OSError, ValueError, TypeError, KeyError, RuntimeError, SafetensorError) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise VerifierError(f"verifier {path}: cannot load ({why})") from None
    model.eval()
    return model
