"""Pinhole cameras (freecap_core/camera.py) against OpenCV."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from helpers import center_error_m, random_rotations, rotation_error_deg

from freecap_core.camera import (
    CameraPose,
    Intrinsics,
    distort_normalized,
    project_points,
    visible_mask,
)
from freecap_core.errors import ShapeError
from freecap_core.geometry import project_pinhole_uv


def _scene(rng, n=200):
    """A random camera and world points in front of it (generated in the camera, mapped to the world)."""
    R = random_rotations(rng, 1)[0]
    c = rng.uniform(-10, 10, size=3)
    pose = CameraPose(R, -R @ c)
    pc = np.column_stack([rng.uniform(-3, 3, n), rng.uniform(-2, 2, n), rng.uniform(1.0, 30.0, n)])
    pw = (pc - pose.t_cam_from_world) @ R  # R^T (pc - t)
    return pose, pw, pc


@pytest.mark.parametrize("dist", [None, (0.0, 0.0, 0.0, 0.0), (-0.28, 0.07, 0.001, -0.0015, -0.008), (0.1, -0.02, 0.0, 0.0)])
def test_projection_matches_cv2(dist):
    rng = np.random.default_rng(0)
    intr = Intrinsics(1400.0, 1390.0, 955.5, 541.0, 1920, 1080, dist)
    for _ in range(3):
        pose, pw, _ = _scene(rng)
        uv, depth = project_points(pw, pose, intr)
        ref, _ = cv2.projectPoints(pw.reshape(-1, 1, 3), pose.rvec, pose.t_cam_from_world, intr.K,
                                   intr.dist_array if dist is not None else None)
        # OpenCV works in float64 too; 1e-6 px is float rounding over ~1e4 px magnitudes
        np.testing.assert_allclose(uv, ref.reshape(-1, 2), atol=1e-6)
        np.testing.assert_allclose(depth, pose.transform(pw)[:, 2], atol=1e-12)


def test_the_floor_batch_projection_matches_project_points():
    rng = np.random.default_rng(1)
    intr = Intrinsics(800.0, 800.0, 320.0, 240.0, 640, 480)
    poses = [_scene(rng)[0] for _ in range(4)]
    _, pw, _ = _scene(rng, 50)
    R = np.stack([p.R_cam_from_world for p in poses])
    t = np.stack([p.t_cam_from_world for p in poses])
    u, v = project_pinhole_uv(pw, R, t, intr.K)
    uv = np.stack([u, v], axis=-1)
    assert uv.shape == (4, 50, 2)
    for i, p in enumerate(poses):
        single, _ = project_points(pw, p, intr)
        np.testing.assert_allclose(uv[i], single, atol=1e-9, equal_nan=True)


def test_points_behind_the_camera_are_nan_and_invisible():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    pose = CameraPose(np.eye(3), np.zeros(3))
    pts = np.array([[0.0, 0.0, 2.0], [0.0, 0.0, -2.0], [0.0, 0.0, 0.0005], [10.0, 0.0, 2.0], [0.0, -1.0, 2.0]])
    uv, depth = project_points(pts, pose, intr)
    np.testing.assert_allclose(uv[0], [320.0, 240.0])
    assert np.all(np.isnan(uv[1])) and np.all(np.isnan(uv[2]))
    vis = visible_mask(uv, depth, intr)
    # 4th is at u = 2820 px, off the image; 5th is 1 m above the axis at 2 m -> 250 px up: v = -10 px
    assert uv[4, 1] == pytest.approx(-10.0)
    assert vis.tolist() == [True, False, False, False, False]
    assert visible_mask(uv, depth, intr, margin_px=20.0).tolist() == [True, False, False, False, True]


def test_visibility_at_the_image_border():
    """Pixel centres run 0..W-1; the image covers [-0.5, W - 0.5] x [-0.5, H - 0.5]."""
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    uv = np.array([[-0.5, 0.0], [-0.51, 0.0], [639.5, 479.5], [639.6, 100.0], [100.0, 479.6]])
    depth = np.ones(5)
    assert visible_mask(uv, depth, intr).tolist() == [True, False, True, False, False]
    assert visible_mask(uv, depth, intr, margin_px=1.0).tolist() == [True] * 5


def test_look_at():
    intr = Intrinsics(1000.0, 1000.0, 640.0, 360.0, 1280, 720)
    c = np.array([6.0, -4.0, 1.5])
    target = np.array([0.0, 0.0, 0.2])
    pose = CameraPose.look_at(c, target)
    np.testing.assert_allclose(pose.center_world, c, atol=1e-12)
    np.testing.assert_allclose(pose.R_cam_from_world @ pose.R_cam_from_world.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(pose.R_cam_from_world) == pytest.approx(1.0)
    uv, depth = project_points(target, pose, intr)
    np.testing.assert_allclose(uv, [640.0, 360.0], atol=1e-9)  # target on the optical axis
    assert depth == pytest.approx(np.linalg.norm(target - c))
    # world up (+z) is image up (smaller v); the horizon stays level
    above, _ = project_points(target + [0, 0, 1.0], pose, intr)
    assert above[1] < 360.0 and above[0] == pytest.approx(640.0, abs=1e-6)
    # image right: from (6, -4) looking towards the origin, world point to the right of the
    # line of sight is on the side of -(x, y) x z, i.e. cross(forward, up)
    fwd = (target - c) / np.linalg.norm(target - c)
    right = np.cross(fwd, [0, 0, 1.0])
    uv_r, _ = project_points(target + right, pose, intr)
    assert uv_r[0] > 640.0
    # looking straight down still gives a valid rotation
    down = CameraPose.look_at([0, 0, 10.0], [0, 0, 0.0])
    assert np.linalg.det(down.R_cam_from_world) == pytest.approx(1.0)
    with pytest.raises(ShapeError, match="coincide"):
        CameraPose.look_at(c, c)


def test_pose_validation_and_rvec_round_trip():
    rng = np.random.default_rng(2)
    R = random_rotations(rng, 1)[0]
    t = rng.normal(size=3)
    pose = CameraPose(R, t)
    back = CameraPose.from_rvec_tvec(pose.rvec, pose.t_cam_from_world)
    assert rotation_error_deg(back.R_cam_from_world, R) < 1e-6
    assert center_error_m(back.R_cam_from_world, back.t_cam_from_world, R, t) < 1e-12
    rvec_cv, _ = cv2.Rodrigues(R)
    np.testing.assert_allclose(pose.rvec, rvec_cv.ravel(), atol=1e-9)
    np.testing.assert_allclose(pose.center_world, -R.T @ t)
    with pytest.raises(ShapeError, match="rotation"):
        CameraPose(np.diag([1.0, 1.0, -1.0]), np.zeros(3))  # a reflection
    with pytest.raises(ShapeError, match="rotation"):
        CameraPose(2 * np.eye(3))
    with pytest.raises(ShapeError, match="NaN"):
        CameraPose(np.eye(3), [0, np.nan, 0])
    with pytest.raises(ValueError):
        pose.R_cam_from_world[0, 0] = 5.0  # frozen arrays


def test_intrinsics_validation():
    intr = Intrinsics.from_K([[900, 0, 320], [0, 910, 240], [0, 0, 1]], 640, 480, dist=[0.1, 0.0, 0.0, 0.0])
    assert (intr.fx, intr.fy, intr.cx, intr.cy) == (900.0, 910.0, 320.0, 240.0)
    np.testing.assert_allclose(intr.dist_array, [0.1, 0, 0, 0, 0])
    g = Intrinsics.default_guess(640, 480)
    assert g.fx == pytest.approx(800.0) and (g.cx, g.cy) == (320.0, 240.0)
    assert g.with_focal(500.0).K[1, 1] == 500.0
    for bad in [dict(fx=0.0), dict(fy=-1.0), dict(fx=float("nan")), dict(width=0), dict(height=20000)]:
        kw = dict(fx=500.0, fy=500.0, cx=320.0, cy=240.0, width=640, height=480) | bad
        with pytest.raises(ShapeError):
            Intrinsics(**kw)
    with pytest.raises(ShapeError, match="distortion"):
        Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480, dist=(0.1, 0.2, 0.3))


def test_distortion_formula_by_hand():
    # k1 only: x_d = x (1 + k1 r^2); at (0.3, 0.4), r^2 = 0.25
    out = distort_normalized(np.array([0.3, 0.4]), np.array([0.2, 0, 0, 0, 0]))
    np.testing.assert_allclose(out, [0.3 * 1.05, 0.4 * 1.05])
    # p1 only: x_d = x + 2 p1 x y, y_d = y + p1 (r^2 + 2 y^2)
    out = distort_normalized(np.array([0.3, 0.4]), np.array([0, 0, 0.01, 0, 0]))
    np.testing.assert_allclose(out, [0.3 + 2 * 0.01 * 0.12, 0.4 + 0.01 * (0.25 + 0.32)])


def test_pose_does_not_freeze_the_callers_arrays():
    """CameraPose froze the caller's R and t in place (check_array does not copy); fixed with a copy."""
    R, t = np.eye(3), np.zeros(3)
    pose = CameraPose(R, t)
    R[0, 0] = 5.0  # the caller's arrays stay writable ...
    t[0] = 1.0
    assert pose.R_cam_from_world[0, 0] == 1.0 and pose.t_cam_from_world[0] == 0.0  # ... and the pose unchanged
