"""The batched Levenberg-Marquardt of many PnP problems (freecap_core.matching.batch_lm)."""

import numpy as np
import pytest

from freecap_core.geometry import opencv_rvec_to_matrix, project_pinhole
from freecap_core.matching.batch_lm import pack_problems, refine_packed_lm, refine_poses_lm, rotations_from_rotvecs
from freecap_core.pnp import refine_lm

K = np.array([[1100.0, 0.0, 640.0], [0.0, 1100.0, 360.0], [0.0, 0.0, 1.0]])


def _records(rng, B, noise_px=0.0, K=K):
    """B window records: people's joints (4 m wide, 5-13 m away: all in front), each record's own camera pose, its
    pixels (with noise), and a start pose 2 deg / 20 cm off (a tracked pose)."""
    recs = []
    for _ in range(B):
        n = int(rng.integers(40, 140))
        X = rng.uniform(-2.0, 2.0, (n, 3)) * [1.0, 0.4, 1.0] + [0.0, 1.0, 0.0]
        R = opencv_rvec_to_matrix(rng.normal(0.0, 0.3, 3))
        t = np.array([0.0, 0.0, 9.0]) + rng.uniform(-1.0, 1.0, 3)
        x = project_pinhole(X, R, t, K) + rng.normal(0.0, noise_px, (n, 2))
        R0 = opencv_rvec_to_matrix(rng.normal(0.0, np.radians(2.0), 3)) @ R
        t0 = t + rng.normal(0.0, 0.2, 3)
        recs.append((X, x, R, t, R0, t0))
    return recs


def _cost(X, x, R, t, K=K):
    return float(((project_pinhole(X, R, t, K) - x) ** 2).sum())


def test_recovers_every_records_pose_from_noise_free_pixels():
    rng = np.random.default_rng(0)
    recs = _records(rng, 12)
    out = refine_poses_lm([r[0] for r in recs], [r[1] for r in recs], K, [r[4] for r in recs], [r[5] for r in recs])
    for (_, _, R, t, _, _), pose in zip(recs, out, strict=True):
        assert pose is not None
        Rf, tf = pose
        assert np.abs(Rf - R).max() < 1e-7
        assert np.abs(tf - t).max() < 1e-6  # m
        assert np.abs(Rf @ Rf.T - np.eye(3)).max() < 1e-12  # a rotation


def test_same_minimum_as_opencv_lm_with_noise():
    rng = np.random.default_rng(1)
    recs = _records(rng, 10, noise_px=2.0)
    out = refine_poses_lm([r[0] for r in recs], [r[1] for r in recs], K, [r[4] for r in recs], [r[5] for r in recs])
    for (X, x, _, t, R0, t0), pose in zip(recs, out, strict=True):
        ref = refine_lm(X, x, K, R0, t0, iterations=10)
        c, c_ref = _cost(X, x, *pose), _cost(X, x, *ref)
        assert c <= c_ref * (1 + 1e-8)  # as low as OpenCV's (to its convergence)
        assert np.abs(pose[1] - ref[1]).max() < 1e-5  # m: the same minimum
        assert np.abs(pose[0] - ref[0]).max() < 1e-6
        assert np.abs(pose[1] - t).max() < 0.05  # and near the truth (2 px noise, 40+ joints)


def test_anisotropic_focal_length():
    Ka = K.copy()
    Ka[1, 1] = 1180.0
    rng = np.random.default_rng(2)
    recs = _records(rng, 4, K=Ka)
    out = refine_poses_lm([r[0] for r in recs], [r[1] for r in recs], Ka, [r[4] for r in recs], [r[5] for r in recs])
    for (X, x, _, t, _, _), (Rf, tf) in zip(recs, out, strict=True):
        assert np.abs(tf - t).max() < 1e-6
        assert _cost(X, x, Rf, tf, Ka) < 1e-12


def test_bad_problems_give_none_and_leave_the_others_alone():
    rng = np.random.default_rng(3)
    recs = _records(rng, 4, noise_px=1.0)
    Xs, xs = [r[0].copy() for r in recs], [r[1].copy() for r in recs]
    Rs, ts = [r[4] for r in recs], [r[5] for r in recs]
    alone = refine_poses_lm(Xs[2:3], xs[2:3], K, Rs[2:3], ts[2:3])[0]
    Xs[0] = Xs[0][:5]  # too few points
    xs[0] = xs[0][:5]
    xs[1][:] = np.nan  # no finite pixel
    Xs[3][0] = np.nan  # one NaN joint: dropped, the rest fitted
    packed = pack_problems(Xs, xs)
    assert packed.keep.tolist() == [2, 3]
    out = refine_packed_lm(packed, K, Rs, ts)
    assert out[0] is None and out[1] is None
    assert out[2] is not None and out[3] is not None
    assert np.abs(out[2][1] - alone[1]).max() < 1e-9  # its batch-mates do not move a problem's fit
    assert np.abs(out[3][1] - recs[3][3]).max() < 0.05
    # a problem without a start pose gives None
    out = refine_packed_lm(packed, K, [None, None, None, Rs[3]], [None, None, None, ts[3]])
    assert out[2] is None and out[3] is not None
    assert refine_poses_lm([], [], K, [], []) == []


def test_never_worse_than_the_start():
    rng = np.random.default_rng(4)
    recs = _records(rng, 6, noise_px=3.0)
    starts = [(r[2], r[3]) for r in recs]  # the true poses: already near the minimum
    out = refine_poses_lm([r[0] for r in recs], [r[1] for r in recs], K, [s[0] for s in starts],
                          [s[1] for s in starts], iterations=1)
    for r, s, pose in zip(recs, starts, out, strict=True):
        assert _cost(r[0], r[1], *pose) <= _cost(r[0], r[1], *s)


@pytest.mark.parametrize("angle", [0.0, 1e-14, 1e-3, 2.0])
def test_rotations_from_rotvecs_matches_opencv(angle):
    w = np.array([[0.6, -0.3, 0.74]]) / np.linalg.norm([0.6, -0.3, 0.74]) * angle
    assert np.abs(rotations_from_rotvecs(w)[0] - opencv_rvec_to_matrix(w[0])).max() < 1e-12


def test_packed_errors_and_trimmed_sums_equal_the_per_record_objective():
    from freecap_core.matching.batch_lm import packed_squared_errors, trimmed_sums
    from freecap_core.matching.clock_offset_focal import squared_errors
    from freecap_core.matching.costs import quantile80

    rng = np.random.default_rng(5)
    recs = _records(rng, 7, noise_px=2.0)
    Xs = [r[0] for r in recs]
    Xs[4] = Xs[4] + [0.0, 0.0, -40.0]  # this record's joints behind its camera: NaN errors, a NaN sum
    xs = [r[1] + rng.standard_t(2, r[1].shape) * 5 for r in recs]  # heavy-tailed: the trim acts
    poses = [(r[2], r[3]) for r in recs]
    packed = pack_problems(Xs, xs)
    e2 = packed_squared_errors(packed, K, poses)
    sums = trimmed_sums(e2, packed.counts)
    for i, (X, x, (R, t)) in enumerate(zip(Xs, xs, poses, strict=True)):
        v = squared_errors(X, x, R, t, K)
        ref = float(np.minimum(v, quantile80(v) * 4.0 + 1e-9).sum())
        if i == 4:
            assert np.isnan(ref) and np.isnan(sums[i])
        else:
            assert sums[i] == pytest.approx(ref, rel=1e-12)
