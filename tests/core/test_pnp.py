"""Tests of freecap_core.pnp: robust PnP on body-like points with outliers, and degenerate input."""

from __future__ import annotations

import numpy as np

from freecap_core.camera import CameraPose
from freecap_core.geometry import project_pinhole
from freecap_core.pnp import refine_gn, refine_lm, reprojection_errors, solve_pnp_robust, solve_sqpnp

K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])


def _people(rng, n_people=4, joints=15):
    """Body-sized point clouds (0.5 x 0.4 x 1.7 m) of several people 6-14 m in front of a camera."""
    centres = np.c_[rng.uniform(-3, 3, n_people), rng.uniform(-1, 1, n_people), rng.uniform(6, 14, n_people)]
    pts = centres[:, None] + rng.uniform([-0.25, -0.85, -0.2], [0.25, 0.85, 0.2], (n_people, joints, 3))
    return pts.reshape(-1, 3)


def _pose(rng):
    c = rng.uniform([-5, -5, 0], [5, 5, 2])
    return CameraPose.look_at(c + [0, -10, 0], c + rng.normal(0, 0.5, 3))


def test_robust_pnp_with_outliers_recovers_pose():
    # 60 points of 4 people, 2 px noise, 12% gross outliers (shifted 30-80 px): the measured facts
    # (notes/pnp.md) say RANSAC + LM stays at ~10 cm; over seeds 0-9 the centre error here was
    # 1-6 cm (one seed 21 cm: people on one side of the image) and the rotation 0.04-0.64 deg.
    for seed in range(10):
        rng = np.random.default_rng(seed)
        pose = _pose(rng)
        Xc = _people(rng)
        X = (Xc - pose.t_cam_from_world) @ pose.R_cam_from_world  # camera -> world
        x = project_pinhole(X, pose.R_cam_from_world, pose.t_cam_from_world, K) + rng.normal(0, 2.0, (len(X), 2))
        out = rng.random(len(X)) < 0.12
        x[out] += rng.uniform(30, 80, (out.sum(), 2)) * rng.choice([-1, 1], (out.sum(), 2))
        res = solve_pnp_robust(X, x, K, threshold_px=8.0)
        assert res.ok, res.reason
        c = -res.R_cam_from_world.T @ res.t_cam_from_world
        assert np.linalg.norm(c - pose.center_world) < 0.3
        dR = res.R_cam_from_world @ pose.R_cam_from_world.T
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 1.0
        # outliers are rejected: at most a few of them (those shifted little) count as inliers
        assert res.inliers[out].mean() < 0.2 and res.inliers[~out].mean() > 0.95
        assert res.median_err_px < 3.5


def test_refine_from_initial_guess_and_sqpnp_on_clean_points():
    rng = np.random.default_rng(3)
    pose = _pose(rng)
    X = (_people(rng, 2) - pose.t_cam_from_world) @ pose.R_cam_from_world
    x = project_pinhole(X, pose.R_cam_from_world, pose.t_cam_from_world, K)
    R, t = solve_sqpnp(X, x, K)
    assert np.allclose(R, pose.R_cam_from_world, atol=1e-6) and np.allclose(t, pose.t_cam_from_world, atol=1e-4)
    # LM from a pose off by 2 degrees and 30 cm converges to the truth on noiseless points
    from scipy.spatial.transform import Rotation

    R0 = Rotation.from_rotvec([0.02, -0.03, 0.01]).as_matrix() @ pose.R_cam_from_world
    R1, t1 = refine_lm(X, x, K, R0, pose.t_cam_from_world + [0.3, -0.2, 0.1])
    assert reprojection_errors(X, x, K, R1, t1).max() < 1e-3  # px; LM stops at its tolerance (~1e-5 px seen)
    res = solve_pnp_robust(X, x, K, init=(R0, pose.t_cam_from_world + 0.1))
    assert res.ok and res.num_inliers == len(X)


def test_degenerate_input_gives_reason_not_exception():
    rng = np.random.default_rng(0)
    X = rng.uniform(-1, 1, (4, 3)) + [0, 0, 8]
    x = project_pinhole(X, np.eye(3), np.zeros(3), K)
    res = solve_pnp_robust(X, x, K)
    assert not res.ok and "4 points, PnP needs 6" in res.reason
    assert solve_sqpnp(X, x, K) is None
    # NaN points are dropped, not propagated
    X8 = rng.uniform(-1, 1, (8, 3)) + [0, 0, 8]
    x8 = project_pinhole(X8, np.eye(3), np.zeros(3), K)
    x8[:3] = np.nan
    res = solve_pnp_robust(X8, x8, K)
    assert not res.ok and "5 points" in res.reason
    # strided (non-contiguous) input is fine
    X20 = rng.uniform(-1, 1, (40, 3)) + [0, 0, 8]
    x20 = project_pinhole(X20, np.eye(3), np.zeros(3), K)
    assert solve_pnp_robust(X20[::2], x20[::2], K).ok
    # all points at the same place: no pose, no exception
    res = solve_pnp_robust(np.ones((10, 3)), np.ones((10, 2)), K)
    assert not res.ok or np.isfinite(res.median_err_px)


def test_gauss_newton_refinement_matches_the_lm_from_a_tracked_start_and_falls_back_when_far():
    from scipy.spatial.transform import Rotation

    rng = np.random.default_rng(5)
    pose = _pose(rng)
    X = (_people(rng, 5) - pose.t_cam_from_world) @ pose.R_cam_from_world
    x = project_pinhole(X, pose.R_cam_from_world, pose.t_cam_from_world, K) + rng.normal(0, 2.0, (len(X), 2))
    ref = refine_lm(X, x, K, pose.R_cam_from_world, pose.t_cam_from_world, iterations=50)
    # a tracked camera's prediction: 0.3 deg and 5 cm off. 2 Gauss-Newton steps land where the LM converges
    R0 = Rotation.from_rotvec([0.004, -0.003, 0.002]).as_matrix() @ pose.R_cam_from_world
    t0 = pose.t_cam_from_world + [0.05, -0.03, 0.04]
    R1, t1 = refine_gn(X, x, K, R0, t0, iterations=2)
    assert np.abs(t1 - ref[1]).max() < 1e-4 and np.abs(R1 - ref[0]).max() < 1e-6
    # from far off (30 deg, 3 m) the undamped steps are checked; the answer is never worse than the LM's
    Rf = Rotation.from_rotvec([0.5, 0.1, -0.2]).as_matrix() @ pose.R_cam_from_world
    tf = pose.t_cam_from_world + [3.0, -2.0, 1.0]
    gn = refine_gn(X, x, K, Rf, tf, iterations=4)
    lm = refine_lm(X, x, K, Rf, tf, iterations=4)
    assert gn is not None and lm is not None
    def err(p):
        return float(np.mean(reprojection_errors(X, x, K, *p) ** 2))
    assert err(gn) <= err(lm) * 1.0001
    # too few points or NaN-only input: None, never an exception
    assert refine_gn(X[:5], x[:5], K, R0, t0) is None
    assert refine_gn(np.full((8, 3), np.nan), x[:8], K, R0, t0) is None


def test_pose_focal_jacobian_matches_finite_differences():
    from freecap_core.geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix
    from freecap_core.pnp import pose_focal_jacobian

    rng = np.random.default_rng(0)
    pose = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    X = rng.uniform([-3, -3, 0], [3, 3, 2], (20, 3))
    K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
    uv, J = pose_focal_jacobian(X, R, t, K)
    assert np.allclose(uv, project_pinhole(X, R, t, K)) and J.shape == (40, 7)
    p = np.concatenate([opencv_matrix_to_rvec(R), t, [K[0, 0]]])

    def proj(q):
        Kq = K.copy()
        Kq[0, 0] = Kq[1, 1] = q[6]
        return project_pinhole(X, opencv_rvec_to_matrix(q[:3]), q[3:6], Kq).ravel()

    eps = np.array([1e-6] * 6 + [1e-3])
    num = np.stack([(proj(p + e) - proj(p - e)) / (2 * e[k]) for k, e in enumerate(np.diag(eps))], axis=1)
    assert np.allclose(J, num, rtol=1e-4, atol=1e-3)
