"""The paper's metrics against hand-computed cases (freecap_core/metrics.py).

Tolerances: the hand cases are exact up to float64 rounding (1e-9 relative), except where a
comment says otherwise.
"""

from __future__ import annotations

import numpy as np
import pytest
from helpers import random_rotations, rot, rotation_error_deg, rotvec
from scipy.optimize import minimize
from scipy.spatial.transform import Rotation

from freecap_core import metrics as M
from freecap_core.errors import ShapeError
from freecap_core.kinematics import forward_kinematics
from freecap_core.skeleton import template_offsets


def _skeletons(rng, shape=(3, 2)):
    """Random but plausible world joints (..., 24, 3): FK of small random poses, metres."""
    theta = rng.normal(scale=0.3, size=shape + (24, 3))
    root = rng.uniform(-5, 5, size=shape + (3,))
    return forward_kinematics(theta, root, template_offsets(1.75))


# ----------------------------------------------------------------------- J Err
def test_j_err_translation_offset_counts_in_pst_not_ps():
    rng = np.random.default_rng(0)
    gt = _skeletons(rng)
    pred = gt + np.array([0.0, 0.010, 0.0])  # every joint 10 mm off along y
    assert M.j_err_pst_mm(pred, gt) == pytest.approx(10.0, rel=1e-9)
    assert M.j_err_ps_mm(pred, gt) == pytest.approx(0.0, abs=1e-9)


def test_j_err_ps_single_joint_by_hand():
    rng = np.random.default_rng(1)
    gt = _skeletons(rng, (4,))
    pred = gt.copy()
    pred[:, 5] += [0.024, 0.0, 0.0]  # one joint 24 mm off -> mean over 24 joints = 1 mm
    assert M.j_err_ps_mm(pred, gt) == pytest.approx(1.0, rel=1e-9)
    assert M.j_err_pst_mm(pred, gt) == pytest.approx(1.0, rel=1e-9)
    pred[:, 0] += [0.0, 0.0, 0.048]  # pelvis 48 mm off: PST = (24 + 48)/24; PS moves the other 23 by 48
    assert M.j_err_pst_mm(pred, gt) == pytest.approx(3.0, rel=1e-9)
    # PS: joint 5 is off by (24, 0, -48) mm -> |.| = sqrt(24^2 + 48^2); 22 others by 48; pelvis 0
    want = (np.hypot(24.0, 48.0) + 22 * 48.0) / 24.0
    assert M.j_err_ps_mm(pred, gt) == pytest.approx(want, rel=1e-9)


def test_absent_joints_and_persons_are_excluded_not_zero():
    rng = np.random.default_rng(2)
    gt = _skeletons(rng, (5, 3))
    pred = gt + np.array([0.02, 0.0, 0.0])  # 20 mm everywhere
    pred[0, 1, 3:12] = np.nan  # absent predicted joints
    gt[2, 0] = np.nan  # an absent ground-truth person
    pred[4, 2, 7] = np.nan
    # counting absent entries as 0 error would pull the mean below 20 mm
    assert M.j_err_pst_mm(pred, gt) == pytest.approx(20.0, rel=1e-9)
    assert M.pa_mpjpe_mm(pred, gt) == pytest.approx(0.0, abs=1e-6)
    # nothing valid at all -> NaN, not 0
    assert np.isnan(M.j_err_pst_mm(np.full_like(gt, np.nan), gt))
    # a person-frame without a pelvis has no PS error at all
    pred2 = gt.copy()
    pred2[1, 1, 0] = np.nan
    pred2[1, 1, 1:] += 0.5
    assert M.j_err_ps_mm(pred2, gt) == pytest.approx(0.0, abs=1e-9)
    assert M.count_valid(M.joint_errors_m(pred2, gt, align="root")) == (15 - 2) * 24


def test_shapes_and_values_are_checked():
    with pytest.raises(ShapeError, match="24, 3"):
        M.j_err_ps_mm(np.zeros((2, 17, 3)), np.zeros((2, 17, 3)))
    with pytest.raises(ShapeError, match="same shape"):
        M.j_err_pst_mm(np.zeros((2, 24, 3)), np.zeros((3, 24, 3)))
    bad = np.zeros((1, 24, 3))
    bad[0, 0, 0] = np.inf
    with pytest.raises(ShapeError, match="inf"):
        M.j_err_pst_mm(bad, np.zeros((1, 24, 3)))
    with pytest.raises(ShapeError, match="align"):
        M.joint_errors_m(np.zeros((24, 3)), np.zeros((24, 3)), align="pelvis")


# ----------------------------------------------------------------------- PA-MPJPE
def test_pa_mpjpe_removes_similarity_but_not_reflection():
    rng = np.random.default_rng(3)
    gt = _skeletons(rng, (6,))
    R = random_rotations(rng, 6)
    s = rng.uniform(0.5, 2.0, size=6)
    t = rng.uniform(-3, 3, size=(6, 3))
    pred = s[:, None, None] * np.einsum("pij,pnj->pni", R, gt) + t[:, None, :]
    assert M.j_err_ps_mm(pred, gt) > 50.0  # really misaligned
    assert M.pa_mpjpe_mm(pred, gt) == pytest.approx(0.0, abs=1e-6)
    aligned = M.procrustes_align(pred, gt)
    np.testing.assert_allclose(aligned, gt, atol=1e-9)
    # a mirror image is no similarity transform with det R = +1: the error stays
    mirrored = gt * np.array([-1.0, 1.0, 1.0])
    assert M.pa_mpjpe_mm(mirrored, gt) > 10.0


def test_pa_mpjpe_is_the_least_squares_optimum():
    """Check the closed form against a brute-force minimisation over (s, rotvec, t)."""
    rng = np.random.default_rng(4)
    gt = _skeletons(rng, ())
    pred = 1.3 * gt @ rot("zx", [40, -20]).T + [1.0, 2.0, 0.5] + rng.normal(scale=0.03, size=(24, 3))
    pred[[3, 9]] = np.nan  # absent joints are left out of the fit too
    ok = np.isfinite(pred[:, 0])

    def cost(x):
        al = x[0] * pred[ok] @ Rotation.from_rotvec(x[1:4]).as_matrix().T + x[4:]
        return np.sum((al - gt[ok]) ** 2)

    x0 = np.r_[1.0, Rotation.from_matrix(rot("zx", [-40, 20])).as_rotvec() * 0.8, np.zeros(3)]
    best = minimize(cost, x0, method="BFGS", options={"gtol": 1e-12})
    closed = M.procrustes_align(pred, gt)
    assert np.sum((closed[ok] - gt[ok]) ** 2) == pytest.approx(best.fun, rel=1e-6)
    assert np.all(np.isnan(closed[~ok]) | np.isnan(pred[~ok]))


def test_pa_needs_three_points():
    g = np.zeros((24, 3))
    g[:, 0] = np.arange(24)
    p = g.copy()
    p[2:] = np.nan
    assert np.isnan(M.pa_mpjpe_mm(p, g))


# ----------------------------------------------------------------------- V Err
def test_v_err_ps_and_pst():
    rng = np.random.default_rng(5)
    gt_v = rng.normal(size=(2, 3, 100, 3))
    gt_root = rng.normal(size=(2, 3, 3))
    pred_v = gt_v + [0.0, 0.0, 0.030]
    pred_root = gt_root + [0.0, 0.0, 0.030]
    assert M.v_err_mm(pred_v, gt_v) == pytest.approx(30.0, rel=1e-9)
    assert M.v_err_mm(pred_v, gt_v, pred_root_m=pred_root, gt_root_m=gt_root) == pytest.approx(0.0, abs=1e-9)
    with pytest.raises(ShapeError, match="both"):
        M.v_err_mm(pred_v, gt_v, pred_root_m=pred_root)


# ----------------------------------------------------------------------- angles
def test_rotation_angle_is_accurate_near_zero_and_pi():
    for deg in (1e-6, 0.01, 45.0, 179.9999, 180.0):
        R = rot("y", deg) @ np.eye(3)
        assert np.degrees(M.rotation_angle(R)) == pytest.approx(deg, rel=1e-6, abs=1e-9)


def test_livehps_chain_products_by_hand():
    th = np.zeros((24, 3))
    th[18] = rotvec("z", 30.0)  # left elbow
    th[20] = rotvec("z", 40.0)  # left wrist
    M_ = M.livehps_chain_rotations(th)
    idx = {int(j): i for i, j in enumerate(M.LIVEHPS_ANGLE_JOINTS)}
    ang = np.degrees(M.rotation_angle(M_))
    # M_20 = R_20; M_18 = R_18 R_20; M_16 = R_16 R_18 R_20; M_13 = R_13 R_16 R_18 R_20
    assert ang[idx[20]] == pytest.approx(40.0)
    for j in (18, 16, 13):
        assert ang[idx[j]] == pytest.approx(70.0)
    # M_9 is R_9 R_12 (the head chain wins in LiveHPS's cache), untouched by the arm
    assert ang[idx[9]] == pytest.approx(0.0, abs=1e-9)
    assert M.ang_err_livehps_deg(th, np.zeros((24, 3))) == pytest.approx((40 + 3 * 70) / 19)
    # the local form: |theta_18| = 30, |theta_20| = 40 over 19 joints
    assert M.ang_err_livehps_deg(th, np.zeros((24, 3)), chain=False) == pytest.approx(70.0 / 19)
    # opposite wrist: the elbow-down products cancel; only M_20 differs
    th[20] = rotvec("z", -30.0)
    assert M.ang_err_livehps_deg(th, np.zeros((24, 3))) == pytest.approx(30.0 / 19)
    assert M.ang_err_livehps_deg(th, np.zeros((24, 3)), chain=False) == pytest.approx(60.0 / 19)
    # a rotated leaf (the left foot, 10) is not one of the 19 joints in either form
    th2 = np.zeros((24, 3))
    th2[10] = rotvec("x", 50.0)
    assert M.ang_err_livehps_deg(th2, np.zeros((24, 3))) == 0.0
    assert M.ang_err_livehps_deg(th2, np.zeros((24, 3)), chain=False) == 0.0


def test_two_angle_forms_differ_on_axis_errors():
    """Same angle about the wrong axis: LiveHPS's magnitude form says 0, the geodesic form does not."""
    gt = np.zeros((24, 3))
    pred = np.zeros((24, 3))
    gt[0] = rotvec("x", 30.0)
    pred[0] = rotvec("y", 30.0)
    assert M.ang_err_livehps_deg(pred, gt) == pytest.approx(0.0, abs=1e-9)
    # every global rotation is R_0 here: angle of Rx(30)^T Ry(30); trace = 2 cos30 + cos30^2
    c = np.cos(np.radians(30.0))
    want = np.degrees(np.arccos((2 * c + c * c - 1) / 2))
    assert M.ang_err_global_deg(pred, gt) == pytest.approx(want, rel=1e-9)
    assert M.ang_err_global_deg(pred, gt, joints=np.arange(24)) == pytest.approx(want, rel=1e-9)


def test_global_geodesic_by_hand():
    gt = np.zeros((2, 24, 3))
    pred = gt.copy()
    pred[:, 1] = rotvec("x", 20.0)  # left hip: global rotations of 1, 4, 7 (of the 19) change
    assert M.ang_err_global_deg(pred, gt) == pytest.approx(3 * 20.0 / 19)
    # all 24: also the left foot (10) -> 4 of 24
    assert M.ang_err_global_deg(pred, gt, joints=np.arange(24)) == pytest.approx(4 * 20.0 / 24)
    pred[1] = np.nan  # an absent person-frame is excluded
    gt[0, 0] = rotvec("z", 10.0)
    pred[0] = gt[0]
    pred[0, 0] = rotvec("z", 20.0)  # pelvis 10 deg off in yaw -> every global rotation 10 deg off
    assert M.ang_err_global_deg(pred, gt) == pytest.approx(10.0)


def test_global_rotations_match_helper_geodesic():
    rng = np.random.default_rng(6)
    a = rng.normal(scale=0.5, size=(5, 24, 3))
    b = a + rng.normal(scale=0.05, size=a.shape)
    Ga, Gb = M.global_rotations(a), M.global_rotations(b)
    np.testing.assert_allclose(M.geodesic_deg(Ga, Gb), rotation_error_deg(Ga, Gb), atol=1e-5)


# ----------------------------------------------------------------------- Accel Err
def test_accel_err_by_hand():
    dt = 0.1
    t = np.arange(12) * dt
    gt = np.zeros((12, 2, 24, 3))
    pred = gt.copy()
    pred[..., 0] = 0.5 * 2.0 * t[:, None, None] ** 2  # constant 2 m/s^2 along x, the truth is still
    assert M.accel_err_mps2(pred, gt, dt) == pytest.approx(2.0, rel=1e-9)
    # constant velocity and an offset have no acceleration
    assert M.accel_err_mps2(gt + 3.0 * t[:, None, None, None] + 1.0, gt, dt) == pytest.approx(0.0, abs=1e-9)
    # a missing frame removes the triples that use it; the rest are still 2 m/s^2
    pred[5, 0, :] = np.nan
    assert M.accel_err_mps2(pred, gt, dt) == pytest.approx(2.0, rel=1e-9)
    # frame period matters as 1/dt^2
    assert M.accel_err_mps2(pred, gt, 2 * dt) == pytest.approx(0.5, rel=1e-9)
    assert np.isnan(M.accel_err_mps2(pred[:2], gt[:2], dt))
    with pytest.raises(ShapeError, match="dt_s"):
        M.accel_err_mps2(pred, gt, 0.0)


# ----------------------------------------------------------------------- matching
def test_matching_scores_by_hand():
    gt = np.array([[0, 1, 0], [0, 2, 1], [1, 1, 1], [1, 2, 0], [2, 3, 0]])
    pred = np.array([
        [0, 1, 0], [0, 2, 1],  # frame 0 right
        [1, 1, 0], [1, 2, 1],  # frame 1 swapped: 2 false, 0 right
        [2, 3, 0], [2, 3, 0],  # frame 2 right (duplicate counted once)
        [2, 4, 2],             # a false-positive detection matched
    ])
    s = M.matching_scores(pred, gt)
    assert (s.num_gt, s.num_correct, s.num_false, s.num_pred) == (5, 3, 3, 6)
    assert s.accuracy == pytest.approx(0.6)
    empty = M.matching_scores(np.zeros((0, 3), int), np.zeros((0, 3), int))
    assert empty.num_gt == 0 and np.isnan(empty.accuracy)
    none = M.matching_scores(np.zeros((0, 3), int), gt)
    assert (none.num_correct, none.num_false, none.accuracy) == (0, 0, 0.0)
    with pytest.raises(ShapeError, match="integer rows"):
        M.matching_scores(np.zeros((2, 3)), gt)


# ----------------------------------------------------------------------- camera pose
def test_camera_pose_errors_by_hand():
    rng = np.random.default_rng(7)
    R_gt = random_rotations(rng, 4)
    c_gt = rng.uniform(-10, 10, size=(4, 3))
    t_gt = -np.einsum("pij,pj->pi", R_gt, c_gt)
    R_pred = rot("z", 5.0) @ R_gt  # 5 deg off
    c_pred = c_gt + [0.03, 0.04, 0.0]  # 5 cm off
    t_pred = -np.einsum("pij,pj->pi", R_pred, c_pred)
    np.testing.assert_allclose(M.rotation_error_deg(R_pred, R_gt), 5.0, rtol=1e-9)
    np.testing.assert_allclose(M.center_error_cm(R_pred, t_pred, R_gt, t_gt), 5.0, rtol=1e-9)
