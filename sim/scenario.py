"""Scenarios: a world recipe, a start pose, an instruction, and their JSON / TOML files.

A scenario file is a flat table whose keys are the Scenario fields; `start`, `home` and
`rough_target` are sub-tables, `extra_distractors` a list of [category, colour] pairs, `faults` a
list of fault tables (sim/faults.py; an empty table `{}` also means none).
Angles in files are degrees (bearing and yaw clockwise from north). Omitted optional keys
take their defaults; unknown keys are rejected (they are usually typos).
"""

from __future__ import annotations

import json
import math
import re
import tomllib
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from sim.faults import Fault, FaultError, parse_faults
from sim.world import (
    ALL_CATEGORY_SIZES,
    ALL_COLOURS,
    BROAD_CATEGORY_SIZES,
    CATEGORIES,
    COLOUR_NAMES,
    GROUND_STYLES,
    TARGET_MAX_DISTANCE_M,
    TARGET_MIN_DISTANCE_M,
    WIDE_CATEGORY_SIZES,
    WIDE_COLOURS,
    World,
    generate_world,
)

SCENARIO_DIR = Path(__file__).resolve().parent / "scenarios"
DEFAULT_SCENARIO_PATH = SCENARIO_DIR / "red_truck.json"

PX4_HOME = (47.397742, 8.545594, 488.0)  # PX4 SITL default home (lat, lon, alt AMSL)

_SEEN_CATEGORIES = ("truck", "car", "van", "bus", "tent", "container")
_SEEN_COLOURS = ("red", "blue", "white", "yellow", "green", "black")
SPLITS: dict[str, dict[str, tuple[str, ...]]] = {
    "seen": {
        "styles": ("urban", "snowy", "meadow"),
        "categories": _SEEN_CATEGORIES,
        "colours": _SEEN_COLOURS,
    },
    "unseen-object": {
        "styles": ("urban", "snowy", "meadow"),
        "categories": CATEGORIES,
        "colours": COLOUR_NAMES,
    },
    "unseen-map": {
        "styles": ("desert", "forest"),
        "categories": _SEEN_CATEGORIES,
        "colours": _SEEN_COLOURS,
    },
    # Training only: the seen words and many more (sim/world.py WIDE_*), still none held out.
    "wide": {
        "styles": ("urban", "snowy", "meadow"),
        "categories": (*_SEEN_CATEGORIES, *WIDE_CATEGORY_SIZES),
        "colours": (*_SEEN_COLOURS, *WIDE_COLOURS),
    },
    # Training only: wide and ~60 more categories (sim/world.py BROAD_CATEGORY_SIZES). A split of its
    # own, not an extension of wide: the worlds of shards already collected are rebuilt from the seed.
    "broad": {
        "styles": ("urban", "snowy", "meadow"),
        "categories": (*_SEEN_CATEGORIES, *WIDE_CATEGORY_SIZES, *BROAD_CATEGORY_SIZES),
        "colours": (*_SEEN_COLOURS, *WIDE_COLOURS),
    },
}
HELD_OUT_CATEGORIES = ("boat", "bicycle")
HELD_OUT_COLOURS = ("orange", "silver")
# Seed ranges: unseen-map worlds never share a seed with the training worlds.
SEEN_SEED_RANGE = (0, 1_000_000)
UNSEEN_MAP_SEED_RANGE = (1_000_000, 2_000_000)


class ScenarioError(ValueError):
    """A scenario file or value is invalid; the message is one line saying what and where."""


@dataclass(frozen=True)
class StartPose:
    north_m: float = 0.0
    east_m: float = 0.0
    yaw_deg: float = 0.0

    @property
    def yaw_rad(self) -> float:
        return math.radians(self.yaw_deg)


@dataclass(frozen=True)
class Home:
    lat_deg: float = PX4_HOME[0]
    lon_deg: float = PX4_HOME[1]
    alt_m: float = PX4_HOME[2]


@dataclass(frozen=True)
class RoughTarget:
    """A direction prior: the target is somewhere within radius_m of (north_m, east_m)."""

    north_m: float
    east_m: float
    radius_m: float


@dataclass
class Scenario:
    """Everything needed to run one episode. The target is placed at target_distance_m along
    target_bearing_deg from the start, or at (target_north_m, target_east_m) when both are set;
    unset values are drawn from the world seed. split names a SPLITS entry ("seen", ...) whose
    vocabulary the automatic distractors are drawn from; any other value ("custom") allows all."""

    name: str
    seed: int
    ground_style: str
    target_category: str
    target_colour: str
    instruction: str
    target_distance_m: float | None = None
    target_bearing_deg: float | None = None
    target_north_m: float | None = None
    target_east_m: float | None = None
    target_present: bool = True
    start: StartPose = field(default_factory=StartPose)
    home: Home = field(default_factory=Home)
    rough_target: RoughTarget | None = None
    extra_distractors: tuple[tuple[str, str], ...] = ()
    faults: tuple[Fault, ...] = ()  # scheduled in the sim; a list of tables is parsed on construction
    max_steps: int = 300
    split: str = "custom"

    def __post_init__(self) -> None:
        _validate(self)

    def world(self) -> World:
        """The World this scenario describes (deterministic; cached)."""
        pos = None
        if self.target_north_m is not None and self.target_east_m is not None:
            pos = (float(self.target_north_m), float(self.target_east_m))
        bearing = None if self.target_bearing_deg is None else math.radians(self.target_bearing_deg)
        return _cached_world(
            self.seed,
            self.ground_style,
            self.target_category,
            self.target_colour,
            self.target_distance_m,
            bearing,
            pos,
            self.target_present,
            (self.start.north_m, self.start.east_m),
            tuple(self.extra_distractors),
            self.split,
        )

    @property
    def target_ne(self) -> tuple[float, float]:
        """Where the target is (or would be, when absent), north/east metres."""
        w = self.world()
        return w.target_north, w.target_east

    def to_dict(self) -> dict[str, Any]:
        """Plain dict in file form (None values omitted, so TOML can hold it)."""
        out: dict[str, Any] = {}
        for f in fields(self):
            value = getattr(self, f.name)
            if value is None:
                continue
            if f.name in ("start", "home", "rough_target"):
                value = {g.name: getattr(value, g.name) for g in fields(value)}
            elif f.name == "extra_distractors":
                value = [list(pair) for pair in value]
            elif f.name == "faults":
                value = [fault.to_dict() for fault in value]
            out[f.name] = value
        return out


_world_cache: dict[tuple, World] = {}


def _cached_world(*key: Any) -> World:
    # Worlds are frozen, so sharing one instance between callers is safe.
    world = _world_cache.get(key)
    if world is None:
        (seed, style, cat, col, dist, bearing, pos, present, start, extra, split) = key
        # Training-split worlds never show held-out attributes, not even on distractors.
        vocab = SPLITS.get(split, {"categories": CATEGORIES, "colours": COLOUR_NAMES})
        world = generate_world(
            seed,
            style,
            cat,
            col,
            dist,
            bearing,
            target_position=pos,
            target_present=present,
            start=start,
            extra_distractors=extra,
            distractor_categories=vocab["categories"],
            distractor_colours=vocab["colours"],
        )
        if len(_world_cache) > 64:
            _world_cache.clear()
        _world_cache[key] = world
    return world


# ---------------------------------------------------------------------------------------------
# Validation and file I/O

_REQUIRED = ("name", "seed", "ground_style", "target_category", "target_colour", "instruction")


_RANGE = f"[{TARGET_MIN_DISTANCE_M:.0f}, {TARGET_MAX_DISTANCE_M:.0f}] m"


def _is_int(v: Any) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _validate(s: Scenario) -> None:
    def need(cond: bool, msg: str) -> None:
        if not cond:
            raise ScenarioError(msg)

    need(isinstance(s.name, str) and s.name != "", "name must be a non-empty string")
    need(_is_int(s.seed) and s.seed >= 0, "seed must be an integer >= 0")
    need(
        isinstance(s.instruction, str) and s.instruction.strip() != "",
        "instruction must be a non-empty string",
    )
    need(
        s.ground_style in GROUND_STYLES,
        f"unknown ground_style {s.ground_style!r}; expected one of {', '.join(GROUND_STYLES)}",
    )
    need(
        s.target_category in ALL_CATEGORY_SIZES,
        f"unknown target_category {s.target_category!r}; expected one of {', '.join(ALL_CATEGORY_SIZES)}",
    )
    need(
        s.target_colour in ALL_COLOURS,
        f"unknown target_colour {s.target_colour!r}; expected one of {', '.join(ALL_COLOURS)}",
    )
    need(isinstance(s.start, StartPose), "start must be a table")
    for name in ("target_distance_m", "target_bearing_deg", "target_north_m", "target_east_m"):
        v = getattr(s, name)
        need(v is None or _is_number(v), f"{name} must be a number, got {v!r}")
    if s.target_distance_m is not None:
        need(
            TARGET_MIN_DISTANCE_M <= s.target_distance_m <= TARGET_MAX_DISTANCE_M,
            f"target_distance_m {s.target_distance_m} is outside {_RANGE}",
        )
    need(
        (s.target_north_m is None) == (s.target_east_m is None),
        "target_north_m and target_east_m must be given together",
    )
    if s.target_north_m is not None and s.target_east_m is not None :
        d = math.hypot(s.target_north_m - s.start.north_m, s.target_east_m - s.start.east_m)
        need(
            TARGET_MIN_DISTANCE_M <= d <= TARGET_MAX_DISTANCE_M,
            f"target position is {d:.1f} m from the start, outside {_RANGE}",
        )
    present = s.target_present
    need(isinstance(present, bool), f"target_present must be true or false, got {present!r}")
    need(_is_int(s.max_steps) and s.max_steps > 0, "max_steps must be an integer > 0")
    try:
        # Normalised here so Scenario(faults=[{...}]) and a loaded file give the same typed tuple.
        s.faults = parse_faults(s.faults)
    except FaultError as exc:
        raise ScenarioError(str(exc)) from None
    need(isinstance(s.split, str), "split must be a string")
    for pair in s.extra_distractors:
        need(
            isinstance(pair, (tuple, list))
            and len(pair) == 2
            and pair[0] in ALL_CATEGORY_SIZES
            and pair[1] in ALL_COLOURS,
            f"extra_distractors entry {pair!r} must be [category, colour] with known names",
        )
        is_target = tuple(pair) == (s.target_category, s.target_colour)
        need(not is_target, f"extra distractor {pair!r} is the target itself")
    need(isinstance(s.home, Home), "home must be a table")
    need(s.rough_target is None or isinstance(s.rough_target, RoughTarget), "rough_target must be a table")
    if s.rough_target is not None:
        need(s.rough_target.radius_m > 0, "rough_target.radius_m must be > 0")


def _sub(cls: type, value: Any, key: str) -> Any:
    if not isinstance(value, dict):
        raise ScenarioError(f"{key} must be a table, got {type(value).__name__}")
    names = {f.name for f in fields(cls)}
    unknown = sorted(set(value) - names)
    if unknown:
        raise ScenarioError(f"unknown key {key}.{unknown[0]}; expected {', '.join(sorted(names))}")
    for k, v in value.items():
        if not _is_number(v):
            raise ScenarioError(f"{key}.{k} must be a number, got {v!r}")
    try:
        return cls(**{k: float(v) for k, v in value.items()})
    except TypeError as exc:
        raise ScenarioError(f"{key}: missing field ({exc})") from None


def scenario_from_dict(data: Any) -> Scenario:
    """Build and validate a Scenario from its file form; raises ScenarioError."""
    if not isinstance(data, dict):
        raise ScenarioError(f"a scenario must be a table, got {type(data).__name__}")
    names = {f.name for f in fields(Scenario)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ScenarioError(f"unknown key {unknown[0]!r}")
    missing = [k for k in _REQUIRED if k not in data]
    if missing:
        raise ScenarioError(f"missing required field {missing[0]!r}")
    kw = dict(data)
    for key, cls in (("start", StartPose), ("home", Home), ("rough_target", RoughTarget)):
        if key in kw:
            kw[key] = _sub(cls, kw[key], key)
    if "extra_distractors" in kw:
        pairs = kw["extra_distractors"]
        if not isinstance(pairs, list) or not all(isinstance(p, list) and len(p) == 2 for p in pairs):
            raise ScenarioError("extra_distractors must be a list of [category, colour] pairs")
        kw["extra_distractors"] = tuple((str(a), str(b)) for a, b in pairs)
    for key in ("target_distance_m", "target_bearing_deg", "target_north_m", "target_east_m"):
        if key in kw and _is_number(kw[key]):
            kw[key] = float(kw[key])
    return Scenario(**kw)


def load_scenario(path: str | Path) -> Scenario:
    """Read a .json or .toml scenario file; raises ScenarioError on any problem."""
    p = Path(path)
    if p.suffix.lower() not in (".json", ".toml"):
        raise ScenarioError(f"{p}: unsupported scenario file type {p.suffix!r} (use .json or .toml)")
    try:
        raw = p.read_bytes()
    except FileNotFoundError:
        raise ScenarioError(f"{p}: scenario file not found") from None
    except OSError as exc:
        raise ScenarioError(f"{p}: cannot read scenario file ({exc.strerror})") from None
    try:
        if p.suffix.lower() == ".json":
            data = json.loads(raw.decode("utf-8"))
        else:
            data = tomllib.loads(raw.decode("utf-8"))
    except UnicodeDecodeError:
        raise ScenarioError(f"{p}: not UTF-8 text") from None
    except json.JSONDecodeError as exc:
        raise ScenarioError(f"{p}: bad JSON at line {exc.lineno} column {exc.colno}: {exc.msg}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{p}: bad TOML: {str(exc).splitlines()[0]}") from None
    try:
        return scenario_from_dict(data)
    except ScenarioError as exc:
        raise ScenarioError(f"{p}: {exc}") from None
    except ValueError as exc:  # e.g. world generation refusing a value
        raise ScenarioError(f"{p}: {exc}") from None


def save_scenario(scenario: Scenario, path: str | Path) -> None:
    """Write a scenario as .json or .toml (by suffix)."""
    p = Path(path)
    data = scenario.to_dict()
    if p.suffix.lower() == ".json":
        p.write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
    elif p.suffix.lower() == ".toml":
        p.write_bytes(tomli_w.dumps(data).encode("utf-8"))
    else:
        raise ScenarioError(f"{p}: unsupported scenario file type {p.suffix!r} (use .json or .toml)")


def default_scenario() -> Scenario:
    """The shipped default: a red truck about 150 m from the start in an urban world."""
    return load_scenario(DEFAULT_SCENARIO_PATH)


# ---------------------------------------------------------------------------------------------
# Instructions

_TEMPLATES = (
    "land on the {colour} {category}",
    "find the {colour} {category} and land on it",
    "please land on top of the {colour} {category}",
    "search for the {colour} {category}, then land on it",
    "there is a {colour} {category} nearby; land on it",
    "go to the {colour} {category} and touch down on it",
)
_DIRECTION_TEMPLATES = (
    "the {colour} {category} is somewhere {direction}, land on it",
    "fly {direction} and land on the {colour} {category}",
    "look {direction} of here for the {colour} {category} and land on it",
)
_DIRECTIONS = ("north", "north-east", "east", "south-east", "south", "south-west", "west", "north-west")
_SYNONYMS = {"lorry": "truck", "bike": "bicycle", "automobile": "car", "minibus": "van"}


def direction_word(bearing_rad: float) -> str:
    """Eight-way compass word for a bearing (clockwise from north)."""
    k = int(round(math.degrees(bearing_rad) / 45.0)) % 8
    return _DIRECTIONS[k]


def parse_target(instruction: str) -> tuple[str | None, str | None]:
    """(colour, category) named in an instruction, first mention of each; None where absent."""
    words = re.findall(r"[a-z]+", instruction.lower())
    colour = next((w for w in words if w in COLOUR_NAMES), None)
    category = None
    for w in words:
        w = _SYNONYMS.get(w, w)
        if w in CATEGORIES:
            category = w
            break
        if w.endswith("s") and w[:-1] in CATEGORIES:  # plurals ("trucks")
            category = w[:-1]
            break
    return colour, category


def make_instruction(
    colour: str, category: str, rng: np.random.Generator, direction: str | None = None
) -> str:
    """A templated instruction naming the colour and category (and a direction if given)."""
    if direction is not None:
        t = _DIRECTION_TEMPLATES[int(rng.integers(len(_DIRECTION_TEMPLATES)))]
    else:
        t = _TEMPLATES[int(rng.integers(len(_TEMPLATES)))]
    return t.format(colour=colour, category=category, direction=direction)


def absent_target_instruction(instruction: str, world: World, split: str, rng: np.random.Generator) -> str | None:
    """The instruction with its target swapped for a colour-category pair that exists nowhere in the
    world (same category, other colour; or same colour, other category: the hard cases), or None
    when no such swap is possible. Training negatives: whatever is in view, the named object is not."""
    colour, category = parse_target(instruction)
    if colour is None or category is None:
        return None
    present = {(o.colour, o.category) for o in world.objects}
    spec = SPLITS[split]
    swaps = [(c, category) for c in spec["colours"] if c != colour] + \
            [(colour, k) for k in spec["categories"] if k != category]
    swaps = [s for s in swaps if s not in present]
    if not swaps:
        return None
    c, k = swaps[int(rng.integers(len(swaps)))]
    return retarget_instruction(instruction, c, k)


def retarget_instruction(instruction: str, colour: str, category: str) -> str | None:
    """The instruction with its colour and category words replaced by these (same template), or None
    when its own words are not the canonical ones the replacement needs (synonyms, plurals)."""
    old_colour, old_category = parse_target(instruction)
    if old_colour is None or old_category is None:
        return None
    out = re.sub(rf"\b{old_colour}\b", colour, instruction, count=1)
    out = re.sub(rf"\b{old_category}\b", category, out, count=1)
    return out if parse_target(out) == (colour, category) else None


def random_scenario(rng_or_seed: np.random.Generator | int, split: str = "seen") -> Scenario:
    """A random scenario of a TravelUAV-like split: "seen", "unseen-object" or "unseen-map".

    unseen-object targets use at least one held-out attribute (boat/bicycle, orange/silver);
    unseen-map worlds use held-out ground styles and a disjoint seed range.
    """
    if split not in SPLITS:
        raise ScenarioError(f"unknown split {split!r}; expected one of {', '.join(SPLITS)}")
    rng = rng_or_seed if isinstance(rng_or_seed, np.random.Generator) else np.random.default_rng(rng_or_seed)
    spec = SPLITS[split]
    lo, hi = UNSEEN_MAP_SEED_RANGE if split == "unseen-map" else SEEN_SEED_RANGE
    seed = int(rng.integers(lo, hi))
    style = str(rng.choice(spec["styles"]))
    if split == "unseen-object":
        # At least one held-out attribute; the other from anywhere.
        mode = int(rng.integers(3))
        if mode == 0:
            category, colour = str(rng.choice(HELD_OUT_CATEGORIES)), str(rng.choice(COLOUR_NAMES))
        elif mode == 1:
            category, colour = str(rng.choice(CATEGORIES)), str(rng.choice(HELD_OUT_COLOURS))
        else:
            category, colour = str(rng.choice(HELD_OUT_CATEGORIES)), str(rng.choice(HELD_OUT_COLOURS))
    else:
        category, colour = str(rng.choice(spec["categories"])), str(rng.choice(spec["colours"]))
    distance = float(rng.uniform(TARGET_MIN_DISTANCE_M, TARGET_MAX_DISTANCE_M))
    bearing_deg = float(rng.uniform(-180.0, 180.0))
    yaw_deg = float(rng.uniform(-180.0, 180.0))

    rough = None
    direction = None
    hint = float(rng.uniform())
    if hint < 0.3:
        direction = direction_word(math.radians(bearing_deg))
    elif hint < 0.6:
        # A rough area around the target, offset so the target is not at its centre.
        radius = 0.3 * distance + 30.0
        off_r = float(rng.uniform(0.0, 0.5 * radius))
        off_a = float(rng.uniform(-math.pi, math.pi))
        b = math.radians(bearing_deg)
        rough = RoughTarget(
            north_m=distance * math.cos(b) + off_r * math.cos(off_a),
            east_m=distance * math.sin(b) + off_r * math.sin(off_a),
            radius_m=radius,
        )
    instruction = make_instruction(colour, category, rng, direction)
    return Scenario(
        name=f"{split}-{seed}-{colour}-{category}",
        seed=seed,
        ground_style=style,
        target_category=category,
        target_colour=colour,
        instruction=instruction,
        target_distance_m=distance,
        target_bearing_deg=bearing_deg,
        start=StartPose(0.0, 0.0, yaw_deg),
        rough_target=rough,
        split=split,
    )
