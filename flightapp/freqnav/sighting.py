"""Where FreqNav's target mask puts the named object on the ground (a `Sighting` for the search).

The mask head scores each cell of the 16 x 8 grid of the stacked views (front rows on top, each
cell 28 px of a 224 px view). Every cell's centre is cast as a camera ray and intersected with
flat ground at the vehicle's altitude (the rig of sim/camera.py, the one the model was trained
on); the best-scored cell whose fix lies within range is the sighting. Cells near the horizon are
left out rather than trusted: there one mask row spans hundreds of metres, and a far peak would
hide a nearer, usable one. The airframe's tilt is ignored: at cruise speed it moves a fix by well
under a cell.
"""

from __future__ import annotations

import functools
import math

import numpy as np

from flightapp.common.camera_model import DOWN_CAMERA, FRONT_CAMERA, CameraModel
from mission.leads import LeadsConfig, Sighting

_DEFAULTS = LeadsConfig()


def _cell_rays(cam: CameraModel, rows: int, cols: int) -> np.ndarray:
    """(rows, cols, 3) body-frame rays through the cell centres (pixel centres at integer coordinates)."""
    cell = cam.height / rows
    v, u = np.mgrid[0:rows, 0:cols] * cell + cell / 2 - 0.5
    pix = np.stack([(u - cam.cx) / cam.fx, (v - cam.cy) / cam.fy, np.ones_like(u)], axis=-1)
    return pix @ cam.R_body_cam.T


@functools.cache
def _grid_rays(rows: int, cols: int) -> np.ndarray:
    """(2 rows, cols, 3): the front view's cell rays over the down view's, as the mask stacks them."""
    return np.concatenate([_cell_rays(FRONT_CAMERA, rows, cols), _cell_rays(DOWN_CAMERA, rows, cols)])


def _cell_fixes(mask: np.ndarray, position_ned: np.ndarray, yaw_rad: float, altitude_m: float,
                config: LeadsConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Each mask cell's ground fix (north, east) and whether it has one within the config's
    sight_max_range_m; None when the pose gives no fixes at all."""
    if not math.isfinite(altitude_m) or altitude_m <= 0.0 or not math.isfinite(yaw_rad):
        return None
    rays = _grid_rays(mask.shape[0] // 2, mask.shape[1])
    down = rays[..., 2]
    t = altitude_m / np.where(down >= config.sight_min_ray_down, down, np.nan)
    fwd, right = t * rays[..., 0], t * rays[..., 1]
    ok = np.isfinite(t) & (np.hypot(fwd, right) <= config.sight_max_range_m)
    cy, sy = math.cos(yaw_rad), math.sin(yaw_rad)
    north = float(position_ned[0]) + fwd * cy - right * sy
    east = float(position_ned[1]) + fwd * sy + right * cy
    return north, east, ok


def _sighting_at(mask: np.ndarray, fixes: tuple[np.ndarray, np.ndarray, np.ndarray], r: int,
                 c: int) -> Sighting:
    return Sighting(float(fixes[0][r, c]), float(fixes[1][r, c]), float(mask[r, c]),
                    "front" if r < mask.shape[0] // 2 else "down")


def mask_sighting(mask: np.ndarray, position_ned: np.ndarray, yaw_rad: float, altitude_m: float,
                  config: LeadsConfig = _DEFAULTS) -> Sighting | None:
    """The best-scored mask cell whose ground fix is within sight_max_range_m, or None if no cell has one."""
    mask = np.asarray(mask, dtype=np.float64)
    fixes = _cell_fixes(mask, position_ned, yaw_rad, altitude_m, config)
    if fixes is None or not fixes[2].any():
        return None
    r, c = np.unravel_index(int(np.where(fixes[2], mask, -1.0).argmax()), mask.shape)
    return _sighting_at(mask, fixes, int(r), int(c))


def mask_sightings(mask: np.ndarray, position_ned: np.ndarray, yaw_rad: float, altitude_m: float,
                   config: LeadsConfig = _DEFAULTS) -> tuple[Sighting, ...]:
    """Every place the mask sees the named object: the cells scoring sight_prob or more with a ground
    fix within sight_max_range_m, surest first, each at least rejected_m from a surer one (one object
    covers several cells), max_sightings at most. When the surest is refused by the landing check, the
    next may be the target."""
    mask = np.asarray(mask, dtype=np.float64)
    fixes = _cell_fixes(mask, position_ned, yaw_rad, altitude_m, config)
    if fixes is None:
        return ()
    apart_m, limit = config.rejected_m, config.max_sightings
    ok = fixes[2] & (mask >= config.sight_prob)
    out: list[Sighting] = []
    for i in np.argsort(-np.where(ok, mask, -1.0), axis=None, kind="stable")[:int(ok.sum())]:
        r, c = np.unravel_index(int(i), mask.shape)
        s = _sighting_at(mask, fixes, int(r), int(c))
        if all(math.dist((s.north_m, s.east_m), (o.north_m, o.east_m)) >= apart_m for o in out):
            out.append(s)
            if len(out) == limit:
                break
    return tuple(out)
