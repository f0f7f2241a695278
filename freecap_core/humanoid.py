"""The standard humanoid rig: SMPL-24 onto Unity ``HumanBodyBones`` and Mixamo, and the Unity basis.

Written once here; ``docs/vmc.md`` and ``docs/exports.md`` refer to this module.

Bone mapping
------------
SMPL-24 has the topology of a Unity/Mixamo humanoid (pelvis, three spine joints, neck, head,
collars, arms, legs, toes), so every SMPL joint is one humanoid bone (:data:`HUMANOID_BONES`)::

    SMPL joint (index)           Unity HumanBodyBones         Mixamo (humanoid BVH)
    pelvis (0)                   Hips                         mixamorig:Hips
    left/right_hip (1, 2)        Left/RightUpperLeg           mixamorig:Left/RightUpLeg
    spine1 (3)                   Spine                        mixamorig:Spine
    left/right_knee (4, 5)       Left/RightLowerLeg           mixamorig:Left/RightLeg
    spine2 (6)                   Chest                        mixamorig:Spine1
    left/right_ankle (7, 8)      Left/RightFoot               mixamorig:Left/RightFoot
    spine3 (9)                   UpperChest                   mixamorig:Spine2
    left/right_foot (10, 11)     Left/RightToes               mixamorig:Left/RightToeBase
    neck (12)                    Neck                         mixamorig:Neck
    left/right_collar (13, 14)   Left/RightShoulder           mixamorig:Left/RightShoulder
    head (15)                    Head                         mixamorig:Head
    left/right_shoulder (16, 17) Left/RightUpperArm           mixamorig:Left/RightArm
    left/right_elbow (18, 19)    Left/RightLowerArm           mixamorig:Left/RightForeArm
    left/right_wrist (20, 21)    Left/RightHand               mixamorig:Left/RightHand
    left/right_hand (22, 23)     Left/RightMiddleProximal     mixamorig:Left/RightHandMiddle1

SMPL's ``hand`` joint sits at the knuckles, where the middle finger's first bone starts, hence
``MiddleProximal`` / ``HandMiddle1``; Unity's hierarchy (UpperChest -> Shoulder, Neck) and
Mixamo's (Spine2 -> Shoulder, Neck) have SMPL's parents, so local rotations carry over one to one.

Change of basis: FreeCap world -> Unity
---------------------------------------
FreeCap's world is the LiDAR frame: right-handed, **z up, x forward, y left**, metres
(``docs/conventions.md``). Unity is left-handed, **y up, z forward, x right**, metres. A world
point ``p`` is, in Unity (:data:`R_UNITY_FROM_WORLD`, a reflection, det -1)::

    unity = (-p_y, p_z - floor_z_m, p_x)

``floor_z_m`` is the floor's world z (the LiDAR is that far above it; the synthetic scenes put it
at 1.8 m, so -1.8), so Unity's y = 0 is the floor. FreeCap forward (+x) is Unity forward (+z).

Rotations. The SMPL template (and every FreeCap local frame) is right-handed, y up, facing +z,
the subject's left at +x; a Unity humanoid's rest (T-pose, identity local rotations) is y up,
facing +z, the subject's left at -x: the same physical axes with x mirrored,
:data:`M_UNITY_FROM_TEMPLATE` = diag(-1, 1, 1). A world rotation ``G`` (template -> world) is the
Unity rotation ``M_w G M_t`` and a local one ``R`` (parent -> child frame) is ``M_t R M_t``: both
products of two reflections, proper rotations. Unity composes quaternions with the usual formula
on its own coordinates, so these are Unity's ``Quaternion(x, y, z, w)`` as they are. For a
quaternion ``(x, y, z, w)`` of ``R`` the local one is ``(x, -y, -z, w)``.

Worked example (``tests/core/test_humanoid.py``): an upright person facing world -y (yaw 0,
``theta[0] = Rx(+90 deg)``) faces Unity +x, so the Hips' Unity rotation is ``Ry(+90 deg)`` =
``(0, 0.7071, 0, 0.7071)``; a left upper arm raised by ``Rz(+90 deg)`` in SMPL is
``Rz(-90 deg)`` = ``(0, 0, -0.7071, 0.7071)`` in Unity, taking the rest direction -x to +y (up).

The pose a receiver gets (:func:`humanoid_pose`)
------------------------------------------------
- **Root** (``/VMC/Ext/Root/Pos``): the point on the floor under the pelvis, identity rotation.
- **Hips**: local position ``(0, pelvis height above the floor, 0)``, local rotation = the
  pelvis's Unity rotation (heading included).
- **Other bones**: local rotation = SMPL's local rotation ``theta[j]`` in Unity's basis (the solver's
  fit, with the twists joints cannot show); local position = this frame's bone vector (fused joint
  minus parent joint) in the parent bone's frame.

Bone lengths vary per frame on purpose: the local positions carry the fused joints of this frame,
so a receiver that applies positions and rotations (``rebuild`` below, EVMC4U's bone-position
sync, Blender add-ons) gets FreeCap's joints back exactly (float32 on the wire: ~1e-6 m), while one
that keeps its avatar's own bone lengths and applies only rotations gets the solver's pose on its
own proportions (its joints then differ by the proportions and the fit residual ``fit_err_m``).
A fixed rig could not meet both: the fused joints' bone lengths wander by millimetres from frame
to frame, so fixed offsets plus rotations would not reproduce them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ShapeError, check_array
from .geometry import rotvec_to_matrix
from .kinematics import forward_kinematics_from_matrices
from .skeleton import NUM_JOINTS, SMPL_LEVELS, SMPL_PARENTS

#: (Unity HumanBodyBones name, Mixamo name) of each SMPL-24 joint, in SMPL order.
HUMANOID_BONES: tuple[tuple[str, str], ...] = (
    ("Hips", "mixamorig:Hips"),
    ("LeftUpperLeg", "mixamorig:LeftUpLeg"),
    ("RightUpperLeg", "mixamorig:RightUpLeg"),
    ("Spine", "mixamorig:Spine"),
    ("LeftLowerLeg", "mixamorig:LeftLeg"),
    ("RightLowerLeg", "mixamorig:RightLeg"),
    ("Chest", "mixamorig:Spine1"),
    ("LeftFoot", "mixamorig:LeftFoot"),
    ("RightFoot", "mixamorig:RightFoot"),
    ("UpperChest", "mixamorig:Spine2"),
    ("LeftToes", "mixamorig:LeftToeBase"),
    ("RightToes", "mixamorig:RightToeBase"),
    ("Neck", "mixamorig:Neck"),
    ("LeftShoulder", "mixamorig:LeftShoulder"),
    ("RightShoulder", "mixamorig:RightShoulder"),
    ("Head", "mixamorig:Head"),
    ("LeftUpperArm", "mixamorig:LeftArm"),
    ("RightUpperArm", "mixamorig:RightArm"),
    ("LeftLowerArm", "mixamorig:LeftForeArm"),
    ("RightLowerArm", "mixamorig:RightForeArm"),
    ("LeftHand", "mixamorig:LeftHand"),
    ("RightHand", "mixamorig:RightHand"),
    ("LeftMiddleProximal", "mixamorig:LeftHandMiddle1"),
    ("RightMiddleProximal", "mixamorig:RightHandMiddle1"),
)
#: Unity ``HumanBodyBones`` names in SMPL-24 order (what ``/VMC/Ext/Bone/Pos`` carries).
UNITY_BONE_NAMES: tuple[str, ...] = tuple(u for u, _ in HUMANOID_BONES)
#: Mixamo joint names in SMPL-24 order (the humanoid BVH's joints).
MIXAMO_JOINT_NAMES: tuple[str, ...] = tuple(m for _, m in HUMANOID_BONES)
#: Unity bone name -> SMPL joint index.
UNITY_BONE_INDEX = {n: i for i, n in enumerate(UNITY_BONE_NAMES)}

#: (3, 3) FreeCap world vectors -> Unity vectors: unity = (-y, z, x). A reflection (det -1).
R_UNITY_FROM_WORLD = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]])
#: (3, 3) SMPL template / local-frame vectors -> Unity rest-frame vectors: x mirrored (det -1).
M_UNITY_FROM_TEMPLATE = np.diag([-1.0, 1.0, 1.0])
#: Default floor height in the world (m): the synthetic scenes' LiDAR is 1.8 m above the ground.
DEFAULT_FLOOR_Z_M = -1.8


def unity_from_world_points(points_m: np.ndarray, floor_z_m: float = DEFAULT_FLOOR_Z_M) -> np.ndarray:
    """World points (..., 3) metres -> Unity points (..., 3) metres, y = 0 on the floor.

    >>> unity_from_world_points(np.array([1.0, 2.0, -0.8])).round(3).tolist()
    [-2.0, 1.0, 1.0]
    """
    p = np.asarray(points_m, dtype=float) @ R_UNITY_FROM_WORLD.T
    p[..., 1] -= floor_z_m
    return p


def world_from_unity_points(points_m: np.ndarray, floor_z_m: float = DEFAULT_FLOOR_Z_M) -> np.ndarray:
    """Unity points (..., 3) metres -> world points (..., 3) metres (inverse of :func:`unity_from_world_points`)."""
    p = np.array(points_m, dtype=float)
    p[..., 1] += floor_z_m
    return p @ R_UNITY_FROM_WORLD  # the inverse of an orthogonal matrix is its transpose


def unity_from_world_rotation(rot_world: np.ndarray) -> np.ndarray:
    """Global rotations (..., 3, 3) template -> world into Unity's: ``M_w @ G @ M_t``."""
    return R_UNITY_FROM_WORLD @ np.asarray(rot_world, dtype=float) @ M_UNITY_FROM_TEMPLATE


def unity_from_local_rotation(rot_local: np.ndarray) -> np.ndarray:
    """Local rotations (..., 3, 3) in FreeCap's (SMPL) basis -> Unity's: ``M_t @ R @ M_t``."""
    return M_UNITY_FROM_TEMPLATE @ np.asarray(rot_local, dtype=float) @ M_UNITY_FROM_TEMPLATE


def quat_xyzw(rot: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) ``(x, y, z, w)``, w >= 0."""
    r = np.asarray(rot, dtype=float)
    q = Rotation.from_matrix(r.reshape(-1, 3, 3)).as_quat().reshape(r.shape[:-2] + (4,))
    return np.where(q[..., 3:4] < 0, -q, q)


def matrix_from_quat_xyzw(quat: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) ``(x, y, z, w)`` (normalised here) -> rotation matrices (..., 3, 3)."""
    q = np.asarray(quat, dtype=float)
    n = np.linalg.norm(q, axis=-1, keepdims=True)
    if np.any(n < 1e-6):
        raise ShapeError("quaternion: zero norm")
    return Rotation.from_quat((q / n).reshape(-1, 4)).as_matrix().reshape(q.shape[:-1] + (3, 3))


@dataclass(frozen=True)
class HumanoidPose:
    """People's poses on the Unity humanoid rig (Unity frame, metres; see the module docstring).

    root_pos_m (..., 3) the root (the floor under the pelvis) in Unity world; root_quat_xyzw
    (..., 4) its rotation (identity); local_pos_m (..., 24, 3) each bone's local position in its
    parent's frame (the Hips': in the root's); local_quat_xyzw (..., 24, 4) local rotations; bone
    i is ``UNITY_BONE_NAMES[i]`` (SMPL joint i). ``pose[k]`` is person k's pose of a batch.
    """

    root_pos_m: np.ndarray
    root_quat_xyzw: np.ndarray
    local_pos_m: np.ndarray
    local_quat_xyzw: np.ndarray

    def __getitem__(self, k) -> HumanoidPose:
        return HumanoidPose(self.root_pos_m[k], self.root_quat_xyzw[k], self.local_pos_m[k], self.local_quat_xyzw[k])


def humanoid_pose(*, theta: np.ndarray, joints_m: np.ndarray,
                  floor_z_m: float = DEFAULT_FLOOR_Z_M) -> HumanoidPose:
    """The Unity humanoid pose of people from SMPL ``theta`` (..., 24, 3) rad and world ``joints_m`` (..., 24, 3) m.

    Rotations come from ``theta`` (``theta[..., 0, :]`` the global orientation), positions from
    ``joints_m`` (``PersonResult.joints``), so :func:`rebuild_world_joints` returns ``joints_m``.
    Leading axes (people) carry over to every field of the result (vectorised: one call per frame).
    """
    th = np.asarray(theta, dtype=float)
    j = np.asarray(joints_m, dtype=float)
    if th.shape[-2:] != (NUM_JOINTS, 3) or j.shape != th.shape:
        raise ShapeError(f"theta {th.shape} and joints_m {j.shape}: expected the same shape (..., 24, 3)")
    if not (np.all(np.isfinite(th)) and np.all(np.isfinite(j))):
        raise ShapeError("theta, joints_m: contain NaN or inf")
    local = rotvec_to_matrix(th)  # (..., 24, 3, 3) SMPL basis
    _, glob = forward_kinematics_from_matrices(local, np.zeros(3), np.zeros((NUM_JOINTS, 3)))  # global rotations
    q_glob = unity_from_world_rotation(glob)  # Unity global rotations of the bones
    q_local = unity_from_local_rotation(local)
    q_local[..., 0, :, :] = q_glob[..., 0, :, :]  # the Hips' local rotation is relative to the (identity) root
    ju = unity_from_world_points(j, floor_z_m)
    root = ju[..., 0, :].copy()
    root[..., 1] = 0.0
    local_pos = np.empty(ju.shape)
    local_pos[..., 0, :] = ju[..., 0, :] - root
    par = SMPL_PARENTS[1:]
    # Q_parent^T (p - p_parent)
    local_pos[..., 1:, :] = np.einsum("...nji,...nj->...ni", q_glob[..., par, :, :], ju[..., 1:, :] - ju[..., par, :])
    root_q = np.zeros(root.shape[:-1] + (4,))
    root_q[..., 3] = 1.0
    return HumanoidPose(root_pos_m=root, root_quat_xyzw=root_q, local_pos_m=local_pos,
                        local_quat_xyzw=quat_xyzw(q_local))


def rebuild_unity_joints(*, root_pos_m: np.ndarray, root_quat_xyzw: np.ndarray, local_pos_m: np.ndarray,
                         local_quat_xyzw: np.ndarray) -> np.ndarray:
    """What a receiver computes: bone positions (24, 3) in Unity world from the root and the local transforms.

    ``p_bone = p_parent + Q_parent @ local_pos``, ``Q_bone = Q_parent @ local_rot``, starting at the
    root (the Hips' parent). Inputs as in :class:`HumanoidPose`; quaternions need not be unit.
    """
    rp = check_array("root_pos_m", root_pos_m, shape=(3,))
    rq = matrix_from_quat_xyzw(check_array("root_quat_xyzw", root_quat_xyzw, shape=(4,)))
    lp = check_array("local_pos_m", local_pos_m, shape=(NUM_JOINTS, 3))
    lr = matrix_from_quat_xyzw(check_array("local_quat_xyzw", local_quat_xyzw, shape=(NUM_JOINTS, 4)))
    pos = np.empty((NUM_JOINTS, 3))
    glob = np.empty((NUM_JOINTS, 3, 3))
    pos[0] = rp + rq @ lp[0]
    glob[0] = rq @ lr[0]
    for level in SMPL_LEVELS[1:]:
        par = SMPL_PARENTS[level]
        pos[level] = pos[par] + np.einsum("nij,nj->ni", glob[par], lp[level])
        glob[level] = glob[par] @ lr[level]
    return pos


def rebuild_world_joints(pose: HumanoidPose, floor_z_m: float = DEFAULT_FLOOR_Z_M) -> np.ndarray:
    """World joints (24, 3) metres rebuilt from a :class:`HumanoidPose` (the receiver's view, back in FreeCap's frame)."""
    ju = rebuild_unity_joints(root_pos_m=pose.root_pos_m, root_quat_xyzw=pose.root_quat_xyzw,
                              local_pos_m=pose.local_pos_m, local_quat_xyzw=pose.local_quat_xyzw)
    return world_from_unity_points(ju, floor_z_m)


__all__ = [
    "HUMANOID_BONES", "UNITY_BONE_NAMES", "MIXAMO_JOINT_NAMES", "UNITY_BONE_INDEX", "R_UNITY_FROM_WORLD",
    "M_UNITY_FROM_TEMPLATE", "DEFAULT_FLOOR_Z_M", "HumanoidPose", "humanoid_pose", "rebuild_unity_joints",
    "rebuild_world_joints", "unity_from_world_points", "world_from_unity_points", "unity_from_world_rotation",
    "unity_from_local_rotation", "quat_xyzw", "matrix_from_quat_xyzw",
]
