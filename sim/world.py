"""Procedural, seeded worlds: one language-described target, look-alike distractors and clutter.

Everything lives in a local North-East frame in metres relative to home (the start, at 0, 0);
yaw is in radians clockwise from north (NED convention). The ground is the flat plane z = 0.
A world is a pure function of its arguments: the same seed gives the same world.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Sequence
from dataclasses import dataclass

import numpy as np

GROUND_STYLES: tuple[str, ...] = ("urban", "snowy", "meadow", "desert", "forest")

# Realistic footprint and height (length, width, height) in metres.
CATEGORY_SIZES: dict[str, tuple[float, float, float]] = {
    "truck": (8.5, 2.5, 3.4),
    "car": (4.5, 1.8, 1.5),
    "van": (5.3, 2.0, 2.3),
    "bus": (12.0, 2.55, 3.1),
    "tent": (4.0, 3.5, 2.2),
    "container": (12.2, 2.44, 2.59),
    "boat": (7.0, 2.5, 1.6),
    "bicycle": (1.8, 0.6, 1.1),
}
CATEGORIES: tuple[str, ...] = tuple(CATEGORY_SIZES)

# RGB, as the camera renders them (top faces show exactly this colour).
COLOURS: dict[str, tuple[int, int, int]] = {
    "red": (200, 30, 35),
    "blue": (30, 70, 200),
    "white": (240, 240, 240),
    "yellow": (240, 200, 30),
    "green": (40, 140, 50),
    "black": (25, 25, 28),
    "orange": (245, 125, 25),
    "silver": (170, 175, 182),
}
COLOUR_NAMES: tuple[str, ...] = tuple(COLOURS)

# The "wide" training split's extra words (sim/scenario.py). The seen split's six colour and six
# category words are six look-ups each to a from-scratch grounding; many words let it learn a mapping from the text
# encoder's embedding to appearance, the kind that can carry over to a word it never saw. They keep
# the held-out words (orange, silver, boat, bicycle) honest: no word names, contains or is a synonym
# of one (no two-wheelers, no watercraft, no metallics), no colour is within 60 RGB of a held-out
# colour and no footprint within 15 % of a held-out one in both length and width (tests/test_world.py).
WIDE_COLOURS: dict[str, tuple[int, int, int]] = {
    "purple": (120, 40, 150),
    "pink": (245, 120, 180),
    "magenta": (200, 30, 150),
    "brown": (115, 70, 35),
    "beige": (220, 200, 160),
    "maroon": (110, 20, 30),
    "navy": (20, 30, 90),
    "teal": (20, 130, 130),
    "cyan": (40, 200, 220),
    "lime": (160, 220, 40),
    "olive": (120, 130, 20),
    "grey": (120, 120, 125),
    "khaki": (190, 180, 120),
    "indigo": (70, 40, 140),
    "violet": (170, 90, 220),
    "crimson": (165, 15, 60),
}
WIDE_CATEGORY_SIZES: dict[str, tuple[float, float, float]] = {
    "tractor": (4.0, 2.3, 2.9),
    "pickup": (5.6, 2.0, 1.9),
    "forklift": (2.9, 1.2, 2.2),
    "crate": (1.4, 1.2, 1.2),
    "shed": (3.2, 2.6, 2.5),
    "excavator": (9.5, 3.2, 3.2),
    "tank": (7.6, 3.6, 2.4),
    "limousine": (6.8, 1.9, 1.5),
    "kiosk": (2.4, 2.0, 2.6),
    "pallet": (1.2, 1.0, 0.4),
    "cart": (2.2, 1.2, 1.0),
    "trailer": (10.0, 2.5, 3.5),
    "sofa": (2.1, 0.9, 0.8),
    "barrel": (0.9, 0.9, 1.2),
    "generator": (2.5, 1.1, 1.4),
    "jeep": (4.2, 1.9, 1.9),
    "bulldozer": (6.0, 3.8, 3.4),
}
# The "broad" training split's further categories. Categories differ only in size here, so a held-out
# category word must be mapped to a size by way of the text embedding; a ridge fit from MiniLM
# embeddings to footprints over the seen + wide words does worse than the mean, leave-one-out, and
# with these ~equals it, but then puts "boat" at 6.8 x 2.6 m (true 7.0 x 2.5; bicycle still 4.1 x
# 1.6 against 1.8 x 0.6). Same rules as the wide words; single
# words only, none a synonym of a seen word, nothing narrower than 0.5 m or taller than 4 m.
BROAD_CATEGORY_SIZES: dict[str, tuple[float, float, float]] = {
    "sedan": (4.8, 1.8, 1.45), "taxi": (4.7, 1.8, 1.5), "hatchback": (4.0, 1.75, 1.5),
    "coupe": (4.4, 1.8, 1.3), "wagon": (4.8, 1.8, 1.5), "suv": (4.9, 2.0, 1.8),
    "convertible": (4.6, 1.85, 1.35), "roadster": (4.0, 1.75, 1.25), "racecar": (5.0, 1.9, 1.0),
    "hearse": (5.8, 2.0, 1.7), "humvee": (4.6, 2.2, 1.8), "semi": (14.0, 2.6, 4.0),
    "tanker": (13.0, 2.6, 3.5), "flatbed": (9.5, 2.5, 1.6), "horsebox": (5.0, 2.2, 2.6),
    "crane": (14.0, 2.8, 3.9), "loader": (7.0, 2.9, 3.3), "roller": (4.5, 2.0, 3.0),
    "harvester": (8.5, 3.8, 3.8), "plough": (3.0, 2.6, 1.2), "grader": (8.5, 2.6, 3.3),
    "digger": (8.0, 3.0, 3.1), "snowplow": (9.0, 2.6, 3.3), "snowcat": (6.0, 3.5, 2.8),
    "mower": (1.8, 1.2, 1.1), "buggy": (3.0, 1.6, 1.4), "carriage": (4.0, 1.8, 2.3),
    "sled": (1.5, 0.7, 0.4), "wheelbarrow": (1.4, 0.6, 0.7), "trolley": (1.0, 0.6, 1.0),
    "helicopter": (12.0, 2.5, 3.8), "glider": (7.0, 1.0, 1.3), "airplane": (11.0, 2.5, 3.0),
    "rocket": (3.0, 0.6, 0.6), "cannon": (4.0, 1.5, 1.5), "dumpster": (3.5, 1.8, 1.5),
    "compressor": (3.5, 1.7, 1.6), "transformer": (2.0, 1.5, 2.0), "piano": (1.5, 0.6, 1.3),
    "table": (2.0, 1.0, 0.75), "bench": (1.8, 0.5, 0.8), "bed": (2.1, 1.6, 0.6),
    "mattress": (2.0, 1.5, 0.3), "fridge": (0.9, 0.8, 1.8), "cabinet": (1.2, 0.5, 1.5),
    "desk": (1.5, 0.75, 0.75), "box": (1.0, 0.8, 0.8), "sandbag": (0.9, 0.5, 0.3),
    "tarp": (4.0, 3.0, 0.1), "trampoline": (4.3, 4.3, 1.0), "pool": (10.0, 5.0, 0.5),
    "hut": (4.0, 3.5, 2.8), "cabin": (8.0, 6.0, 4.0), "garage": (6.0, 3.5, 2.8),
    "greenhouse": (10.0, 4.0, 3.0), "gazebo": (3.5, 3.5, 2.8), "booth": (1.6, 1.2, 2.3),
    "portacabin": (6.0, 3.0, 2.7), "haystack": (5.0, 4.0, 3.0), "woodpile": (3.0, 1.2, 1.5),
    "fountain": (5.0, 5.0, 2.0), "marquee": (12.0, 6.0, 3.5), "awning": (4.0, 2.0, 2.5),
    "stall": (3.0, 2.0, 2.4),
}
# What a world can hold and the camera render; the benchmark splits use only the first tables.
ALL_COLOURS: dict[str, tuple[int, int, int]] = COLOURS | WIDE_COLOURS
ALL_CATEGORY_SIZES: dict[str, tuple[float, float, float]] = CATEGORY_SIZES | WIDE_CATEGORY_SIZES | BROAD_CATEGORY_SIZES

TARGET_MIN_DISTANCE_M = 50.0
TARGET_MAX_DISTANCE_M = 400.0
WORLD_EXTENT_M = 640.0  # half side of the square the ground texture covers
CLUTTER_RADIUS_M = 600.0  # clutter is scattered within this radius of the start
OBJECT_RADIUS_M = 500.0  # distractors are scattered within this radius of the start
START_CLEAR_M = 20.0  # nothing is placed this close to the start, so take-off is clear
TARGET_CLEAR_M = 8.0  # clutter keeps at least this far from the target's footprint
MAX_CLUTTER_HEIGHT_M = 18.0  # below the expert's cruise altitude, so straight flight is safe

# Per style: (buildings min, max), (trees min, max), road count (min, max).
_CLUTTER_COUNTS: dict[str, tuple[tuple[int, int], tuple[int, int], tuple[int, int]]] = {
    "urban": ((50, 70), (25, 40), (6, 8)),
    "snowy": ((12, 24), (40, 60), (1, 2)),
    "meadow": ((5, 10), (40, 70), (1, 2)),
    "desert": ((5, 12), (5, 12), (1, 1)),
    "forest": ((2, 6), (110, 150), (1, 1)),
}
_TREE_GREENS: dict[str, tuple[int, int, int]] = {
    "urban": (60, 120, 50),
    "snowy": (35, 75, 45),  # conifers
    "meadow": (55, 115, 40),
    "desert": (110, 120, 60),  # olive shrubs
    "forest": (40, 95, 35),
}


@dataclass(frozen=True)
class WorldObject:
    """A vehicle-like object: the target or a distractor. Footprint centred at (north, east)."""

    category: str
    colour: str
    north: float
    east: float
    yaw: float
    length: float
    width: float
    height: float
    is_target: bool = False

    @property
    def rgb(self) -> tuple[int, int, int]:
        return ALL_COLOURS[self.colour]

    @property
    def description(self) -> str:
        return f"{self.colour} {self.category}"


@dataclass(frozen=True)
class Box:
    """Clutter (building or tree) as an upright box standing on the ground."""

    kind: str  # "building" or "tree"
    north: float
    east: float
    yaw: float
    length: float
    width: float
    height: float
    rgb: tuple[int, int, int]


@dataclass(frozen=True)
class Road:
    """A straight road (or dirt track) painted into the ground texture."""

    north0: float
    east0: float
    north1: float
    east1: float
    width: float


@dataclass(frozen=True)
class World:
    """A generated world. target_north/east is where the target is, or would be when absent."""

    seed: int
    ground_style: str
    target_category: str
    target_colour: str
    target_north: float
    target_east: float
    target_present: bool
    objects: tuple[WorldObject, ...]
    buildings: tuple[Box, ...] = ()
    trees: tuple[Box, ...] = ()
    roads: tuple[Road, ...] = ()
    extent_m: float = WORLD_EXTENT_M

    @property
    def target(self) -> WorldObject | None:
        """The target object, or None when this world's target is absent."""
        for obj in self.objects:
            if obj.is_target:
                return obj
        return None

    @property
    def distractors(self) -> tuple[WorldObject, ...]:
        return tuple(obj for obj in self.objects if not obj.is_target)

def _radius(length: float, width: float) -> float:
    return 0.5 * math.hypot(length, width)


class _Placer:
    """Rejection sampler keeping footprints (approximated by circles) apart."""

    def __init__(self) -> None:
        self.centres: list[tuple[float, float]] = []
        self.radii: list[float] = []
        self.margins: list[float] = []

    def free(self, north: float, east: float, radius: float, margin: float) -> bool:
        if not self.centres:
            return True
        c = np.asarray(self.centres)
        d = np.hypot(c[:, 0] - north, c[:, 1] - east)
        need = np.asarray(self.radii) + radius + np.maximum(np.asarray(self.margins), margin)
        return bool(np.all(d > need))

    def add(self, north: float, east: float, radius: float, margin: float) -> None:
        self.centres.append((north, east))
        self.radii.append(radius)
        self.margins.append(margin)


def _point_segment_distance(pn: float, pe: float, road: Road) -> float:
    an, ae, bn, be = road.north0, road.east0, road.north1, road.east1
    dn, de = bn - an, be - ae
    seg2 = dn * dn + de * de
    t = 0.0 if seg2 == 0 else min(max(((pn - an) * dn + (pe - ae) * de) / seg2, 0.0), 1.0)
    return math.hypot(pn - (an + t * dn), pe - (ae + t * de))


def _make_roads(rng: np.random.Generator, style: str, extent: float) -> tuple[Road, ...]:
    lo, hi = _CLUTTER_COUNTS[style][2]
    n = int(rng.integers(lo, hi + 1))
    roads: list[Road] = []
    if style == "urban":
        # A Manhattan grid: roads alternate north-south and east-west.
        spacing = float(rng.uniform(90.0, 130.0))
        offset = float(rng.uniform(-spacing / 2, spacing / 2))
        n_ns = n // 2
        for i in range(n):
            k = (i if i < n_ns else i - n_ns) - (n_ns // 2)
            c = offset + k * spacing
            width = float(rng.uniform(8.0, 12.0))
            if i < n_ns:
                roads.append(Road(-extent, c, extent, c, width))
            else:
                roads.append(Road(c, -extent, c, extent, width))
        return tuple(roads)
    for _ in range(n):
        # A long straight road or track crossing the map near the start.
        angle = float(rng.uniform(0.0, math.pi))
        off = float(rng.uniform(-150.0, 150.0))
        dn, de = math.cos(angle), math.sin(angle)
        pn, pe = -de * off, dn * off
        width = float(rng.uniform(5.0, 8.0) if style == "snowy" else rng.uniform(3.0, 5.0))
        roads.append(Road(pn - dn * extent, pe - de * extent, pn + dn * extent, pe + de * extent, width))
    return tuple(roads)


def _sample_annulus(
    rng: np.random.Generator, cn: float, ce: float, r0: float, r1: float
) -> tuple[float, float]:
    # Uniform in area, so objects don't bunch up near the centre.
    r = math.sqrt(float(rng.uniform(r0 * r0, r1 * r1)))
    a = float(rng.uniform(-math.pi, math.pi))
    return cn + r * math.cos(a), ce + r * math.sin(a)


def _make_object(
    rng: np.random.Generator, category: str, colour: str, north: float, east: float, is_target: bool
) -> WorldObject:
    length, width, height = ALL_CATEGORY_SIZES[category]
    s = float(rng.uniform(0.95, 1.05))  # small per-instance size variation
    return WorldObject(
        category=category,
        colour=colour,
        north=north,
        east=east,
        yaw=float(rng.uniform(-math.pi, math.pi)),
        length=length * s,
        width=width * s,
        height=height * s,
        is_target=is_target,
    )


def _check_attribute(name: str, value: str, allowed: Collection[str]) -> None:
    if value not in allowed:
        raise ValueError(f"unknown {name} {value!r}; expected one of {', '.join(allowed)}")


def generate_world(
    seed: int,
    ground_style: str,
    target_category: str,
    target_colour: str,
    target_distance_m: float | None = None,
    target_bearing_rad: float | None = None,
    *,
    target_position: tuple[float, float] | None = None,
    target_present: bool = True,
    start: tuple[float, float] = (0.0, 0.0),
    n_colour_distractors: int = 4,
    n_category_distractors: int = 4,
    extra_distractors: Sequence[tuple[str, str]] = (),
    distractor_categories: Sequence[str] = CATEGORIES,
    distractor_colours: Sequence[str] = COLOUR_NAMES,
    clutter: bool = True,
) -> World:
    """Build the world for a seed: target (50-400 m from start), distractors and clutter.

    Distractors share the target's colour (other category) or its category (other colour);
    extra_distractors are (category, colour) pairs added on top (they must not be the target's
    pair). Automatic distractors draw their other attribute from distractor_categories /
    distractor_colours (so a split can keep held-out attributes out of training worlds).
    target_position (north, east) overrides distance/bearing. With target_present=False
    the target is left out but target_north/east still record where it would have been.
    Raises ValueError for unknown attributes or a target distance outside [50, 400] m.
    """
    _check_attribute("ground style", ground_style, GROUND_STYLES)
    _check_attribute("category", target_category, ALL_CATEGORY_SIZES)
    _check_attribute("colour", target_colour, ALL_COLOURS)
    for cat, col in extra_distractors:
        _check_attribute("category", cat, ALL_CATEGORY_SIZES)
        _check_attribute("colour", col, ALL_COLOURS)
        if (cat, col) == (target_category, target_colour):
            raise ValueError(f"extra distractor {col} {cat} is the target itself")
    if n_colour_distractors < 0 or n_category_distractors < 0:
        raise ValueError("distractor counts must be >= 0")

    # Independent streams, so e.g. the road layout does not change with the target's attributes.
    rng_roads = np.random.default_rng([seed, 1])
    rng_obj = np.random.default_rng([seed, 2])
    rng_clutter = np.random.default_rng([seed, 3])
    sn, se = start

    if target_position is not None:
        tn, te = float(target_position[0]), float(target_position[1])
    else:
        dist = float(rng_obj.uniform(TARGET_MIN_DISTANCE_M, TARGET_MAX_DISTANCE_M))
        bearing = float(rng_obj.uniform(-math.pi, math.pi))
        if target_distance_m is not None:
            dist = float(target_distance_m)
        if target_bearing_rad is not None:
            bearing = float(target_bearing_rad)
        tn, te = sn + dist * math.cos(bearing), se + dist * math.sin(bearing)
    dist = math.hypot(tn - sn, te - se)
    if not TARGET_MIN_DISTANCE_M - 1e-6 <= dist <= TARGET_MAX_DISTANCE_M + 1e-6:
        lo, hi = TARGET_MIN_DISTANCE_M, TARGET_MAX_DISTANCE_M
        raise ValueError(f"target distance {dist:.1f} m is outside [{lo:.0f}, {hi:.0f}] m")

    placer = _Placer()
    placer.add(sn, se, START_CLEAR_M, 0.0)
    objects: list[WorldObject] = []
    target = _make_object(rng_obj, target_category, target_colour, tn, te, True)
    if target_present:
        objects.append(target)
    # The target's spot stays reserved even when absent, so worlds differ only by the target.
    placer.add(tn, te, _radius(target.length, target.width), TARGET_CLEAR_M)

    for cat in distractor_categories:
        _check_attribute("category", cat, ALL_CATEGORY_SIZES)
    for col in distractor_colours:
        _check_attribute("colour", col, ALL_COLOURS)
    other_cats = [c for c in distractor_categories if c != target_category]
    other_cols = [c for c in distractor_colours if c != target_colour]
    wanted: list[tuple[str, str]] = []
    if other_cats:
        cats = rng_obj.permutation(other_cats)
        wanted += [(str(cats[i % len(cats)]), target_colour) for i in range(n_colour_distractors)]
    if other_cols:
        cols = rng_obj.permutation(other_cols)
        wanted += [(target_category, str(cols[i % len(cols)])) for i in range(n_category_distractors)]
    wanted += [(c, k) for c, k in extra_distractors]

    for i, (cat, col) in enumerate(wanted):
        length, width, _ = ALL_CATEGORY_SIZES[cat]
        r = _radius(length, width) * 1.05
        for _ in range(200):
            # Every other distractor is near the target, where it really confuses the search.
            if i % 2 == 0:
                n, e = _sample_annulus(rng_obj, tn, te, 12.0, 80.0)
            else:
                n, e = _sample_annulus(rng_obj, sn, se, START_CLEAR_M + 10.0, OBJECT_RADIUS_M)
            if placer.free(n, e, r, 2.0):
                break
        else:
            raise RuntimeError(f"could not place distractor {col} {cat} (seed {seed})")
        placer.add(n, e, r, 2.0)
        objects.append(_make_object(rng_obj, cat, col, n, e, False))

    roads: tuple[Road, ...] = ()
    buildings: list[Box] = []
    trees: list[Box] = []
    if clutter:
        roads = _make_roads(rng_roads, ground_style, WORLD_EXTENT_M)
        (b_lo, b_hi), (t_lo, t_hi), _ = _CLUTTER_COUNTS[ground_style]
        for _ in range(int(rng_clutter.integers(b_lo, b_hi + 1))):
            box = _place_building(rng_clutter, ground_style, placer, roads, sn, se)
            if box is not None:
                buildings.append(box)
        green = _TREE_GREENS[ground_style]
        for _ in range(int(rng_clutter.integers(t_lo, t_hi + 1))):
            box = _place_tree(rng_clutter, green, placer, roads, sn, se)
            if box is not None:
                trees.append(box)

    return World(
        seed=int(seed),
        ground_style=ground_style,
        target_category=target_category,
        target_colour=target_colour,
        target_north=tn,
        target_east=te,
        target_present=target_present,
        objects=tuple(objects),
        buildings=tuple(buildings),
        trees=tuple(trees),
        roads=roads,
    )


def _clear_of_roads(n: float, e: float, radius: float, roads: Sequence[Road]) -> bool:
    return all(_point_segment_distance(n, e, rd) > rd.width / 2 + radius + 1.0 for rd in roads)


def _place_building(
    rng: np.random.Generator, style: str, placer: _Placer, roads: Sequence[Road], sn: float, se: float
) -> Box | None:
    if style == "urban":
        length, width = float(rng.uniform(12.0, 35.0)), float(rng.uniform(10.0, 25.0))
        height = float(rng.uniform(6.0, MAX_CLUTTER_HEIGHT_M))
    else:
        length, width = float(rng.uniform(7.0, 16.0)), float(rng.uniform(6.0, 12.0))
        height = float(rng.uniform(3.5, 9.0))
    r = _radius(length, width)
    # Urban blocks are aligned with the road grid; rural houses face any way.
    if style == "urban":
        yaw = float(rng.choice([0.0, math.pi / 2]))
    else:
        yaw = float(rng.uniform(-math.pi, math.pi))
    for _ in range(30):
        n, e = _sample_annulus(rng, sn, se, START_CLEAR_M, CLUTTER_RADIUS_M)
        if placer.free(n, e, r, 3.0) and _clear_of_roads(n, e, r, roads):
            placer.add(n, e, r, 3.0)
            g = int(rng.integers(115, 185))
            tint = int(rng.integers(-10, 11))
            rgb = (min(255, g + tint), g, max(0, g - tint))
            return Box("building", n, e, yaw, length, width, height, rgb)
    return None


def _place_tree(
    rng: np.random.Generator,
    green: tuple[int, int, int],
    placer: _Placer,
    roads: Sequence[Road],
    sn: float,
    se: float,
) -> Box | None:
    size = float(rng.uniform(3.0, 7.0))
    height = float(rng.uniform(5.0, 15.0))
    r = _radius(size, size)
    for _ in range(30):
        n, e = _sample_annulus(rng, sn, se, START_CLEAR_M, CLUTTER_RADIUS_M)
        if placer.free(n, e, r, 1.0) and _clear_of_roads(n, e, r, roads):
            placer.add(n, e, r, 1.0)
            k = float(rng.uniform(0.8, 1.2))
            rgb = (int(min(255, green[0] * k)), int(min(255, green[1] * k)), int(min(255, green[2] * k)))
            return Box("tree", n, e, float(rng.uniform(0, math.pi / 2)), size, size, height, rgb)
    return None
