"""Classical colour-and-size baseline policy ("baseline"): OpenCV segmentation, no learning, no ground truth.

The policy only reads the Observation: the two camera images, the instruction, the direction prior
and the vehicle's own state (altitude, velocity, heading, position relative to its start). It never
touches the simulator's world or scenario.

Method
------
1. **Parse the instruction** into a colour word (a CSS colour name) and a kind of thing (a noun of
   the size lexicon, which gives its typical length, width and height; plurals are handled), both
   from the general lexicons in flightapp/lexicon (``target_words``), and an optional compass
   direction ("fly north-east and land on ...") which is turned into a bearing from the start.
2. **Colour segmentation.** The named colour is its RGB in the colour lexicon, not any particular
   world's paint. Light and shade scale a surface's brightness and keep its hue and saturation, so a
   pixel of a chromatic colour matches on hue and saturation, with only lit faces in the down view
   (roofs, not their sides); a grey (white, silver, black) matches unsaturated pixels of about its
   brightness (``lexicon.colours.colour_mask``, tolerances in BaselineConfig).
3. **Connected components and size check.** In the *down* (nadir) view each component is measured
   with a minimum-area rectangle. With the pinhole model (f = 112 px) and the altitude, the length
   and width in pixels become metres: size_m = size_px * (altitude - object height) / f, for every
   category hypothesis (its height from the size lexicon). The blob is classified as the kind
   whose footprint fits best (log-size error); it is **accepted** when the named category fits within
   tolerance and no other category fits clearly better, **rejected** otherwise. This is what tells the
   red truck from red cars (same colour, smaller) and from the blue truck (other colour: no blob at
   all). Blobs cut by the image border or irregular (occluded) give no vote, only a position.
   In the *front* view (pitched down 25 deg) a blob's lowest pixel is intersected with the ground
   plane (ray-ground intersection with the altitude) to get its range and bearing, and its width in
   metres at that range is checked loosely against the category's footprint (too-big blobs such as
   buildings or a bus are penalised, never accepted: only the down view can confirm).
   The vehicle's attitude is not in the observation; the steady lean of a multirotor in forward
   flight (about 1.1 deg per m/s) is estimated from its body velocity and taken out of both rays.
4. **Candidate map.** Detections are kept as candidates in the local north/east frame (own position
   and heading at capture), merged with a range-dependent gate, and carry accept/reject votes from
   the down view. Candidates with enough reject votes, or which never show up in the down view when
   the vehicle is over them, are ignored from then on, so the search moves on from the red cars.
5. **Behaviour.** With an accepted candidate: fly to it (turn toward it, forward step limited so as not
   to overshoot), descend toward 12 m once within 15 m horizontally, and set stop_prob high when the
   down view shows it centred within 2.5 m and the vehicle is below 16 m. With an unverified
   candidate: fly over it at cruise altitude (25 m) to look at it in the down view. With none: search
   at 25 m AGL: toward the rough target of the direction prior (then an expanding square around it),
   or along the instruction's compass bearing (a lawnmower in that sector), or, with no hint, a turn
   on the spot followed by an expanding square around the start whose lane spacing (150 m) matches
   the front camera's useful swath. ``grounded`` is True while a plausible candidate is seen
   (front or down view); stop_prob is 0 unless the target is confirmed.

The numbers above are the defaults of BaselineConfig (flightapp/policies/baseline/config.py), which
the mission TOML's ``[config.baseline]`` table overrides.

``confidence`` is the tracked candidate's score, ``info`` holds the detection details (view, pixel
centroid, metres offset, size estimate, votes, mode) and ``heatmap`` is a 16 x 8 grid of the colour
mask over the stacked front (top) and down (bottom) views.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from flightapp.common.camera_model import DOWN_CAMERA, FRONT_CAMERA
from flightapp.lexicon.colours import colour_mask
from flightapp.lexicon.sizes import SIZES_M
from flightapp.lexicon.target import target_words
from flightapp.policies.baseline.config import BaselineConfig
from flightapp.policies.protocol import Observation, PolicyResult
from mission.action import DEFAULT_ACTION_SPEC, ActionSpec, Waypoint, chord_to_dx
from mission.angles import wrap_pi_half_open
from mission.search import expanding_square, parse_compass

_DEFAULTS = BaselineConfig()


def accepted_goal(info: dict[str, Any]) -> tuple[float, float] | None:
    """The (north, east) of the candidate a baseline answer's info says it has accepted, or None."""
    goal = info.get("goal_ne")
    if goal is None or info.get("goal_status") != "accepted":
        return None
    return float(goal[0]), float(goal[1])


# -- colour segmentation ----------------------------------------------------------------------------

def colour_masks(img: np.ndarray, colour: str, sides: bool, config: BaselineConfig = _DEFAULTS) -> np.ndarray:
    """uint8 mask (255 = match) of the pixels that look like the lexicon colour (lit faces only, or
    shaded side faces too when `sides`)."""
    cfg = config
    return colour_mask(img, colour, hue_tol_deg=cfg.hue_tol_deg, saturation_ratio=cfg.saturation_ratio,
                       min_value=cfg.min_value, lit_value_ratio=None if sides else cfg.lit_value_ratio,
                       grey_saturation=cfg.grey_saturation, grey_value_tol=cfg.grey_value_tol)

# -- detections ---------------------------------------------------------------------------------------

@dataclass
class Detection:
    view: str  # "front" or "down"
    u: float  # pixel centroid
    v: float
    area_px: int
    fwd_m: float  # body-frame ground offset of the object (forward, right)
    right_m: float
    length_m: float | None = None  # down view, for the named category's height
    width_m: float | None = None
    best_category: str | None = None
    fit: float | None = None  # named category's log-size error
    vote: int = 0  # +1 accept, -1 reject, 0 no vote (partial / occluded / front view)
    plausibility: float = 1.0  # 0..1, front view size consistency
    range_m: float = 0.0

    def as_info(self) -> dict[str, Any]:
        d = {"view": self.view, "pixel": [round(self.u, 1), round(self.v, 1)], "area_px": self.area_px,
             "offset_fwd_m": round(self.fwd_m, 2), "offset_right_m": round(self.right_m, 2),
             "range_m": round(self.range_m, 1), "vote": self.vote, "plausibility": round(self.plausibility, 2)}
        if self.length_m is not None:
            d.update(length_m=round(self.length_m, 2), width_m=round(float(self.width_m or 0.0), 2),
                     best_category=self.best_category, fit=None if self.fit is None else round(self.fit, 3))
        return d

def tilt_rotation(pitch_down_rad: float, roll_right_rad: float) -> np.ndarray:
    """Body -> level-frame rotation for a nose-down pitch and right-wing-down roll (x fwd, y right, z down)."""
    cp, sp = math.cos(pitch_down_rad), math.sin(pitch_down_rad)
    cr, sr = math.cos(roll_right_rad), math.sin(roll_right_rad)
    Rp = np.array([[cp, 0.0, -sp], [0.0, 1.0, 0.0], [sp, 0.0, cp]])
    Rr = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
    return Rp @ Rr

def estimated_tilt(obs: Observation, config: BaselineConfig = _DEFAULTS) -> np.ndarray:
    """The vehicle's attitude is not observed: estimate it from the body velocity (a multirotor leans
    into its flight direction, about tilt_per_m_s_deg per m/s against drag)."""
    c, s = math.cos(obs.yaw_rad), math.sin(obs.yaw_rad)
    v = obs.velocity_ned
    fwd, right = c * v[0] + s * v[1], -s * v[0] + c * v[1]
    if not (math.isfinite(fwd) and math.isfinite(right)):
        return np.eye(3)
    tilt = config.tilt_per_m_s_rad
    return tilt_rotation(tilt * fwd, tilt * right)

def _components(mask: np.ndarray):  # type: ignore[no-untyped-def]
    n, labels, stats, cents = cv2.connectedComponentsWithStats(mask, connectivity=8)
    for i in range(1, n):
        yield i, labels, stats[i], cents[i]

@functools.cache
def _size_rivals(kind: str, margin: float) -> dict[str, tuple[float, float, float]]:
    """The kind's own size and those of the lexicon's kinds that size can tell from it."""
    L0, W0, _ = SIZES_M[kind]
    return {k: s for k, s in SIZES_M.items()
            if k == kind or abs(math.log(s[0] / L0)) + abs(math.log(s[1] / W0)) >= margin}


def detect_down(img: np.ndarray, colour: str, category: str | None, altitude_m: float,
                tilt: np.ndarray | None = None, config: BaselineConfig = _DEFAULTS,
                mask: np.ndarray | None = None) -> list[Detection]:
    """Named-colour blobs in the nadir view, measured in metres and classified by footprint size."""
    cfg = config
    cam = DOWN_CAMERA
    if mask is None:
        mask = colour_masks(img, colour, sides=False, config=cfg)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    out = []
    h_named = SIZES_M[category][2] if category else 2.0
    for i, labels, st, cen in _components(mask):
        x, y, w, h, area = (int(s) for s in st)
        if area < cfg.min_blob_px:
            continue
        ys, xs = np.nonzero(labels[y:y + h, x:x + w] == i)
        pts = np.stack([xs + x, ys + y], axis=1).astype(np.float32)
        (_, _), (rw, rh), _ = cv2.minAreaRect(pts)
        lpx, wpx = max(max(rw, rh) + cfg.px_pad, 1.0), max(min(rw, rh) + cfg.px_pad, 1.0)
        fill = area / max(lpx * wpx, 1.0)
        border = x <= 0 or y <= 0 or x + w >= cam.width or y + h >= cam.height
        z = max(altitude_m - h_named, 1.0)
        u, v = float(cen[0]), float(cen[1])
        ray = cam.R_body_cam @ np.array([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, 1.0])
        if tilt is not None:
            ray = tilt @ ray
        ray = ray / max(ray[2], 0.2)
        det = Detection("down", u, v, area, float(ray[0] * z), float(ray[1] * z),
                        lpx * z / cam.fx, wpx * z / cam.fx)
        det.range_m = math.hypot(det.fwd_m, det.right_m)
        if category is not None:
            fits = {}
            for cat, (L, W, H) in _size_rivals(category, cfg.distinct_kind_margin).items():
                zc = max(altitude_m - H, 1.0)
                fits[cat] = abs(math.log(lpx * zc / cam.fx / L)) + abs(math.log(wpx * zc / cam.fx / W))
            best = min(fits, key=fits.__getitem__)
            det.best_category, det.fit = best, fits[category]
            tol = cfg.size_tol + cfg.size_tol_px / max(wpx, 1.0) + cfg.size_tol_px / max(lpx, 1.0)
            L_named, W_named = SIZES_M[category][0], SIZES_M[category][1]
            too_big = lpx * z / cam.fx > cfg.too_big_length_factor * L_named + cfg.too_big_length_margin_m
            if border:
                # Cut by the image edge: only a clearly too-big blob says something (a reject).
                wide = wpx * z / cam.fx > cfg.too_big_width_factor * W_named
                det.vote = -1 if too_big and wide else 0
            elif fill < cfg.min_fill:
                det.vote = 0  # irregular: occluded or merged; look again
            elif fits[category] < tol and fits[category] <= fits[best] + cfg.accept_margin:
                det.vote = 1
            elif fits[category] > tol or fits[best] < fits[category] - cfg.reject_margin:
                det.vote = -1
        out.append(det)
    return out

def detect_front(img: np.ndarray, colour: str, category: str | None, altitude_m: float,
                 tilt: np.ndarray | None = None, config: BaselineConfig = _DEFAULTS,
                 mask: np.ndarray | None = None) -> list[Detection]:
    """Named-colour blobs in the forward view, placed on the ground by ray-ground intersection."""
    cfg = config
    cam = FRONT_CAMERA
    if mask is None:
        mask = colour_masks(img, colour, sides=True, config=cfg)
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((3, 3), np.uint8))
    R = cam.R_body_cam if tilt is None else tilt @ cam.R_body_cam
    L, W, H = SIZES_M[category] if category else (5.0, 2.5, 2.0)
    diag = math.hypot(L, W)
    out = []
    for _, _, st, cen in _components(mask):
        x, y, w, h, area = (int(s) for s in st)
        if area < cfg.min_blob_px:
            continue
        u, vb = float(cen[0]), float(y + h - 0.5)  # the lowest row touches the ground
        d = R @ np.array([(u - cam.cx) / cam.fx, (vb - cam.cy) / cam.fy, 1.0])
        if d[2] < 0.02:
            continue  # at or above the horizon: no ground intersection
        t = altitude_m / d[2]
        fwd, right = float(t * d[0]), float(t * d[1])
        rng = float(t * np.linalg.norm(d))
        if math.hypot(fwd, right) > cfg.front_max_range_m:
            continue
        det = Detection("front", u, float(cen[1]), area, fwd, right, range_m=math.hypot(fwd, right))
        # Loose size check: apparent width in metres vs the footprint (between W and the diagonal).
        width_m = w * rng / cam.fx
        height_m = h * rng / cam.fy
        slack = cfg.front_slack_px * rng / cam.fx
        plaus = 1.0
        max_width_m = cfg.front_max_width_factor * diag + slack
        if width_m > max_width_m:
            plaus *= max(cfg.front_min_plausibility, max_width_m / width_m) ** 2
        if width_m + slack < cfg.front_min_width_factor * W:
            plaus *= cfg.front_narrow_factor
        if height_m > cfg.front_max_height_factor * (H + L) + slack:
            plaus *= cfg.front_tall_factor
        if x <= 0 or x + w >= cam.width:
            plaus = min(plaus, cfg.front_border_plausibility)
        det.plausibility = plaus
        out.append(det)
    return out

# -- candidate map ----------------------------------------------------------------------------------

@dataclass
class Candidate:
    north: float
    east: float
    sigma: float
    first_step: int
    last_seen: int
    score: float = 0.5
    accept: int = 0
    reject: int = 0
    misses: int = 0
    down_seen: int = 0
    merged: bool = False  # folded into another candidate
    config: BaselineConfig = field(default=_DEFAULTS, repr=False, compare=False)  # the votes it needs

    @property
    def status(self) -> str:
        cfg = self.config
        if self.merged:
            return "rejected"
        if self.misses >= cfg.miss_steps:
            return "rejected"  # should be right below us but is not there: a false or lost track
        if self.accept >= cfg.accept_votes and self.accept >= cfg.accept_over_reject * self.reject:
            return "accepted"
        if self.reject >= cfg.reject_votes and self.reject > self.accept:
            return "rejected"
        return "unverified"

def _to_world(obs: Observation, fwd: float, right: float) -> tuple[float, float]:
    c, s = math.cos(obs.yaw_rad), math.sin(obs.yaw_rad)
    return float(obs.position_ned[0] + fwd * c - right * s), float(obs.position_ned[1] + fwd * s + right * c)

def _to_body(obs: Observation, north: float, east: float) -> tuple[float, float]:
    dn, de = north - float(obs.position_ned[0]), east - float(obs.position_ned[1])
    c, s = math.cos(obs.yaw_rad), math.sin(obs.yaw_rad)
    return dn * c + de * s, -dn * s + de * c

@dataclass
class _State:
    colour: str | None = None
    category: str | None = None
    compass: float | None = None
    candidates: list[Candidate] = field(default_factory=list)
    plan: list[tuple[float, float]] = field(default_factory=list)
    plan_kind: str = ""
    scan_steps: int = 0
    tracking: int | None = None  # index into candidates
    last_step: int = -1
    last_dx: float = 0.0

class ColourBaselinePolicy:
    """Classical baseline: colour segmentation + size check + scripted search (see module docstring)."""

    name = "baseline"

    def __init__(self, spec: ActionSpec = DEFAULT_ACTION_SPEC, config: BaselineConfig | None = None) -> None:
        self.spec = spec
        self.config = BaselineConfig() if config is None else config
        self._s = _State()

    def configs(self) -> dict[str, object]:
        """This policy's tuning, by mission TOML component name (written to the flight log)."""
        return {"baseline": self.config}

    def reset(self, instruction: str) -> None:
        colour, category = target_words(instruction)
        self._s = _State(colour=colour, category=category, compass=parse_compass(instruction))

    # -- main ---------------------------------------------------------------------------------------
    def predict(self, obs: Observation) -> PolicyResult:
        s, cfg = self._s, self.config
        if s.colour is None and s.category is None and s.last_step < 0:
            self.reset(obs.instruction)
        s.last_step = obs.step
        alt = float(obs.altitude_m)
        dets: list[Detection] = []
        masks = None
        if s.colour is not None:
            tilt = estimated_tilt(obs, cfg)
            # segmented once per view: the detections and the step's info share the masks
            masks = (colour_masks(obs.front, s.colour, True, cfg), colour_masks(obs.down, s.colour, False, cfg))
            down = detect_down(obs.down, s.colour, s.category, alt, tilt, cfg, mask=masks[1])
            front = detect_front(obs.front, s.colour, s.category, alt, tilt, cfg, mask=masks[0])
            dets = down + front
        seen = self._update_candidates(obs, dets)
        info: dict[str, Any] = {"colour": s.colour, "category": s.category,
                                "detections": [d.as_info() for d in sorted(dets, key=lambda d: -d.area_px)[:6]]}
        goal = self._choose(obs)
        stop = 0.0
        grounded = False
        confidence = 0.0
        if goal is not None:
            cand = s.candidates[goal]
            fwd, right = _to_body(obs, cand.north, cand.east)
            dist = math.hypot(fwd, right)
            status = cand.status
            confidence = float(cand.score)
            grounded = goal in seen or (obs.step - cand.last_seen) <= 1
            if status == "accepted":
                alt_des = cfg.final_alt_m if dist < cfg.descent_radius_m else cfg.cruise_alt_m
                down_now = [d for d in dets if d.view == "down" and d.vote >= 0 and
                            math.hypot(*(np.subtract(_to_world(obs, d.fwd_m, d.right_m),
                                                     (cand.north, cand.east)))) < cfg.down_match_m]
                if down_now:
                    # Use the freshest nadir measurement for the final centring.
                    d = min(down_now, key=lambda d: d.range_m)
                    fwd, right, dist = d.fwd_m, d.right_m, d.range_m
                    if dist <= cfg.stop_radius_m and alt <= cfg.stop_max_alt_m:
                        stop = cfg.stop_prob
                wp = self._steer(obs, fwd, right, alt_des, slow_radius=cfg.slow_radius_m)
                mode = "land" if stop > 0.5 else "approach"
            else:
                wp = self._steer(obs, fwd, right, cfg.cruise_alt_m, slow_radius=cfg.inspect_slow_radius_m)
                mode = "inspect"
            info.update(mode=mode, goal_ne=[round(cand.north, 1), round(cand.east, 1)],
                        goal_offset_m=[round(fwd, 2), round(right, 2)], goal_status=status,
                        votes=[cand.accept, cand.reject], misses=cand.misses)
        else:
            wp, mode = self._search(obs)
            info.update(mode=mode)
        info["n_candidates"] = len(s.candidates)
        info["n_rejected"] = sum(c.status == "rejected" for c in s.candidates)
        heat = None
        if masks is not None:
            stacked = np.vstack(masks).astype(np.float32) / 255.0
            heat = cv2.resize(stacked, (8, 16), interpolation=cv2.INTER_AREA)
        wp = self._smooth(wp)
        return PolicyResult(wp, stop, grounded, confidence, heatmap=heat, info=info)

    # -- candidates ---------------------------------------------------------------------------------
    def _update_candidates(self, obs: Observation, dets: list[Detection]) -> set[int]:
        s, cfg = self._s, self.config
        seen: set[int] = set()
        pn, pe = float(obs.position_ned[0]), float(obs.position_ned[1])
        speed = float(np.hypot(obs.velocity_ned[0], obs.velocity_ned[1]))
        for d in sorted(dets, key=lambda d: d.view != "down"):  # down view first: precise
            n, e = _to_world(obs, d.fwd_m, d.right_m)
            best, best_cost = None, math.inf
            if d.view == "down":
                # Nadir fixes are good to a few metres (the vehicle's tilt is unknown to us).
                for i, c in enumerate(s.candidates):
                    if c.merged:
                        continue
                    dd = math.hypot(c.north - n, c.east - e)
                    if dd < cfg.down_gate_m and dd < best_cost:
                        best, best_cost = i, dd
            else:
                # Front fixes: the bearing is good, the range (ray-ground intersection) is not.
                b = math.atan2(e - pe, n - pn)
                r = max(d.range_m, 1.0)
                gate_b = max(math.radians(cfg.front_gate_min_deg), math.atan2(cfg.front_gate_lateral_m, r))
                range_gate = cfg.front_range_gate
                for i, c in enumerate(s.candidates):
                    if c.merged:
                        continue
                    rc = max(math.hypot(c.north - pn, c.east - pe), 1.0)
                    db = abs(wrap_pi_half_open(math.atan2(c.east - pe, c.north - pn) - b))
                    gb = max(gate_b, math.atan2(cfg.front_gate_lateral_m, rc))
                    lr = abs(math.log(r / rc))
                    if db < gb and lr < range_gate:
                        cost = db / gb + lr / range_gate
                        if cost < best_cost:
                            best, best_cost = i, cost
            if d.view == "down":
                sigma = cfg.down_sigma_m
            else:
                sigma = cfg.front_sigma_m + cfg.front_sigma_per_m * d.range_m
            if best is None:
                score = 0.5 * d.plausibility if d.view == "front" else 0.6
                s.candidates.append(Candidate(n, e, sigma, obs.step, obs.step, score, config=cfg))
                best = len(s.candidates) - 1
            c = s.candidates[best]
            if d.view == "down":
                if speed > cfg.vote_max_speed_m_s:
                    d.vote = 0  # leaning (and blurring) while fast: measure again when slow
                if c.down_seen == 0:
                    c.north, c.east, c.sigma = n, e, sigma
                else:
                    w = cfg.down_fix_weight
                    c.north, c.east = (1.0 - w) * c.north + w * n, (1.0 - w) * c.east + w * e
                c.down_seen += 1
                c.misses = 0
                if d.vote > 0:
                    c.accept += 1
                elif d.vote < 0:
                    c.reject += 1
                if c.accept + c.reject:
                    c.score = (c.accept + 0.5) / (c.accept + c.reject + 1.0)
                self._merge_into(best, n, e)
            else:
                if c.down_seen == 0 and c.status != "rejected":
                    wa, wb = 1.0 / c.sigma**2, 1.0 / sigma**2
                    c.north = (c.north * wa + n * wb) / (wa + wb)
                    c.east = (c.east * wa + e * wb) / (wa + wb)
                    c.sigma = max(1.0, 1.0 / math.sqrt(wa + wb))
                if c.accept + c.reject == 0:
                    c.score = 0.8 * c.score + 0.2 * 0.5 * d.plausibility
            c.last_seen = obs.step
            seen.add(best)
        # Candidates that should be in the down view now but are not: count a miss.
        half = max(float(obs.altitude_m) - 3.0, 1.0) * cfg.miss_footprint_fraction  # inner nadir footprint
        for i, c in enumerate(s.candidates):
            if i in seen or c.status == "rejected":
                continue
            fwd, right = _to_body(obs, c.north, c.east)
            if abs(fwd) < half and abs(right) < half:
                c.misses += 1
        return seen

    def _merge_into(self, keep: int, n: float, e: float) -> None:
        """Fold other live candidates near a nadir fix into it: one object, one set of votes."""
        s = self._s
        k = s.candidates[keep]
        for i, c in enumerate(s.candidates):
            if i == keep or c.merged or math.hypot(c.north - n, c.east - e) > self.config.down_gate_m:
                continue
            if c.status == "rejected" and c.down_seen == 0:
                c.merged = True
                continue
            k.accept += c.accept
            k.reject += c.reject
            k.down_seen += c.down_seen
            k.first_step = min(k.first_step, c.first_step)
            c.merged = True

    def _choose(self, obs: Observation) -> int | None:
        s, cfg = self._s, self.config
        best, best_cost = None, math.inf
        pn, pe = float(obs.position_ned[0]), float(obs.position_ned[1])
        for i, c in enumerate(s.candidates):
            st = c.status
            if st == "rejected":
                continue
            if obs.step - c.last_seen > cfg.stale_steps and st != "accepted":
                continue  # stale, probably a one-off false positive
            dist = math.hypot(c.north - pn, c.east - pe)
            penalty = self._hint_penalty(obs, c.north, c.east)
            if penalty > cfg.hint_max_penalty_m and st != "accepted" and not s.plan_kind.endswith("again"):
                continue  # outside the hinted area: look there only once the hint is exhausted
            cost = (dist + penalty) / max(c.score, 0.05)
            if st == "accepted":
                cost *= cfg.accepted_cost_factor
            if i == s.tracking:
                cost *= cfg.tracking_cost_factor  # hysteresis: do not flip between two candidates
            if cost < best_cost:
                best, best_cost = i, cost
        s.tracking = best
        return best

    def _hint_penalty(self, obs: Observation, north: float, east: float) -> float:
        """Extra cost (m) of a candidate that disagrees with the direction hint: visit it later."""
        s, cfg = self._s, self.config
        pr = obs.prior
        if pr is not None and pr.distance_m is not None:
            b = obs.yaw_rad + pr.eta_rad
            cn = float(obs.position_ned[0]) + pr.distance_m * math.cos(b)
            ce = float(obs.position_ned[1]) + pr.distance_m * math.sin(b)
            outside_m = math.hypot(north - cn, east - ce) - cfg.hint_area_radius_m
            return cfg.hint_penalty_per_m * max(0.0, outside_m)
        bearing = s.compass
        if pr is not None and pr.distance_m is None:
            bearing = obs.yaw_rad + pr.eta_rad
        if bearing is not None:
            off = abs(wrap_pi_half_open(math.atan2(east, north) - bearing))  # as seen from the start
            return cfg.hint_penalty_per_deg * max(0.0, math.degrees(off) - cfg.hint_sector_half_deg)
        return 0.0

    # -- flying -------------------------------------------------------------------------------------
    def _steer(self, obs: Observation, fwd: float, right: float, alt_des: float,
               slow_radius: float | None = None, speed: float | None = None) -> Waypoint:
        """Waypoint toward a body-frame ground point: turn toward it, never overshoot, hold alt_des
        (slow_radius default: the config's slow_radius_m; speed: its cruise_step_m)."""
        spec, cfg = self.spec, self.config
        if slow_radius is None:
            slow_radius = cfg.slow_radius_m
        if speed is None:
            speed = cfg.cruise_step_m
        alt = float(obs.altitude_m)
        dist = math.hypot(fwd, right)
        dz = min(max(alt - alt_des, spec.dz_min), spec.dz_max)
        if dist < cfg.arrive_radius_m:
            return Waypoint(0.0, dz, 0.0)
        err = math.atan2(right, fwd)
        if dist < cfg.backup_radius_m and abs(err) > math.radians(cfg.backup_angle_deg):
            # Just behind: back up a little rather than turn around on the spot.
            return Waypoint(max(spec.dx_min, -dist * math.cos(math.pi - abs(err))), dz, 0.0)
        dyaw = min(max(err, -spec.dyaw_max), spec.dyaw_max)
        residual = err - dyaw / 2
        if abs(residual) > cfg.max_turn_while_moving_rad:
            chord = 0.0
        else:
            frac = max(cfg.min_speed_fraction, min(1.0, dist / slow_radius))
            # Brake gently (a hard stop pitches the vehicle and throws the nadir view off target).
            v_brake = math.sqrt(2.0 * cfg.brake_m_s2 * max(dist - cfg.brake_margin_m, 0.0))
            chord = max(0.0, min(speed * frac, v_brake, dist * math.cos(residual)))
            if alt < alt_des - cfg.climb_first_below_m:
                chord = min(chord, cfg.climb_first_step_m)  # climb first
        dx, dz, dyaw = spec.clip(chord_to_dx(chord, dyaw), dz, dyaw)
        return Waypoint(dx, dz, dyaw)

    def _smooth(self, wp: Waypoint) -> Waypoint:
        """Limit the change of forward speed between steps (smooth attitude, steady cameras)."""
        last = self._s.last_dx
        cfg = self.config
        period = self.spec.period_s
        dx = min(max(wp.dx, last - cfg.brake_m_s2 * period), last + cfg.accel_m_s2 * period)
        self._s.last_dx = dx
        return Waypoint(dx, wp.dz, wp.dyaw)

    def _search(self, obs: Observation) -> tuple[Waypoint, str]:
        s, cfg = self._s, self.config
        pn, pe = float(obs.position_ned[0]), float(obs.position_ned[1])
        if not s.plan:
            s.plan, s.plan_kind = self._make_plan(obs)
        # Scan on the spot first when there is no hint (the front camera sees ~200 m around).
        if s.plan_kind == "square" and s.scan_steps < cfg.scan_steps and obs.prior is None:
            s.scan_steps += 1
            dz = min(max(float(obs.altitude_m) - cfg.cruise_alt_m, self.spec.dz_min), self.spec.dz_max)
            return Waypoint(0.0, dz, self.spec.dyaw_max), "scan"
        if obs.prior is not None and obs.prior.distance_m is not None and s.plan_kind != "prior-square":
            # Fly toward the rough target until close, then switch to a square around it.
            if obs.prior.distance_m > cfg.waypoint_reached_m:
                fwd = obs.prior.distance_m * math.cos(obs.prior.eta_rad)
                right = obs.prior.distance_m * math.sin(obs.prior.eta_rad)
                wp = self._steer(obs, fwd, right, cfg.cruise_alt_m, slow_radius=cfg.search_slow_radius_m)
                return wp, "search-prior"
            s.plan = expanding_square((pn, pe), cfg.prior_square_lane_m, cfg.prior_square_legs)
            s.plan_kind = "prior-square"
        if obs.prior is not None and obs.prior.distance_m is None and s.plan_kind == "square":
            # Bearing-only prior from the mission spec: same as a compass word.
            s.compass = wrap_pi_half_open(obs.yaw_rad + obs.prior.eta_rad)
            s.plan, s.plan_kind = self._make_plan(obs)
        while s.plan and math.hypot(s.plan[0][0] - pn, s.plan[0][1] - pe) < cfg.waypoint_reached_m:
            s.plan.pop(0)
        if not s.plan:
            s.plan = expanding_square((pn, pe), cfg.search_square_lane_m, cfg.search_square_legs)
            s.plan_kind = "square-again"
        fwd, right = _to_body(obs, *s.plan[0])
        wp = self._steer(obs, fwd, right, cfg.cruise_alt_m, slow_radius=cfg.search_slow_radius_m)
        return wp, f"search-{s.plan_kind}"

    def _make_plan(self, obs: Observation) -> tuple[list[tuple[float, float]], str]:
        s = self._s
        pn, pe = float(obs.position_ned[0]), float(obs.position_ned[1])
        if s.compass is not None:
            # The target is somewhere in a 45 deg sector along the bearing, 50-400 m out: fly out
            # along the bearing, then back along lanes offset to either side.
            b = s.compass
            u = (math.cos(b), math.sin(b))
            v = (-math.sin(b), math.cos(b))
            pts = []
            for along, side in ((420.0, 0.0), (380.0, 120.0), (120.0, 60.0), (120.0, -60.0), (380.0, -120.0)):
                pts.append((pn + along * u[0] + side * v[0], pe + along * u[1] + side * v[1]))
            return pts, "compass"
        cfg = self.config
        return expanding_square((pn, pe), cfg.search_square_lane_m, cfg.search_square_legs), "square"
