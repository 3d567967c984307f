"""Camera stub: projection, visibility, occlusion, clipping and speed."""

import math

import numpy as np
import pytest

from sim.camera import (
    DOWN_CAMERA,
    FOCAL_PX,
    FRONT_CAMERA,
    FRONT_PITCH_DEG,
    IMAGE_SIZE,
    CameraRig,
    euler_to_quat,
    quat_to_rot,
)
from sim.camera_bench import bench_camera
from sim.world import COLOURS, Box, World, WorldObject, generate_world

RED = np.array(COLOURS["red"])
GREY = (150, 150, 150)
LEVEL = euler_to_quat(0.0, 0.0, 0.0)


def _world(truck_ne=(60.0, 0.0), buildings=()):
    truck = WorldObject("truck", "red", truck_ne[0], truck_ne[1], 0.4, 8.5, 2.5, 3.4, True)
    n, e = truck_ne
    return World(1, "meadow", "truck", "red", n, e, True, (truck,), buildings=tuple(buildings))


def _red_pixels(img):
    r, g, b = (img[..., i].astype(int) for i in range(3))
    return int(np.count_nonzero((r > 150) & (g < 80) & (b < 80)))


def _top_centre(world):
    t = world.target
    return np.array([t.north, t.east, -t.height])


def test_intrinsics_and_mounting():
    assert FOCAL_PX == pytest.approx(112.0)
    assert FRONT_CAMERA.cx == DOWN_CAMERA.cy == pytest.approx(111.5)
    # Optical axes in the body frame: front pitched down 25 deg, down along body z.
    p = math.radians(FRONT_PITCH_DEG)
    np.testing.assert_allclose(FRONT_CAMERA.R_body_cam[:, 2], [math.cos(p), 0.0, math.sin(p)], atol=1e-12)
    np.testing.assert_allclose(DOWN_CAMERA.R_body_cam[:, 2], [0.0, 0.0, 1.0], atol=1e-12)
    for cam in (FRONT_CAMERA, DOWN_CAMERA):
        assert np.linalg.det(cam.R_body_cam) == pytest.approx(1.0)
        # Image right = body right.
        np.testing.assert_allclose(cam.R_body_cam[:, 0], [0.0, 1.0, 0.0], atol=1e-12)


def test_quaternion_convention():
    # Yaw 90 deg: body x (forward) points east in NED.
    fwd = quat_to_rot(euler_to_quat(0, 0, math.pi / 2)) @ [1, 0, 0]
    np.testing.assert_allclose(fwd, [0, 1, 0], atol=1e-12)
    # Pitch up 30 deg: forward points up, i.e. negative NED z.
    fwd = quat_to_rot(euler_to_quat(0, math.radians(30), 0)) @ [1, 0, 0]
    assert fwd[2] == pytest.approx(-0.5)


@pytest.mark.parametrize("yaw", [0.0, 1.0, -2.5])
def test_down_camera_above_red_truck_sees_red_at_centre(yaw):
    w = _world()
    rig = CameraRig(w)
    pos = np.array([w.target.north, w.target.east, -25.0])
    q = euler_to_quat(0.0, 0.0, yaw)
    uv = rig.project(_top_centre(w), pos, q, "down")
    assert uv == pytest.approx((111.5, 111.5), abs=1e-6)
    _, down = rig.render(pos, q)
    assert down.shape == (IMAGE_SIZE, IMAGE_SIZE, 3) and down.dtype == np.uint8
    np.testing.assert_array_equal(down[111:113, 111:113].reshape(-1, 3), np.tile(RED, (4, 1)))
    # Far from the centre there is meadow, not truck.
    assert _red_pixels(down[:40]) == 0


def test_down_camera_forward_is_image_top():
    w = _world(truck_ne=(70.0, 0.0))
    rig = CameraRig(w)
    # Truck 10 m ahead of a vehicle facing north at 25 m: projects above the image centre.
    u, v = rig.project(_top_centre(w), np.array([60.0, 0.0, -25.0]), LEVEL, "down")
    assert u == pytest.approx(111.5) and v == pytest.approx(111.5 - FOCAL_PX * 10 / (25 - w.target.height))


def test_front_camera_sees_truck_at_projected_pixel():
    w = _world(truck_ne=(60.0, 20.0))
    rig = CameraRig(w)
    pos = np.array([0.0, 0.0, -25.0])
    q = euler_to_quat(0.0, 0.0, math.atan2(20.0, 60.0) + 0.2)  # target left of centre
    uv = rig.project(_top_centre(w), pos, q, "front")
    assert uv is not None and uv[0] < 100
    front, _ = rig.render(pos, q)
    u, v = int(round(uv[0])), int(round(uv[1]))
    px = front[v, u].astype(int)
    assert np.abs(px - RED).max() < 60  # top face red (sides are darker red)
    assert _red_pixels(front) > 5
    assert rig.target_visible_pixels(pos, q)[0] > 5


def test_front_camera_centre_ray_hits_ground_at_pitch():
    # A truck straight ahead at alt / tan(25 deg) sits at the image centre.
    d = 25.0 / math.tan(math.radians(FRONT_PITCH_DEG))
    w = _world(truck_ne=(d, 0.0))
    rig = CameraRig(w)
    pos = np.array([0.0, 0.0, -25.0])
    u, v = rig.project(np.array([d, 0.0, 0.0]), pos, LEVEL, "front")
    assert (u, v) == pytest.approx((111.5, 111.5), abs=1e-6)
    front, _ = rig.render(pos, LEVEL)
    assert _red_pixels(front[100:124, 100:124]) > 20


def test_object_behind_camera_is_not_visible():
    w = _world(truck_ne=(-40.0, 0.0))
    rig = CameraRig(w)
    pos = np.array([0.0, 0.0, -25.0])
    assert rig.project(_top_centre(w), pos, LEVEL, "front") is None
    front, down = rig.render(pos, LEVEL)
    assert _red_pixels(front) == 0 and _red_pixels(down) == 0
    assert rig.target_visible_pixels(pos, LEVEL) == (0, 0)
    # Turning around brings it into view, so the check above was meaningful.
    back = euler_to_quat(0.0, 0.0, math.pi)
    assert _red_pixels(rig.render(pos, back)[0]) > 5


def test_target_out_of_frame_is_not_visible():
    w = _world(truck_ne=(0.0, 100.0))
    rig = CameraRig(w)
    pos = np.array([0.0, 0.0, -25.0])
    assert rig.project(_top_centre(w), pos, LEVEL, "front") is None  # 90 deg to the right
    assert rig.project(_top_centre(w), pos, LEVEL, "down") is None
    front, down = rig.render(pos, LEVEL)
    assert _red_pixels(front) == 0 and _red_pixels(down) == 0
    assert rig.target_visible_pixels(pos, LEVEL) == (0, 0)
    east = euler_to_quat(0.0, 0.0, math.pi / 2)
    assert rig.target_visible_pixels(pos, east)[0] > 0


def test_building_occludes_target():
    building = Box("building", 30.0, 0.0, 0.0, 10.0, 30.0, 18.0, GREY)
    pos = np.array([0.0, 0.0, -10.0])
    plain = CameraRig(_world(truck_ne=(60.0, 0.0)))
    blocked = CameraRig(_world(truck_ne=(60.0, 0.0), buildings=[building]))
    assert _red_pixels(plain.render(pos, LEVEL)[0]) > 5
    front, _ = blocked.render(pos, LEVEL)
    assert _red_pixels(front) == 0
    assert blocked.target_visible_pixels(pos, LEVEL) == (0, 0)
    # The projection helper ignores occlusion by design: the point is still in frame.
    assert blocked.project(_top_centre(blocked.world), pos, LEVEL, "front") is not None
    # Seen from high above, the truck shows again over the building.
    assert blocked.target_visible_pixels(np.array([0.0, 0.0, -120.0]), LEVEL)[0] > 0


def test_box_straddling_near_plane_is_clipped_cleanly():
    # Camera 5 m above a long roof that extends far behind it; roof edge 4 m ahead.
    roof = Box("building", -18.0, 0.0, 0.0, 44.0, 40.0, 10.0, GREY)
    rig = CameraRig(_world(truck_ne=(60.0, 0.0), buildings=[roof]))
    pos = np.array([0.0, 0.0, -15.0])
    front, down = rig.render(pos, LEVEL)
    # Down camera: roof below, except the strip beyond the roof edge (rows < ~22).
    np.testing.assert_array_equal(down[60:].reshape(-1, 3).max(axis=0), GREY)
    np.testing.assert_array_equal(down[60:].reshape(-1, 3).min(axis=0), GREY)
    assert not np.all(down[:15] == GREY)
    # Front camera: roof only in the bottom rows; the horizon row and above are not roof.
    assert np.all(front[-3:] == GREY)
    assert not np.any(np.all(front[:40] == GREY, axis=-1))
    # Facing a wall 1 m away (the wall straddles every frustum plane): all wall.
    q = euler_to_quat(0.0, 0.0, math.pi)
    wall, _ = rig.render(np.array([5.0, 0.0, -5.0]), q)
    assert len(np.unique(wall.reshape(-1, 3), axis=0)) == 1


def test_sky_above_horizon():
    rig = CameraRig(_world())
    front, _ = rig.render(np.array([0.0, 0.0, -25.0]), LEVEL)
    # Horizon at v = cy - f tan(25 deg) ~ 59: top rows are sky (one colour), bottom rows ground.
    assert len(np.unique(front[:50].reshape(-1, 3), axis=0)) == 1
    assert len(np.unique(front[-50:].reshape(-1, 3), axis=0)) > 10
    # Rolled 90 deg, the horizon is vertical: left and right halves differ.
    rolled, _ = rig.render(np.array([0.0, 0.0, -25.0]), euler_to_quat(math.pi / 2, 0.0, 0.0))
    left = len(np.unique(rolled[:, :40].reshape(-1, 3), axis=0))
    right = len(np.unique(rolled[:, -40:].reshape(-1, 3), axis=0))
    assert min(left, right) == 1 and max(left, right) > 10


def test_project_points_marks_invisible_rows_nan():
    rig = CameraRig(_world())
    pts = np.array([[50.0, 0.0, 0.0], [-50.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    uv = rig.project_points(pts, np.array([0.0, 0.0, -25.0]), LEVEL, "front")
    assert not np.isnan(uv[0]).any() and np.isnan(uv[1]).all() and np.isnan(uv[2]).all()


def test_render_is_deterministic_and_full_world_renders():
    w = generate_world(2, "urban", "truck", "red", 150.0, 0.0)
    rig = CameraRig(w)
    pos, q = np.array([100.0, 0.0, -25.0]), LEVEL
    a, b = rig.render(pos, q), CameraRig(w).render(pos, q)
    np.testing.assert_array_equal(a[0], b[0])
    np.testing.assert_array_equal(a[1], b[1])
    assert rig.target_visible_pixels(pos, q)[0] > 0  # target 50 m ahead, nothing taller in between


def test_bench_camera_reports_fps():
    r = bench_camera(n_frames=40, ground_style="meadow")
    assert r["front_fps"] > 20 and r["down_fps"] > 20 and r["both_fps"] > 10


def test_the_onboard_calibration_is_the_stub_the_simulator_renders():
    # onboard code projects through flightapp.common.camera_model, never through sim.camera: the two must
    # describe the same cameras exactly, or every ground fix is off
    from flightapp.common import camera_model as onboard
    from sim import camera as stub

    for ours, theirs in ((onboard.FRONT_CAMERA, stub.FRONT_CAMERA), (onboard.DOWN_CAMERA, stub.DOWN_CAMERA)):
        assert (ours.name, ours.width, ours.height) == (theirs.name, theirs.width, theirs.height)
        assert (ours.fx, ours.fy, ours.cx, ours.cy) == (theirs.fx, theirs.fy, theirs.cx, theirs.cy)
        assert np.array_equal(ours.R_body_cam, theirs.R_body_cam)
