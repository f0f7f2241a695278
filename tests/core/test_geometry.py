"""The geometry floor (freecap_core/geometry.py) against scipy and OpenCV references.

Tolerances: 1e-12 for rotations is float64 rounding of unit-size entries (a few ulp, seen up to
~4e-16 over seeds 0-4); projections compare at 1e-9 px for points at 2-10 m and f = 900 px.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.geometry import (
    angle_between_deg,
    geodesic_deg,
    matrix_to_rotvec,
    matrix_to_rotvec_shepperd,
    min_rotation,
    opencv_matrix_to_rvec,
    opencv_rvec_to_matrix,
    project_pinhole,
    project_pinhole_uv,
    rotation_angle,
    rotvec_to_matrix,
    rotvec_to_matrix_scipy,
    skew,
    spd_solve,
    weighted_kabsch,
)

K = np.array([[900.0, 0.0, 640.0], [0.0, 900.0, 360.0], [0.0, 0.0, 1.0]])


def _rotvecs(seed: int, n: int = 500) -> np.ndarray:
    """Random rotation vectors plus the edge cases: zero, tiny, near π, exactly π, above π."""
    rv = Rotation.random(n, random_state=seed).as_rotvec()
    rv[:8] = [[0, 0, 0], [1e-9, 0, 0], [0, 3e-5, -2e-5], [np.pi, 0, 0], [0, -np.pi, 0],
              [0, np.pi - 1e-7, 0], [2.0, 2.0, -1.5], [1.0, 1.0, 1.0]]
    return rv


def test_skew_is_the_cross_product_matrix_batched():
    rng = np.random.default_rng(0)
    v, u = rng.normal(size=(4, 5, 3)), rng.normal(size=(4, 5, 3))
    S = skew(v)
    assert S.shape == (4, 5, 3, 3)
    np.testing.assert_allclose((S @ u[..., None])[..., 0], np.cross(v, u), atol=1e-15)
    np.testing.assert_array_equal(S, -np.swapaxes(S, -1, -2))
    np.testing.assert_array_equal(skew([1.0, 2.0, 3.0]), skew(np.array([1.0, 2.0, 3.0])))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rotvec_to_matrix_matches_scipy_and_opencv(seed):
    rv = _rotvecs(seed)
    R = rotvec_to_matrix(rv)
    ref = Rotation.from_rotvec(rv).as_matrix()
    np.testing.assert_allclose(R, ref, atol=1e-12)
    np.testing.assert_allclose(np.stack([opencv_rvec_to_matrix(r) for r in rv]), ref, atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    # the scipy flavour is scipy to the bit, any batch shape
    np.testing.assert_array_equal(rotvec_to_matrix_scipy(rv.reshape(5, -1, 3)), ref.reshape(5, -1, 3, 3))
    assert rotvec_to_matrix(rv.reshape(5, -1, 3)).shape == (5, len(rv) // 5, 3, 3)


@pytest.mark.parametrize("to_rotvec", [matrix_to_rotvec, matrix_to_rotvec_shepperd])
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_matrix_to_rotvec_round_trips_including_angles_near_pi(to_rotvec, seed):
    rv = _rotvecs(seed)
    R = Rotation.from_rotvec(rv).as_matrix()
    back = to_rotvec(R)
    ang = np.linalg.norm(back, axis=-1)
    assert np.all(ang <= np.pi + 1e-12)
    # the same rotation (at exactly π the sign of the axis is free)
    np.testing.assert_allclose(rotvec_to_matrix(back), R, atol=1e-12)
    np.testing.assert_allclose(ang, np.linalg.norm(Rotation.from_matrix(R).as_rotvec(), axis=-1), atol=1e-9)
    # below π the vector itself comes back (rv[6], rv[7] are above π: their equivalents come back)
    keep = np.linalg.norm(rv, axis=-1) < np.pi - 1e-6
    np.testing.assert_allclose(back[keep], rv[keep], atol=1e-9)
    np.testing.assert_allclose(back[1], [1e-9, 0, 0], rtol=1e-9, atol=0)  # tiny angles keep their digits
    assert to_rotvec(R.reshape(10, -1, 3, 3)).shape == (10, len(rv) // 10, 3)


def test_opencv_conversions_are_cv2_rodrigues_to_the_bit():
    rv = _rotvecs(3, 50)
    for r in rv:
        M = opencv_rvec_to_matrix(r)
        np.testing.assert_array_equal(M, cv2.Rodrigues(r.reshape(3, 1))[0])
        np.testing.assert_array_equal(opencv_matrix_to_rvec(M), cv2.Rodrigues(M)[0].ravel())
        back = opencv_rvec_to_matrix(opencv_matrix_to_rvec(M))
        ang = np.linalg.norm(r)
        if 1e-4 < ang < np.pi - 1e-3:
            np.testing.assert_allclose(back, M, atol=1e-12)
        else:  # OpenCV's own limits at the ends (matrix_to_rotvec has neither)
            np.testing.assert_allclose(back, M, atol=1e-6)
    # OpenCV's matrix -> rvec returns zero below ~1e-5 rad
    np.testing.assert_array_equal(opencv_matrix_to_rvec(opencv_rvec_to_matrix([1e-6, 0, 0])), 0.0)


def test_small_rotation_derivative_is_minus_skew_by_finite_differences():
    """d/dδ [exp([δ]x) p] at δ = 0 is -[p]x (the rotation columns of the pose Jacobians in
    fusion and PnP); central differences with h = 1e-6 are exact to ~1e-10."""
    rng = np.random.default_rng(4)
    p = rng.normal(size=3)
    h = 1e-6
    J = np.stack([(rotvec_to_matrix(h * e) @ p - rotvec_to_matrix(-h * e) @ p) / (2 * h) for e in np.eye(3)], -1)
    np.testing.assert_allclose(J, -skew(p), atol=1e-9)


def test_rotation_distances_small_large_and_nan():
    for deg in [0.0, 1e-4, 0.5, 30.0, 90.0, 179.0, 179.999, 180.0]:
        axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
        Rb = rotvec_to_matrix(axis * np.radians(deg))
        Ra = rotvec_to_matrix(np.array([0.1, 0.2, -0.3]))
        assert np.degrees(rotation_angle(Rb)) == pytest.approx(deg, abs=1e-9)
        assert geodesic_deg(Ra, Ra @ Rb) == pytest.approx(deg, abs=1e-9)
        # acos loses digits near 0 (~1e-6 deg) and near 180 (~1e-5 deg); geodesic_deg does not
        assert angle_between_deg(Ra @ Rb, Ra) == pytest.approx(deg, abs=2e-5)
    R = rotvec_to_matrix(np.random.default_rng(0).normal(size=(6, 3)))
    R[2] = np.nan
    g = geodesic_deg(R, np.eye(3))
    assert np.isnan(g[2]) and np.all(np.isfinite(np.delete(g, 2)))


def test_projection_matches_opencv_and_flags_points_behind():
    rng = np.random.default_rng(1)
    X = rng.uniform([-2, -2, 2], [2, 2, 10], (40, 3))
    rv, t = np.array([0.05, -0.1, 0.02]), np.array([0.1, -0.2, 0.3])
    R = opencv_rvec_to_matrix(rv)
    ref = cv2.projectPoints(X, rv, t, K, None)[0].reshape(-1, 2)
    uv = project_pinhole(X, R, t, K)
    np.testing.assert_allclose(uv, ref, atol=1e-9)
    Xb = np.array([[0.0, 0.0, -1.0], [0.0, 0.0, 5e-4], [0.0, 0.0, 2.0]])  # behind, on the plane, in front
    ok = np.isfinite(project_pinhole(Xb, np.eye(3), np.zeros(3), K)).all(-1)
    np.testing.assert_array_equal(ok, [False, False, True])
    # batched forms: N poses, any point batch shape
    Rs = rotvec_to_matrix(0.1 * rng.normal(size=(5, 3)))
    ts = rng.normal(0, 0.2, (5, 3))
    X3 = X.reshape(8, 5, 3)
    u, v = project_pinhole_uv(X3, Rs, ts, K)
    assert u.shape == v.shape == (5, 8, 5)
    for i in range(5):
        one = project_pinhole(X3, Rs[i], ts[i], K)
        np.testing.assert_allclose(np.stack([u[i], v[i]], -1), one, atol=1e-9)


def test_spd_solve_matches_lu_and_falls_back_on_indefinite_systems():
    rng = np.random.default_rng(8)
    A = rng.normal(size=(4, 60, 60))
    H = A @ np.swapaxes(A, -1, -2) + 1e-3 * np.eye(60)
    H[3] = A[3] + A[3].T  # indefinite: the LU fallback
    g = rng.normal(size=(4, 60))
    np.testing.assert_allclose(spd_solve(H, g), np.linalg.solve(H, g[..., None])[..., 0], rtol=1e-8, atol=1e-8)


def test_min_rotation_maps_a_onto_b_by_the_angle_between_them():
    """The minimal rotation mapping a onto b (also antiparallel and parallel pairs): orthonormal,
    exact to float rounding, and turning by the angle between a and b."""
    rng = np.random.default_rng(8)
    a = rng.normal(size=(200, 3))
    b = rng.normal(size=(200, 3))
    b[0], b[1] = -3.0 * a[0], 2.0 * a[1]  # antiparallel, parallel
    R = min_rotation(a, b)
    an = a / np.linalg.norm(a, axis=-1, keepdims=True)
    bn = b / np.linalg.norm(b, axis=-1, keepdims=True)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, an), bn, atol=1e-12)
    np.testing.assert_allclose(R @ np.swapaxes(R, -1, -2), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    # minimal: the rotation angle is the angle between a and b
    ang = np.linalg.norm(matrix_to_rotvec(R), axis=-1)
    np.testing.assert_allclose(ang, np.arccos(np.clip(np.sum(an * bn, -1), -1, 1)), atol=1e-7)


def test_min_rotation_turns_nearly_opposite_directions_all_the_way():
    """Directions 179.9-180 degrees apart still map onto each other (no identity fallback)."""
    a = np.array([[0.0, -1.0, 0.0]] * 3)
    b = np.array([[0.0, 1.0, 0.0], [np.sin(1e-3), np.cos(1e-3), 0.0], [0.0, np.cos(2e-3), np.sin(2e-3)]])
    R = min_rotation(a, b)
    np.testing.assert_allclose(np.einsum("nij,nj->ni", R, a), b, atol=1e-9)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-9)


def test_weighted_kabsch_recovers_a_rigid_motion_and_flags_a_line():
    """A known rotation and translation come back exactly (weights do not matter for exact data);
    points on one line leave the second singular value at zero; translate=False fits about the origin."""
    rng = np.random.default_rng(3)
    R0 = rotvec_to_matrix(rng.normal(size=(4, 3)))
    t0 = rng.normal(size=(4, 3))
    src = rng.normal(size=(4, 6, 3))
    dst = np.einsum("pij,pnj->pni", R0, src) + t0[:, None]
    R, t, S = weighted_kabsch(src, dst, rng.uniform(0.1, 1.0, (4, 6)))
    np.testing.assert_allclose(R, R0, atol=1e-10)
    np.testing.assert_allclose(t, t0, atol=1e-10)
    R, t, _ = weighted_kabsch(src, dst - t0[:, None], np.ones((4, 6)), translate=False)
    np.testing.assert_allclose(R, R0, atol=1e-10)
    assert np.all(t == 0.0)
    line = np.linspace(0, 1, 5)[None, :, None] * np.array([1.0, 2.0, 3.0])
    _, _, S = weighted_kabsch(line, line + 1.0, np.ones((1, 5)))
    assert S[0, 1] < 1e-12 * S[0, 0]
