"""The humanoid rig: SMPL-24 -> Unity bones, the world -> Unity change of basis, and the receiver's rebuild."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from freecap_core.humanoid import (
    MIXAMO_JOINT_NAMES,
    R_UNITY_FROM_WORLD,
    UNITY_BONE_NAMES,
    humanoid_pose,
    quat_xyzw,
    rebuild_unity_joints,
    rebuild_world_joints,
    unity_from_world_points,
    world_from_unity_points,
)
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics, heading_orientation
from freecap_core.skeleton import SMPL_JOINT_INDEX, template_offsets

S = np.sqrt(0.5)


def test_mapping_is_complete_and_unique():
    assert len(UNITY_BONE_NAMES) == len(set(UNITY_BONE_NAMES)) == 24
    assert len(MIXAMO_JOINT_NAMES) == len(set(MIXAMO_JOINT_NAMES)) == 24
    assert UNITY_BONE_NAMES[SMPL_JOINT_INDEX["pelvis"]] == "Hips"
    assert UNITY_BONE_NAMES[SMPL_JOINT_INDEX["left_shoulder"]] == "LeftUpperArm"
    assert UNITY_BONE_NAMES[SMPL_JOINT_INDEX["spine3"]] == "UpperChest"
    assert MIXAMO_JOINT_NAMES[SMPL_JOINT_INDEX["right_knee"]] == "mixamorig:RightLeg"


def test_basis_is_a_reflection_with_the_documented_axes():
    # world forward +x -> Unity forward +z; world up +z -> Unity up +y; world left +y -> Unity -x (left)
    np.testing.assert_array_equal(R_UNITY_FROM_WORLD @ [1, 0, 0], [0, 0, 1])
    np.testing.assert_array_equal(R_UNITY_FROM_WORLD @ [0, 0, 1], [0, 1, 0])
    np.testing.assert_array_equal(R_UNITY_FROM_WORLD @ [0, 1, 0], [-1, 0, 0])
    assert np.linalg.det(R_UNITY_FROM_WORLD) == pytest.approx(-1.0)
    p = np.array([[1.0, 2.0, -0.8], [0.3, -4.0, 1.2]])
    np.testing.assert_allclose(unity_from_world_points(p, -1.8), [[-2.0, 1.0, 1.0], [4.0, 3.0, 0.3]])
    np.testing.assert_allclose(world_from_unity_points(unity_from_world_points(p, -1.3), -1.3), p)


def _upright_pose(yaw=0.0):
    theta = np.zeros((24, 3))
    theta[0] = heading_orientation(yaw)
    return theta


def test_hand_computed_pose_in_unity():
    """Hand-computed: an upright person facing world -y, left upper arm raised 90 deg.

    Facing world -y is facing Unity +x (unity = (-y, z, x)); a Unity T-pose faces +z, so the Hips
    rotation is Ry(+90 deg) = (0, sin 45, 0, cos 45). SMPL's Rz(+90 deg) on the left shoulder
    (template left arm along +x -> up +y) is Rz(-90 deg) = (0, 0, -sin 45, cos 45) in Unity, taking
    the Unity rest direction of the left arm, -x, to +y.
    """
    h = 1.70
    theta = _upright_pose(0.0)
    ls = SMPL_JOINT_INDEX["left_shoulder"]
    theta[ls] = [0.0, 0.0, np.pi / 2]
    trans = np.array([2.0, 1.0, -0.88])
    joints = forward_kinematics(theta, trans, template_offsets(h))
    pose = humanoid_pose(theta=theta, joints_m=joints, floor_z_m=-1.8)
    np.testing.assert_allclose(pose.local_quat_xyzw[0], [0, S, 0, S], atol=1e-12)
    np.testing.assert_allclose(pose.local_quat_xyzw[ls], [0, 0, -S, S], atol=1e-12)
    # root on the floor under the pelvis: Unity (-y, 0, x); Hips 0.92 m above it
    np.testing.assert_allclose(pose.root_pos_m, [-1.0, 0.0, 2.0], atol=1e-12)
    np.testing.assert_allclose(pose.local_pos_m[0], [0.0, 0.92, 0.0], atol=1e-12)
    # the left elbow: the upper arm, template (0.186 H, 0, -0.005 H) (left, up, forward), raised: straight
    # up (Unity +y); its small backward part stays opposite the facing (Unity +x), so along -x
    ju = unity_from_world_points(joints, -1.8)
    le = SMPL_JOINT_INDEX["left_elbow"]
    np.testing.assert_allclose(ju[le] - ju[ls], [-0.005 * h, 0.186 * h, 0.0], atol=1e-9)
    # facing Unity +x, the subject's right is Unity -z: the right arm (not raised) points there
    lw, rh = SMPL_JOINT_INDEX["left_wrist"], SMPL_JOINT_INDEX["right_hand"]
    assert ju[lw, 1] > ju[ls, 1] + 0.3
    assert ju[rh, 2] < ju[0, 2] - 0.7
    # the left upper arm's local position (from the collar): Unity rest frame, left = -x
    off = template_offsets(h)[ls]  # template (+x left) -> Unity (-x left)
    np.testing.assert_allclose(pose.local_pos_m[ls], [-off[0], off[1], off[2]], atol=1e-9)


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_rebuild_returns_the_joints(seed):
    """A receiver's FK from root + local positions + rotations gives the joints back, even when the joints
    are not exactly the FK of theta (fused joints with a fit residual and per-frame bone lengths)."""
    rng = np.random.default_rng(seed)
    theta = rng.normal(0, 0.4, (24, 3))
    theta[0] = (Rotation.from_euler("z", rng.uniform(-np.pi, np.pi)) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
                * Rotation.from_rotvec(rng.normal(0, 0.2, 3))).as_rotvec()
    trans = np.array([rng.uniform(-5, 5), rng.uniform(-5, 5), -0.9])
    joints = forward_kinematics(theta, trans, template_offsets(rng.uniform(1.5, 1.9), rng.uniform(0.9, 1.1, 23)))
    joints = joints + rng.normal(0, 0.02, joints.shape)  # the fit residual of fused joints
    pose = humanoid_pose(theta=theta, joints_m=joints, floor_z_m=-1.8)
    np.testing.assert_allclose(rebuild_world_joints(pose, -1.8), joints, atol=1e-9)
    # the same through float32 (what OSC carries): ~1e-6 m
    f32 = {k: getattr(pose, k).astype(np.float32) for k in ("root_pos_m", "root_quat_xyzw", "local_pos_m",
                                                             "local_quat_xyzw")}
    ju = rebuild_unity_joints(**f32)
    np.testing.assert_allclose(world_from_unity_points(ju, -1.8), joints, atol=1e-5)


def test_rotation_only_receiver_gets_the_solver_pose():
    """Applying only the rotations to rest offsets (an avatar with these proportions) gives FK(theta)."""
    rng = np.random.default_rng(7)
    theta = rng.normal(0, 0.4, (24, 3))
    theta[0] = heading_orientation(0.7)
    off = template_offsets(1.75)
    joints = forward_kinematics(theta, np.array([1.0, 2.0, -0.9]), off)
    pose = humanoid_pose(theta=theta, joints_m=joints + 0.01, floor_z_m=-1.8)
    rest_unity = off * [-1.0, 1.0, 1.0]
    rest_unity[0] = pose.local_pos_m[0]
    ju = rebuild_unity_joints(root_pos_m=pose.root_pos_m, root_quat_xyzw=pose.root_quat_xyzw,
                              local_pos_m=rest_unity, local_quat_xyzw=pose.local_quat_xyzw)
    got = world_from_unity_points(ju, -1.8)
    np.testing.assert_allclose(got - got[0], joints - joints[0], atol=1e-9)


def test_quaternions_are_unit_with_w_nonnegative():
    q = quat_xyzw(Rotation.random(50, random_state=3).as_matrix())
    np.testing.assert_allclose(np.linalg.norm(q, axis=-1), 1.0)
    assert (q[:, 3] >= 0).all()
