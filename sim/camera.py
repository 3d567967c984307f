"""Camera stub: renders the front and down cameras of the vehicle from its TRUE pose.

Images are 224 x 224 RGB uint8 (channel order R, G, B).

Intrinsics (both cameras): pinhole, no distortion, HFOV = VFOV = 90 deg, so
fx = fy = 112 px and cx = cy = 111.5 px. Pixel centres are at integer coordinates
(OpenCV convention), so the optical axis hits the middle of the image exactly; pixel
(u, v) has column u, row v.

Camera frame: optical convention, x right, y down (in the image), z along the optical axis.

Mounting (extrinsics, camera -> body rotation R_body_cam, body x forward, y right, z down;
both cameras sit at the body origin, t_body_m = 0):
  front: looks forward, pitched down 25 deg; image right = body right.
  down:  looks straight down (nadir); image right = body right, image top = body forward.

Pose input is the vehicle's NED position (m, relative to home; z down, altitude = -z) and
its attitude quaternion (w, x, y, z) body -> NED, as in sim/state.py.

Rendering: the flat ground z = 0 is a homography of a per-world procedural texture
(0.5 m/px, cached per world) warped with cv2.warpPerspective; sky and a thin haze band are
half-planes above the horizon. Objects, buildings and trees are boxes drawn far-to-near
(painter's order) with cv2.fillConvexPoly: top faces carry the exact colour, sides are darker.
Faces crossing the near plane are clipped in 3-D before projection, so boxes behind or
straddling the camera never produce garbage; boxes outside the frustum are culled.
A label image (0 = ground/sky, i + 1 = CameraRig.boxes[i]) can be rendered alongside, which
tells exactly which object is visible where (occlusion included). A camera inside a box sees
none of that box's faces (no interior is modelled).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from sim.rotations import quat_from_euler, quat_to_matrix
from sim.world import Box, Road, World, WorldObject

IMAGE_SIZE = 224
HFOV_DEG = 90.0
FOCAL_PX = (IMAGE_SIZE / 2) / math.tan(math.radians(HFOV_DEG) / 2)  # 112
FRONT_PITCH_DEG = 25.0
NEAR_M = 0.05
TEXTURE_RES_M = 0.5
HAZE_DISTANCE_M = 1500.0  # ground farther than this (about) is drawn as haze
_GUARD_PX = 4.0 * IMAGE_SIZE  # polygons inside this band are projected without clipping
_SHIFT = 4  # fillConvexPoly fixed-point bits: sub-pixel accurate edges
_SUN_NE = (math.cos(math.radians(135.0)), math.sin(math.radians(135.0)))  # sun from the south-east


# Kept under the camera's names for its callers; the maths lives in sim/rotations.py.
quat_to_rot = quat_to_matrix
euler_to_quat = quat_from_euler


def _rot_y(angle: float) -> np.ndarray:
    c, s = math.cos(angle), math.sin(angle)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


# Columns are the camera axes (x right, y down, z optical) expressed in the body frame.
_FORWARD_BASE = np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
_DOWN_BASE = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


@dataclass(frozen=True)
class CameraModel:
    """Intrinsics and mounting of one camera."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    R_body_cam: np.ndarray = field(repr=False)  # camera -> body rotation
    t_body_m: np.ndarray = field(repr=False)  # camera position in the body frame (m)

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def pose_ned(self, position_ned: np.ndarray, quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Camera centre in NED and camera -> NED rotation for a vehicle pose."""
        R_nb = quat_to_rot(quaternion)
        centre = np.asarray(position_ned, dtype=float) + R_nb @ self.t_body_m
        return centre, R_nb @ self.R_body_cam


def _model(name: str, R_body_cam: np.ndarray) -> CameraModel:
    c = (IMAGE_SIZE - 1) / 2.0
    return CameraModel(name, IMAGE_SIZE, IMAGE_SIZE, FOCAL_PX, FOCAL_PX, c, c, R_body_cam, np.zeros(3))


FRONT_CAMERA = _model("front", _rot_y(-math.radians(FRONT_PITCH_DEG)) @ _FORWARD_BASE)
DOWN_CAMERA = _model("down", _DOWN_BASE)
CAMERAS: dict[str, CameraModel] = {"front": FRONT_CAMERA, "down": DOWN_CAMERA}

# ---------------------------------------------------------------------------------------------
# Ground texture

# Per ground style: base and patch colours, road colour, sky colour (RGB).
_STYLE_COLOURS: dict[str, dict[str, tuple[int, int, int]]] = {
    "urban": dict(base=(128, 128, 124), alt=(150, 146, 138), road=(62, 62, 66), sky=(150, 190, 235)),
    "snowy": dict(base=(230, 234, 242), alt=(200, 208, 220), road=(150, 150, 156), sky=(200, 205, 215)),
    "meadow": dict(base=(95, 145, 65), alt=(135, 160, 80), road=(150, 120, 85), sky=(140, 185, 235)),
    "desert": dict(base=(214, 186, 138), alt=(190, 160, 115), road=(180, 155, 118), sky=(165, 200, 235)),
    "forest": dict(base=(55, 85, 45), alt=(80, 100, 55), road=(120, 100, 70), sky=(145, 185, 230)),
}


def _noise(rng: np.random.Generator, size: int, cell_px: int) -> np.ndarray:
    low = rng.standard_normal((size // cell_px + 2, size // cell_px + 2)).astype(np.float32)
    return cv2.resize(low, (size, size), interpolation=cv2.INTER_CUBIC)


@functools.lru_cache(maxsize=4)
def ground_texture(
    seed: int, style: str, extent_m: float, roads: tuple[Road, ...], res_m: float = TEXTURE_RES_M
) -> np.ndarray:
    """Procedural RGB texture of the ground over [-extent, extent]^2 (row 0 = north edge).

    Texture pixel (col, row) has its centre at east = col * res - extent, north = extent - row * res.
    """
    size = int(round(2 * extent_m / res_m))
    rng = np.random.default_rng([seed, 7])
    pal = _STYLE_COLOURS[style]
    # Large patches blend base and alt colours; fine grain adds texture the policy can see move.
    patch = 0.6 * _noise(rng, size, 160) + 0.4 * _noise(rng, size, 40)
    if style == "desert":
        # Dunes: warped stripes, computed at quarter resolution (they are smooth anyway).
        small = cv2.resize(patch, (size // 4, size // 4), interpolation=cv2.INTER_AREA)
        yy, xx = np.mgrid[0 : size // 4, 0 : size // 4].astype(np.float32)
        dunes = np.sin((xx * 0.7 + yy * 0.3) * (4 * res_m / 6.0) + 3.0 * small).astype(np.float32)
        patch = cv2.resize(dunes, (size, size), interpolation=cv2.INTER_LINEAR)
    mix = cv2.min(cv2.max(patch * 0.5 + 0.5, 0.0), 1.0)
    grain = _noise(rng, size, 4)
    amp = 6.0 if style != "snowy" else 3.0
    # Per channel base + (alt - base) * mix + grain, saturated to uint8 (cv2: much faster than numpy).
    channels = [
        cv2.addWeighted(mix, float(a - b), grain, amp, float(b), dtype=cv2.CV_8U)
        for b, a in zip(pal["base"], pal["alt"])
    ]
    tex = cv2.merge(channels)

    def px(n: float, e: float) -> tuple[int, int]:
        return int(round((e + extent_m) / res_m)), int(round((extent_m - n) / res_m))

    if style == "urban":
        # Plazas and parking lots: lighter and darker rectangles.
        for _ in range(60):
            n, e = rng.uniform(-extent_m, extent_m, 2)
            hl, hw = rng.uniform(10, 40, 2)
            g = int(rng.integers(95, 175))
            cv2.rectangle(tex, px(n + hl, e - hw), px(n - hl, e + hw), (g, g, g - 4), -1)
    road_rgb = pal["road"]
    for rd in roads:
        thick = max(1, int(round(rd.width / res_m)))
        if style == "urban":
            cv2.line(tex, px(rd.north0, rd.east0), px(rd.north1, rd.east1), (170, 168, 160), thick + 6)
        cv2.line(tex, px(rd.north0, rd.east0), px(rd.north1, rd.east1), road_rgb, thick)
        if style == "urban":
            # Dashed centre line: 3 m dashes every 9 m.
            length = math.hypot(rd.north1 - rd.north0, rd.east1 - rd.east0)
            dn, de = (rd.north1 - rd.north0) / length, (rd.east1 - rd.east0) / length
            for s in np.arange(0.0, length - 3.0, 9.0):
                a = (rd.north0 + dn * s, rd.east0 + de * s)
                b = (a[0] + dn * 3.0, a[1] + de * 3.0)
                cv2.line(tex, px(*a), px(*b), (225, 225, 215), 1)
    tex.setflags(write=False)
    return tex


# ---------------------------------------------------------------------------------------------
# Geometry helpers

# Corners: bottom 0..3 then top 4..7; (sx, sy) = (+,+), (+,-), (-,-), (-,+).
_CORNER_SIGNS = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]] * 2, dtype=float)
# Faces: top, +x, -x, +y, -y (cyclic vertex order).
_FACES = np.array([[4, 5, 6, 7], [0, 1, 5, 4], [2, 3, 7, 6], [3, 0, 4, 7], [1, 2, 6, 5]])


def _clip_polygon(poly: list[np.ndarray], plane: np.ndarray) -> list[np.ndarray]:
    """Sutherland-Hodgman: keep the part of a convex polygon where plane . (x, y, z, 1) >= 0."""
    out: list[np.ndarray] = []
    n = len(poly)
    for i in range(n):
        a, b = poly[i], poly[(i + 1) % n]
        da = float(plane[:3] @ a + plane[3])
        db = float(plane[:3] @ b + plane[3])
        if da >= 0:
            out.append(a)
        if (da >= 0) != (db >= 0):
            t = da / (da - db)
            out.append(a + t * (b - a))
    return out


def _clip_halfplane_2d(
    poly: list[tuple[float, float]], a: float, b: float, c: float
) -> list[tuple[float, float]]:
    """Keep the part of a 2-D polygon where a * u + b * v + c >= 0."""
    out: list[tuple[float, float]] = []
    n = len(poly)
    for i in range(n):
        p, q = poly[i], poly[(i + 1) % n]
        dp = a * p[0] + b * p[1] + c
        dq = a * q[0] + b * q[1] + c
        if dp >= 0:
            out.append(p)
        if (dp >= 0) != (dq >= 0):
            t = dp / (dp - dq)
            out.append((p[0] + t * (q[0] - p[0]), p[1] + t * (q[1] - p[1])))
    return out


def _to_fixed(pts: np.ndarray) -> np.ndarray:
    return np.round(pts * (1 << _SHIFT)).astype(np.int32)


@dataclass
class _BoxArrays:
    """All boxes of a world as arrays, precomputed once per world."""

    corners: np.ndarray  # (N, 8, 3) NED
    centre: np.ndarray  # (N, 3) NED, box centroid
    radius: np.ndarray  # (N,) bounding sphere
    yaw_cs: np.ndarray  # (N, 2) cos, sin of yaw
    half: np.ndarray  # (N, 2) half length, half width
    height: np.ndarray  # (N,)
    face_rgb: np.ndarray  # (N, 5, 3) per-face colour


def _box_arrays(boxes: list[WorldObject | Box]) -> _BoxArrays:
    n = len(boxes)
    corners = np.zeros((n, 8, 3))
    centre = np.zeros((n, 3))
    radius = np.zeros(n)
    yaw_cs = np.zeros((n, 2))
    half = np.zeros((n, 2))
    height = np.zeros(n)
    face_rgb = np.zeros((n, 5, 3))
    for i, b in enumerate(boxes):
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        hl, hw = b.length / 2, b.width / 2
        lx = _CORNER_SIGNS[:, 0] * hl
        ly = _CORNER_SIGNS[:, 1] * hw
        corners[i, :, 0] = b.north + lx * c - ly * s
        corners[i, :, 1] = b.east + lx * s + ly * c
        corners[i, 4:, 2] = -b.height
        centre[i] = (b.north, b.east, -b.height / 2)
        radius[i] = 0.5 * math.sqrt(b.length**2 + b.width**2 + b.height**2)
        yaw_cs[i] = (c, s)
        half[i] = (hl, hw)
        height[i] = b.height
        rgb = np.asarray(b.rgb, dtype=float)
        face_rgb[i, 0] = rgb
        # Side normals (+x, -x, +y, -y) in NE; sides facing the sun are less dark.
        normals = [(c, s), (-c, -s), (-s, c), (s, -c)]
        for k, (nn, ne) in enumerate(normals):
            lit = max(0.0, nn * _SUN_NE[0] + ne * _SUN_NE[1])
            face_rgb[i, k + 1] = rgb * (0.55 + 0.25 * lit)
    return _BoxArrays(corners, centre, radius, yaw_cs, half, height, np.round(face_rgb))


def random_ground_tint(rng: np.random.Generator) -> tuple[float, float, float]:
    """Per-channel ground gains for CameraRig(ground_tint=...): an overall brightness times a colour
    cast (other soil, light and season colours), as training data is randomised."""
    r, g, b = (float(x) for x in rng.uniform(0.8, 1.2) * rng.uniform(0.78, 1.22, 3))
    return r, g, b


class CameraRig:
    """Front and down cameras rendering one world; per-world precomputation is done once here.

    boxes lists everything drawn: world.objects first (so label i + 1 is world.objects[i]),
    then buildings, then trees.
    """

    def __init__(self, world: World, cameras: dict[str, CameraModel] | None = None,
                 ground_tint: tuple[float, float, float] | None = None) -> None:
        """ground_tint: per-channel gains on the ground texture (domain randomisation for training
        data: the same layouts under other soil, light and season colours); None = the style's own."""
        self.world = world
        self.cameras = dict(CAMERAS if cameras is None else cameras)
        self.boxes: list[WorldObject | Box] = [*world.objects, *world.buildings, *world.trees]
        self.n_objects = len(world.objects)
        self.target_label = 0
        for i, obj in enumerate(world.objects):
            if obj.is_target:
                self.target_label = i + 1
        self._arrays = _box_arrays(self.boxes)
        self._texture = ground_texture(world.seed, world.ground_style, world.extent_m, world.roads)
        pal = _STYLE_COLOURS[world.ground_style]
        base = np.asarray(pal["base"], float)
        if ground_tint is not None:
            gains = np.asarray(ground_tint, np.float32).reshape(1, 1, 3)
            self._texture = cv2.multiply(self._texture, gains, dtype=cv2.CV_8U)  # saturates at 255
            base = np.minimum(base * gains.reshape(3), 255.0)
        self._sky = tuple(int(c) for c in pal["sky"])
        haze = 0.6 * np.asarray(pal["sky"], float) + 0.4 * base
        self._haze = tuple(int(c) for c in haze)
        e = world.extent_m
        k = 1.0 / TEXTURE_RES_M
        # (north, east, 1) -> texture (col, row, 1); see ground_texture.
        self._T = np.array([[0.0, k, e * k], [-k, 0.0, e * k], [0.0, 0.0, 1.0]])

    # -- projection ---------------------------------------------------------------------------

    def project_points(
        self, points_ned: np.ndarray, position_ned: np.ndarray, quaternion: np.ndarray, which: str
    ) -> np.ndarray:
        """Pixel coordinates (N, 2) of NED points; NaN rows for points behind the camera or
        outside the image. Occlusion is not considered."""
        cam = self.cameras[which]
        centre, R_nc = cam.pose_ned(position_ned, quaternion)
        p = (np.atleast_2d(np.asarray(points_ned, dtype=float)) - centre) @ R_nc
        out = np.full((p.shape[0], 2), np.nan)
        z = p[:, 2]
        ok = z > NEAR_M
        u = cam.fx * p[ok, 0] / z[ok] + cam.cx
        v = cam.fy * p[ok, 1] / z[ok] + cam.cy
        out[ok] = np.stack([u, v], axis=1)
        u_ok = (out[:, 0] >= -0.5) & (out[:, 0] <= cam.width - 0.5)
        inside = u_ok & (out[:, 1] >= -0.5) & (out[:, 1] <= cam.height - 0.5)
        out[~inside] = np.nan
        return out

    def project(
        self, point_ned: np.ndarray, position_ned: np.ndarray, quaternion: np.ndarray, which: str
    ) -> tuple[float, float] | None:
        """Pixel (u, v) of one NED point in camera `which`, or None if behind or out of frame."""
        uv = self.project_points(np.asarray(point_ned, dtype=float)[None], position_ned, quaternion, which)[0]
        if np.isnan(uv[0]):
            return None
        return float(uv[0]), float(uv[1])

    # -- rendering ----------------------------------------------------------------------------

    def render(self, position_ned: np.ndarray, quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(front, down) images, 224 x 224 x 3 RGB uint8, from the vehicle's true pose."""
        front = self.render_view("front", position_ned, quaternion)[0]
        down = self.render_view("down", position_ned, quaternion)[0]
        return front, down

    def target_visible_pixels(self, position_ned: np.ndarray, quaternion: np.ndarray) -> tuple[int, int]:
        """Number of target pixels actually visible (occlusion included) in (front, down)."""
        front, down = self.target_masks(position_ned, quaternion)
        return int(np.count_nonzero(front)), int(np.count_nonzero(down))

    def target_masks(self, position_ned: np.ndarray, quaternion: np.ndarray,
                     labels: tuple[np.ndarray, np.ndarray] | None = None) -> tuple[np.ndarray, np.ndarray]:
        """(front, down) boolean images, True where the target is visible (occlusion included);
        ``labels`` (from label_images at the same pose) saves rendering them again."""
        if self.target_label == 0:
            return tuple(np.zeros((self.cameras[w].height, self.cameras[w].width), bool)  # type: ignore[return-value]
                         for w in ("front", "down"))
        front, down = labels if labels is not None else self.label_images(position_ned, quaternion)
        return front == self.target_label, down == self.target_label

    def label_images(self, position_ned: np.ndarray, quaternion: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(front, down) uint16 label images: 0 = ground/sky, i + 1 = self.boxes[i] (occlusion included)."""
        front = self.render_view("front", position_ned, quaternion, labels=True)[1]
        down = self.render_view("down", position_ned, quaternion, labels=True)[1]
        assert front is not None and down is not None
        return front, down

    def render_view(
        self, which: str, position_ned: np.ndarray, quaternion: np.ndarray, labels: bool = False
    ) -> tuple[np.ndarray, np.ndarray | None]:
        """One camera's image, and with labels=True a uint16 label image (i + 1 = self.boxes[i])."""
        cam = self.cameras[which]
        centre, R_nc = cam.pose_ned(position_ned, quaternion)
        img = self._ground(cam, centre, R_nc)
        lab = np.zeros((cam.height, cam.width), np.uint16) if labels else None
        self._draw_boxes(cam, centre, R_nc, img, lab)
        return img, lab

    def _ground(self, cam: CameraModel, centre: np.ndarray, R_nc: np.ndarray) -> np.ndarray:
        # Below ground the plane maths breaks down; clamp so a crashed vehicle still renders.
        alt = max(-float(centre[2]), 0.05)
        Kinv = np.linalg.inv(cam.K)
        A = R_nc @ Kinv  # pixel -> NED ray direction
        M = np.array([[alt, 0.0, centre[0]], [0.0, alt, centre[1]], [0.0, 0.0, 1.0]])
        H = self._T @ M @ A  # image pixel -> texture pixel
        img = cv2.warpPerspective(
            self._texture,
            H,
            (cam.width, cam.height),
            flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_WRAP,
        )
        # Ray z component d_z = a u + b v + c; the horizon is d_z = 0.
        a, b, c = A[2, 0], A[2, 1], A[2, 2]
        w, h = cam.width - 0.5, cam.height - 0.5
        rect = [(-0.5, -0.5), (w, -0.5), (w, h), (-0.5, h)]
        haze_k = (alt / HAZE_DISTANCE_M) * 1.2
        for k, colour in ((haze_k, self._haze), (0.0, self._sky)):
            poly = _clip_halfplane_2d(rect, -a, -b, -c + k)
            if len(poly) >= 3:
                cv2.fillConvexPoly(img, _to_fixed(np.asarray(poly)), colour, cv2.LINE_8, _SHIFT)
        return img

    def _draw_boxes(
        self, cam: CameraModel, centre: np.ndarray, R_nc: np.ndarray, img: np.ndarray, lab: np.ndarray | None
    ) -> None:
        arr = self._arrays
        if len(arr.radius) == 0:
            return
        # Frustum culling with bounding spheres (planes through the camera centre).
        cc = (arr.centre - centre) @ R_nc
        r = arr.radius
        tx = (cam.width / 2) / cam.fx  # tan of half FOV
        ty = (cam.height / 2) / cam.fy
        nx, ny = 1.0 / math.sqrt(1 + tx * tx), 1.0 / math.sqrt(1 + ty * ty)
        keep = (cc[:, 2] > NEAR_M - r)
        keep &= (cc[:, 0] - tx * cc[:, 2]) * nx < r
        keep &= (-cc[:, 0] - tx * cc[:, 2]) * nx < r
        keep &= (cc[:, 1] - ty * cc[:, 2]) * ny < r
        keep &= (-cc[:, 1] - ty * cc[:, 2]) * ny < r
        idx = np.nonzero(keep)[0]
        if len(idx) == 0:
            return

        # Which faces look at the camera: compare the camera position in each box's frame.
        rel = centre[None, :2] - arr.centre[idx, :2]
        cs = arr.yaw_cs[idx]
        lx = rel[:, 0] * cs[:, 0] + rel[:, 1] * cs[:, 1]
        ly = -rel[:, 0] * cs[:, 1] + rel[:, 1] * cs[:, 0]
        hl, hw = arr.half[idx, 0], arr.half[idx, 1]
        cam_up = -centre[2]
        vis = np.stack([cam_up > arr.height[idx], lx > hl, lx < -hl, ly > hw, ly < -hw], axis=1)

        # Painter's order: farthest first, by distance to the closest point of each box.
        dx = np.maximum(np.abs(lx) - hl, 0.0)
        dy = np.maximum(np.abs(ly) - hw, 0.0)
        dz = np.maximum(cam_up - arr.height[idx], 0.0) + np.maximum(-cam_up, 0.0)
        dist = np.sqrt(dx * dx + dy * dy + dz * dz)
        order = np.argsort(-dist, kind="stable")

        pc = (arr.corners[idx] - centre) @ R_nc  # (M, 8, 3) camera frame
        z = pc[..., 2]
        zs = np.where(z > NEAR_M, z, 1.0)
        uv = np.stack([cam.fx * pc[..., 0] / zs + cam.cx, cam.fy * pc[..., 1] / zs + cam.cy], axis=-1)
        lim_lo, lim_hi = -_GUARD_PX, cam.width + _GUARD_PX
        easy = np.all(z > NEAR_M, axis=1) & np.all((uv > lim_lo) & (uv < lim_hi), axis=(1, 2))
        uvi = _to_fixed(np.clip(uv, lim_lo, lim_hi))
        rgb = arr.face_rgb[idx].tolist()

        # Clip planes for hard boxes: near plane and a guard band around the image.
        gx0, gx1 = (lim_lo - cam.cx) / cam.fx, (lim_hi - cam.cx) / cam.fx
        gy0, gy1 = (lim_lo - cam.cy) / cam.fy, (lim_hi - cam.cy) / cam.fy
        planes = (
            np.array([0.0, 0.0, 1.0, -NEAR_M]),
            np.array([1.0, 0.0, -gx0, 0.0]),
            np.array([-1.0, 0.0, gx1, 0.0]),
            np.array([0.0, 1.0, -gy0, 0.0]),
            np.array([0.0, -1.0, gy1, 0.0]),
        )
        for j in order:
            label = int(idx[j]) + 1
            for f in np.nonzero(vis[j])[0]:
                colour = rgb[j][f]
                if easy[j]:
                    pts = uvi[j, _FACES[f]]
                else:
                    poly = [pc[j, k] for k in _FACES[f]]
                    for plane in planes:
                        poly = _clip_polygon(poly, plane)
                        if len(poly) < 3:
                            break
                    if len(poly) < 3:
                        continue
                    p = np.asarray(poly)
                    u = cam.fx * p[:, 0] / p[:, 2] + cam.cx
                    v = cam.fy * p[:, 1] / p[:, 2] + cam.cy
                    pts = _to_fixed(np.stack([u, v], axis=1))
                cv2.fillConvexPoly(img, pts, colour, cv2.LINE_8, _SHIFT)
                if lab is not None:
                    cv2.fillConvexPoly(lab, pts, label, cv2.LINE_8, _SHIFT)
