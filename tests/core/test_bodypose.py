"""Tests of freecap_core.bodypose: the weak-perspective similarity is viewpoint invariant and discriminative."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from freecap_core.bodypose import (
    LiftedSimilarity,
    OrthoViewSimilarity,
    body_pose_similarity,
    camera_pcm_keypoints,
    lidar_pcm_joints,
)
from freecap_core.camera import CameraPose, Intrinsics, project_points
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics
from freecap_core.skeleton import smpl_to_coco, template_offsets


def _people(rng, P):
    theta = rng.normal(0, 0.4, (P, 24, 3))
    theta[:, 0] = (Rotation.from_euler("z", rng.uniform(-np.pi, np.pi, (P, 1))) * Rotation.from_matrix(TEMPLATE_TO_ZUP)).as_rotvec()
    root = np.c_[rng.uniform(8, 12, P), rng.uniform(-3, 3, P), np.full(P, -0.9)]
    h = rng.uniform(1.55, 1.9, P)
    return forward_kinematics(theta, root, template_offsets(h)), h


def _camera_view(J, h, rng, roll_deg=0.0, f=1200.0):
    c = np.r_[rng.uniform(-4, 4, 2), rng.uniform(-0.5, 2.0)]
    pose = CameraPose.look_at(c, J[:, 0].mean(0))
    pose = CameraPose(Rotation.from_euler("z", roll_deg, degrees=True).as_matrix() @ pose.R_cam_from_world,
                      Rotation.from_euler("z", roll_deg, degrees=True).as_matrix() @ pose.t_cam_from_world)
    uv, _ = project_points(smpl_to_coco(J, height_m=h), pose, Intrinsics(f, f, 640, 360, 1280, 720))
    return uv


def test_similarity_is_viewpoint_invariant_and_picks_the_right_person():
    rng = np.random.default_rng(0)
    P = 8
    J, h = _people(rng, P)
    X3, w3 = lidar_pcm_joints(J, np.ones((P, 24)))
    sim = OrthoViewSimilarity()
    hits = 0
    for _ in range(5):
        uv = _camera_view(J, h, rng, roll_deg=rng.uniform(-40, 40), f=rng.uniform(800, 2000))
        uv = uv + rng.normal(0, 1.0, uv.shape)
        x2, w2 = camera_pcm_keypoints(uv, np.full((P, 17), 0.9))
        S = sim.similarity(X3, w3, x2, w2)
        # the true person (diagonal) is near-identical under any camera position, roll and focal:
        # perspective (people ~10 m away, 1.8 m tall), 1 px noise and the 96-view sampling cost ~2%.
        assert np.diag(S).min() > 0.96
        hits += int((S.argmax(0) == np.arange(P)).sum())
    # random articulated poses are told apart: at least 95% of camera people pick their LiDAR person
    assert hits >= 0.95 * 5 * P


def test_missing_keypoints_and_degenerate_people():
    rng = np.random.default_rng(1)
    J, h = _people(rng, 3)
    X3, w3 = lidar_pcm_joints(J, np.ones((3, 24)))
    uv = _camera_view(J, h, rng)
    sc = np.full((3, 17), 0.9)
    uv[1, 5:] = np.nan  # person 1: legs and arms missing -> fewer than 6 joints left
    x2, w2 = camera_pcm_keypoints(uv, sc)
    assert np.isfinite(x2).all() and (w2[1] > 0).sum() < 6
    S = OrthoViewSimilarity().similarity(X3, w3, x2, w2)
    assert np.all(S[:, 1] == 0.0) and S[0, 0] > 0.95 and S[2, 2] > 0.95
    assert OrthoViewSimilarity().similarity(X3, w3, x2[:0], w2[:0]).shape == (3, 0)


def test_lifted_similarity_is_rotation_invariant_and_pluggable():
    rng = np.random.default_rng(2)
    J, h = _people(rng, 4)
    X3, w3 = lidar_pcm_joints(J, np.ones((4, 24)))
    Rr = Rotation.random(4, random_state=3).as_matrix()
    Y3 = np.einsum("pij,pkj->pki", Rr, X3 - X3.mean(1, keepdims=True)) * 0.7  # any frame, any scale
    S = LiftedSimilarity().similarity(X3, w3, Y3, w3)
    assert np.allclose(np.diag(S), 1.0, atol=1e-9) and (S.argmax(0) == np.arange(4)).all()

    class Lifter:  # a stand-in for a learned camera-side model
        def lift(self, keypoints, weights, K, image_size):
            return Y3

    uv = _camera_view(J, h, rng)
    x2, w2 = camera_pcm_keypoints(uv, np.full((4, 17), 0.9))
    S2 = body_pose_similarity(X3, w3, x2, w2, estimator=Lifter())
    assert np.allclose(S2, S)


def test_pcm_joints_correspond_on_both_sides():
    # the 12 direct joints correspond exactly; mid-hip / mid-shoulder are means on both sides (equal
    # up to perspective: the projection of a mean is not the mean of projections, < 0.2 px here);
    # the head is the ears' mean, ~1 cm above the SMPL head joint.
    rng = np.random.default_rng(4)
    J, h = _people(rng, 2)
    X3, _ = lidar_pcm_joints(J, np.ones((2, 24)))
    pose = CameraPose.look_at([0, 0, 0], J[:, 0].mean(0))
    intr = Intrinsics(1000, 1000, 640, 360, 1280, 720)
    a, _ = project_points(X3, pose, intr)
    b, _ = camera_pcm_keypoints(project_points(smpl_to_coco(J, height_m=h), pose, intr)[0], np.ones((2, 17)))
    assert np.allclose(a[:, :12], b[:, :12], atol=1e-9)
    assert np.abs(a[:, 12:14] - b[:, 12:14]).max() < 0.2
    assert np.abs(a[:, 14] - b[:, 14]).max() < 3.0  # px, ~1.5 cm at 10 m with f = 1000
