"""Forward kinematics against hand-built poses (freecap_core/kinematics.py)."""

from __future__ import annotations

import numpy as np
import pytest
from helpers import rot, rotation_error_deg, rotvec

from freecap_core.errors import ShapeError
from freecap_core.geometry import matrix_to_rotvec, rotvec_to_matrix
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics, heading_orientation
from freecap_core.skeleton import SMPL_JOINT_INDEX, template_joints, template_offsets

J = SMPL_JOINT_INDEX
H = 1.70


def test_rest_pose_reproduces_the_template():
    root = np.array([1.0, -2.0, 0.9])
    pos, G = forward_kinematics(np.zeros((24, 3)), root, template_offsets(H), return_rotations=True)
    t = template_joints(H)
    np.testing.assert_allclose(pos, t - t[0] + root, atol=1e-12)
    np.testing.assert_allclose(G, np.broadcast_to(np.eye(3), (24, 3, 3)), atol=1e-12)


def test_elbow_bent_90_degrees_by_hand():
    """Left elbow -90 deg about the template's y: the forearm turns from +x (the T-pose arm) to +z."""
    theta = np.zeros((24, 3))
    theta[J["left_elbow"]] = [0.0, -np.pi / 2, 0.0]
    pos, G = forward_kinematics(theta, np.zeros(3), template_offsets(H), return_rotations=True)
    rest = forward_kinematics(np.zeros((24, 3)), np.zeros(3), template_offsets(H))
    # everything up to the elbow is unmoved
    up_to_elbow = [J[n] for n in ("pelvis", "spine3", "left_collar", "left_shoulder", "left_elbow", "right_wrist")]
    np.testing.assert_allclose(pos[up_to_elbow], rest[up_to_elbow], atol=1e-12)
    # by hand: the elbow->wrist offset is H * (0.437 - 0.291, 0, -0.005 + 0.010) = H * (0.146, 0, 0.005);
    # Ry(-90) maps (a, 0, c) -> (-c, 0, a)
    a, c = 0.146 * H, 0.005 * H
    np.testing.assert_allclose(pos[J["left_wrist"]] - pos[J["left_elbow"]], [-c, 0.0, a], atol=1e-12)
    # the hand follows: wrist->hand offset H * (0.054, 0, -0.005) turned the same way
    a2, c2 = 0.054 * H, -0.005 * H
    np.testing.assert_allclose(pos[J["left_hand"]] - pos[J["left_wrist"]], [-c2, 0.0, a2], atol=1e-12)
    want_hand = rest[J["left_elbow"]] + [-c - c2, 0.0, a + a2]
    np.testing.assert_allclose(pos[J["left_hand"]], want_hand, atol=1e-12)
    # global rotations: the elbow, wrist and hand carry Ry(-90); the shoulder does not
    for name in ("left_elbow", "left_wrist", "left_hand"):
        np.testing.assert_allclose(G[J[name]], rot("y", -90.0), atol=1e-12)
    np.testing.assert_allclose(G[J["left_shoulder"]], np.eye(3), atol=1e-12)


def test_rotations_compose_down_the_chain():
    """Shoulder +30 deg about z, elbow +60 deg about z: forearm at 90 deg, i.e. straight up (+y)."""
    theta = np.zeros((24, 3))
    theta[J["left_shoulder"]] = rotvec("z", 30.0)
    theta[J["left_elbow"]] = rotvec("z", 60.0)
    pos, G = forward_kinematics(theta, np.zeros(3), template_offsets(H), return_rotations=True)
    fore = pos[J["left_wrist"]] - pos[J["left_elbow"]]
    upper = pos[J["left_elbow"]] - pos[J["left_shoulder"]]
    off_fore = template_offsets(H)[J["left_wrist"]]
    np.testing.assert_allclose(fore, rot("z", 90.0) @ off_fore, atol=1e-12)
    assert fore[1] == pytest.approx(np.linalg.norm(off_fore[:2]), rel=1e-3)  # ~straight up
    assert np.degrees(np.arctan2(upper[1], upper[0])) == pytest.approx(30.0, abs=2.0)  # template arm ~horizontal
    np.testing.assert_allclose(rotation_error_deg(G[J["left_wrist"]], rot("z", 90.0)), 0.0, atol=1e-6)


def test_global_orientation_stands_the_template_up_in_the_z_up_world():
    """theta[0] = heading_orientation(yaw): up is world +z, yaw 0 faces world -y, left stays at +x."""
    t = template_joints(H)
    root = np.array([5.0, 3.0, -0.9])
    theta = np.zeros((24, 3))
    theta[0] = heading_orientation(0.0)
    np.testing.assert_allclose(rotvec_to_matrix(theta[0]), TEMPLATE_TO_ZUP, atol=1e-12)
    pos = forward_kinematics(theta, root, template_offsets(H))
    np.testing.assert_allclose(pos, root + (t - t[0]) @ TEMPLATE_TO_ZUP.T, atol=1e-12)
    assert pos[J["head"], 2] - pos[J["pelvis"], 2] == pytest.approx(t[J["head"], 1] - t[0, 1])  # up = +z
    assert pos[J["left_foot"], 1] < pos[J["left_ankle"], 1] - 0.1  # toes forward = -y
    assert pos[J["left_hip"], 0] > root[0]  # left = +x
    # yaw +90 deg (counter-clockwise from above): facing -y turns to facing +x, left to +y
    theta[0] = heading_orientation(np.pi / 2)
    pos = forward_kinematics(theta, root, template_offsets(H))
    assert pos[J["left_foot"], 0] > pos[J["left_ankle"], 0] + 0.1
    assert pos[J["left_hip"], 1] > root[1] + 0.05


def test_batched_equals_one_by_one():
    rng = np.random.default_rng(0)
    F, P = 4, 3
    theta = rng.normal(scale=0.5, size=(F, P, 24, 3))
    root = rng.normal(size=(F, P, 3))
    heights = rng.uniform(1.5, 1.9, size=P)
    scale = rng.uniform(0.9, 1.1, size=(P, 23))
    offsets = template_offsets(heights, scale)  # (P, 24, 3) broadcast over frames
    pos, G = forward_kinematics(theta, root, offsets, return_rotations=True)
    assert pos.shape == (F, P, 24, 3) and G.shape == (F, P, 24, 3, 3)
    for f in range(F):
        for p in range(P):
            one, g1 = forward_kinematics(theta[f, p], root[f, p], offsets[p], return_rotations=True)
            np.testing.assert_allclose(pos[f, p], one, atol=1e-12)
            np.testing.assert_allclose(G[f, p], g1, atol=1e-12)
    # bone lengths are preserved by any pose
    rest = forward_kinematics(np.zeros((24, 3)), np.zeros(3), offsets[1])
    from freecap_core.skeleton import bone_lengths

    np.testing.assert_allclose(bone_lengths(pos[:, 1]), np.broadcast_to(bone_lengths(rest), (F, 23)), rtol=1e-10)


def test_rotvec_round_trip_and_shape_errors():
    rng = np.random.default_rng(1)
    rv = rng.normal(size=(5, 7, 3))
    rv *= np.minimum(1.0, 3.0 / np.linalg.norm(rv, axis=-1, keepdims=True))  # angles < pi
    np.testing.assert_allclose(matrix_to_rotvec(rotvec_to_matrix(rv)), rv, atol=1e-10)
    with pytest.raises(ShapeError, match=r"\(\.\.\., 24, 3\)"):
        forward_kinematics(np.zeros((23, 3)), np.zeros(3), template_offsets(H))
    # batched yaws (this failed on scipy >= 1.15 before the (N, 1) reshape fix)
    yaws = np.array([[0.0, 0.5, 1.0], [-2.0, 3.0, np.pi]])
    batch = heading_orientation(yaws)
    assert batch.shape == (2, 3, 3)
    np.testing.assert_allclose(rotvec_to_matrix(batch[1, 1]), rotvec_to_matrix(heading_orientation(3.0)), atol=1e-12)
    np.testing.assert_allclose(rotvec_to_matrix(batch[0, 2]), rot("z", np.degrees(1.0)) @ TEMPLATE_TO_ZUP, atol=1e-12)
