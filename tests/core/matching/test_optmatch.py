"""optmatch: OptMatch recovers the pairs and the pose of one frame; the window body-pose similarity."""

from __future__ import annotations

import numpy as np

from freecap_core.camera import CameraPose
from freecap_core.matching import person_sizes
from freecap_core.matching.optmatch import opt_match, window_similarity
from freecap_core.matching.types import WindowRecord


def _frame(seed, P=4, noise_px=1.0):
    """P standing people (15 joints, 1.2-1.8 m tall, spread over 6 x 6 m around (10, 0)) seen by a camera 10 m
    away -> LiDAR joints (P, 15, 3), camera keypoints (P, 15, 2) in a shuffled order, that order, K, R, t."""
    rng = np.random.default_rng(seed)
    base = rng.uniform([7.0, -3.0], [13.0, 3.0], (P, 2))
    body = rng.uniform([-0.25, -0.15, 0.0], [0.25, 0.15, 1.0], (15, 3)) * np.array([1, 1, 1.8])
    X3 = np.concatenate([np.broadcast_to(base[:, None], (P, 15, 2)), np.zeros((P, 15, 1))], -1) + body[None]
    X3 = X3 + rng.normal(0, 0.05, X3.shape)  # people differ in shape
    pose = CameraPose.look_at(np.array([10.0, -10.0, 1.5]), np.array([10.0, 0.0, 1.0]))
    R, t = pose.R_cam_from_world, pose.t_cam_from_world
    K = np.array([[1000.0, 0, 639.5], [0, 1000.0, 359.5], [0, 0, 1]])
    pc = X3 @ R.T + t
    x = pc[..., :2] / pc[..., 2:3] * 1000.0 + K[:2, 2] + rng.normal(0, noise_px, (P, 15, 2))
    order = rng.permutation(P)
    return X3, x[order], order, K, R, t


def test_opt_match_recovers_the_pairs_and_the_pose():
    # 4 people, 1 px noise: every seed 0-4 matched all four with the pose within 0.5 deg / 10 cm (measured
    # 0.01-0.1 deg, 0.2-3 cm)
    for seed in range(5):
        X3, x2, order, K, R, t = _frame(seed)
        w3, w2 = np.ones(X3.shape[:2]), np.ones(x2.shape[:2])
        res = opt_match(X3, w3, x2, w2, person_sizes(x2, w2), K, gate=0.3, lambda0=0.1, inlier_frac=0.25)
        assert res is not None and len(res.rows) == 4
        assert all(order[c] == r for r, c in zip(res.rows, res.cols))
        dR = res.pose.R @ R.T
        assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5
        assert np.linalg.norm(-res.pose.R.T @ res.pose.t + R.T @ t) < 0.1
    assert opt_match(X3[:0], w3[:0], x2, w2, person_sizes(x2, w2), K, gate=0.3, lambda0=0.1, inlier_frac=0.25) is None


def test_window_similarity_averages_over_records_by_track_id():
    tids = np.array([7, 9])
    r1 = WindowRecord(0.0, tids, np.zeros((2, 15, 2)), np.ones((2, 15)), np.ones(2))
    r1.sim, r1.sim_lids = np.array([[0.2, 0.4], [0.6, 0.8]]), np.array([1, 2])
    r2 = WindowRecord(0.1, tids[::-1], np.zeros((2, 15, 2)), np.ones((2, 15)), np.ones(2))
    r2.sim, r2.sim_lids = np.array([[0.5, 0.4]]), np.array([2])  # LiDAR 2 vs tracks 9, 7
    r3 = WindowRecord(0.2, tids, np.zeros((2, 15, 2)), np.ones((2, 15)), np.ones(2))  # no similarity: skipped
    s = window_similarity([r1, r2, r3], np.array([1, 2, 3]), np.array([7, 9, 11]))
    assert np.allclose(s, [[0.2, 0.4, 0.0], [0.5, 0.65, 0.0], [0.0, 0.0, 0.0]])
