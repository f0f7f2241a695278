"""The SMPL 24-joint kinematic tree, the COCO-17 keypoint set, and a template skeleton.

Rest pose conventions (SMPL's): T-pose, +y up, the subject faces +z, the subject's
left is at +x. All lengths in metres.

The template joint positions are *not* SMPL's licensed template: they are built from
published anthropometric proportions of body height H (Winter, "Biomechanics and Motor
Control of Human Movement", 4th ed., Fig. 4.1, segment lengths as fractions of H;
Drillis & Contini 1966), placed at SMPL's joint sites. Every length scales with H, and a
per-bone scale models build (long legs, broad shoulders).
"""

from __future__ import annotations

import numpy as np

from .errors import ShapeError

SMPL_JOINT_NAMES: tuple[str, ...] = (
    "pelvis", "left_hip", "right_hip", "spine1", "left_knee", "right_knee", "spine2",
    "left_ankle", "right_ankle", "spine3", "left_foot", "right_foot", "neck",
    "left_collar", "right_collar", "head", "left_shoulder", "right_shoulder",
    "left_elbow", "right_elbow", "left_wrist", "right_wrist", "left_hand", "right_hand",
)
NUM_JOINTS = 24
SMPL_PARENTS = np.array(
    [-1, 0, 0, 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 9, 9, 12, 13, 14, 16, 17, 18, 19, 20, 21],
    dtype=np.int64,
)
SMPL_JOINT_INDEX = {name: i for i, name in enumerate(SMPL_JOINT_NAMES)}

#: Bones are indexed by their child joint minus one: bone b connects
#: ``SMPL_PARENTS[b + 1]`` to joint ``b + 1``. 23 bones.
NUM_BONES = 23

#: Left/right mirror of each SMPL joint (for symmetry tests and flips).
SMPL_MIRROR = np.array(
    [0, 2, 1, 3, 5, 4, 6, 8, 7, 9, 11, 10, 12, 14, 13, 15, 17, 16, 19, 18, 21, 20, 23, 22],
    dtype=np.int64,
)


def _depths(parents: np.ndarray) -> np.ndarray:
    depth = np.zeros(len(parents), dtype=np.int64)
    for j in range(1, len(parents)):
        depth[j] = depth[parents[j]] + 1
    return depth


#: Depth of each joint in the tree (pelvis = 0); forward kinematics runs level by level.
SMPL_DEPTH = _depths(SMPL_PARENTS)
#: Joint indices grouped by depth, for level-wise vectorised kinematics.
SMPL_LEVELS: tuple[np.ndarray, ...] = tuple(
    np.flatnonzero(SMPL_DEPTH == d) for d in range(int(SMPL_DEPTH.max()) + 1)
)

# --------------------------------------------------------------------------- COCO-17
COCO17_NAMES: tuple[str, ...] = (
    "nose", "left_eye", "right_eye", "left_ear", "right_ear", "left_shoulder",
    "right_shoulder", "left_elbow", "right_elbow", "left_wrist", "right_wrist",
    "left_hip", "right_hip", "left_knee", "right_knee", "left_ankle", "right_ankle",
)
NUM_COCO = 17
COCO17_MIRROR = np.array([0, 2, 1, 4, 3, 6, 5, 8, 7, 10, 9, 12, 11, 14, 13, 16, 15], dtype=np.int64)

#: COCO keypoints that correspond directly to an SMPL joint: (coco index, smpl index).
#: Hips, knees, ankles, shoulders, elbows, wrists. Face points (nose, eyes, ears) have no
#: SMPL joint; SMPL's pelvis, neck and head are derived (see :func:`coco_to_smpl`).
COCO_TO_SMPL_DIRECT = np.array(
    [
        [11, 1], [12, 2], [13, 4], [14, 5], [15, 7], [16, 8],
        [5, 16], [6, 17], [7, 18], [8, 19], [9, 20], [10, 21],
    ],
    dtype=np.int64,
)
#: Derived joints: pelvis = mean of the hips; neck = mean of the shoulders; head = mean of
#: the ears (nose when both ears are missing).
COCO_DERIVED = {"pelvis": (11, 12), "neck": (5, 6), "head": (3, 4)}

#: SMPL-24 joint positions -> COCO-17 positions for the points SMPL lacks: the face
#: points are placed relative to the head joint by :func:`smpl_to_coco` using these
#: offsets in the head's local frame (metres per metre of body height: forward +z, up +y,
#: left +x; anthropometric head dimensions).
FACE_OFFSETS_PER_H = np.array(
    [
        [0.0, 0.005, 0.060],   # nose
        [0.018, 0.025, 0.045],  # left eye
        [-0.018, 0.025, 0.045],  # right eye
        [0.045, 0.010, 0.0],   # left ear
        [-0.045, 0.010, 0.0],  # right ear
    ]
)

# ----------------------------------------------------------------- template skeleton
# Absolute joint positions in the rest pose as fractions of body height H, feet on y=0.
# Heights: Winter Fig 4.1 (hip 0.530 H greater trochanter, joint centre ~0.50 H; knee
# 0.285 H; ankle 0.039 H; shoulder 0.818 H; chin 0.870 H; top of head 1.0 H).
# Lengths: upper arm 0.186 H, forearm 0.146 H, hand 0.108 H (joint at mid-hand),
# foot 0.152 H, shoulder breadth 0.259 H, hip joint separation ~0.10 H.
_REST_FRACTIONS = np.array(
    [
        [0.000, 0.530, 0.000],   # pelvis
        [0.050, 0.495, -0.005],  # left_hip
        [-0.050, 0.495, -0.005],  # right_hip
        [0.000, 0.590, -0.010],  # spine1
        [0.052, 0.285, 0.000],   # left_knee
        [-0.052, 0.285, 0.000],  # right_knee
        [0.000, 0.655, 0.000],   # spine2
        [0.052, 0.039, -0.020],  # left_ankle
        [-0.052, 0.039, -0.020],  # right_ankle
        [0.000, 0.690, 0.010],   # spine3
        [0.055, 0.012, 0.070],   # left_foot
        [-0.055, 0.012, 0.070],  # right_foot
        [0.000, 0.830, -0.005],  # neck
        [0.040, 0.790, 0.000],   # left_collar
        [-0.040, 0.790, 0.000],  # right_collar
        [0.000, 0.900, 0.020],   # head
        [0.105, 0.815, -0.005],  # left_shoulder
        [-0.105, 0.815, -0.005],  # right_shoulder
        [0.291, 0.815, -0.010],  # left_elbow
        [-0.291, 0.815, -0.010],  # right_elbow
        [0.437, 0.815, -0.005],  # left_wrist
        [-0.437, 0.815, -0.005],  # right_wrist
        [0.491, 0.815, -0.010],  # left_hand
        [-0.491, 0.815, -0.010],  # right_hand
    ]
)


def template_joints(height_m: float = 1.70) -> np.ndarray:
    """Rest-pose (T-pose) joint positions, (24, 3) metres, feet on y = 0, +y up, facing +z."""
    if not np.isfinite(height_m) or not 0.5 <= height_m <= 2.6:
        raise ShapeError(f"height_m: {height_m!r} is not a plausible body height (0.5-2.6 m)")
    return _REST_FRACTIONS * float(height_m)


def template_offsets(height_m=1.70, bone_scale=None) -> np.ndarray:
    """Rest-pose bone offsets parent -> child, (..., 24, 3) metres; row 0 (pelvis) is zero.

    ``height_m`` is a scalar or an array of shape (...) (one height per person);
    ``bone_scale`` is None or (..., 23) multiplying each bone's length (bone b ends at joint b+1).
    """
    h = np.asarray(height_m, dtype=float)
    if not np.all(np.isfinite(h)) or np.any((h < 0.5) | (h > 2.6)):
        raise ShapeError(f"height_m: {height_m!r} is not a plausible body height (0.5-2.6 m)")
    rest = _REST_FRACTIONS.copy()
    off = rest - rest[np.maximum(SMPL_PARENTS, 0)]
    off[0] = 0.0
    out = h[..., None, None] * off
    if bone_scale is not None:
        s = np.asarray(bone_scale, dtype=float)
        if s.shape[-1] != NUM_BONES:
            raise ShapeError(f"bone_scale: last axis must be {NUM_BONES}, got shape {s.shape}")
        scale = np.concatenate([np.ones(s.shape[:-1] + (1,)), s], axis=-1)
        out = out * scale[..., None]
    return out


#: Template bone lengths per metre of body height (23,), bone b ending at joint b + 1.
TEMPLATE_BONE_FRACTION = np.linalg.norm(template_offsets(1.0)[1:], axis=-1)
#: Unit rest direction of each template bone (23, 3), SMPL's y-up rest frame.
TEMPLATE_BONE_DIRECTIONS = template_offsets(1.0)[1:] / TEMPLATE_BONE_FRACTION[:, None]


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Lengths of the 23 bones from joint positions (..., 24, 3) -> (..., 23) metres."""
    j = np.asarray(joints, dtype=float)
    return np.linalg.norm(j[..., 1:, :] - j[..., SMPL_PARENTS[1:], :], axis=-1)


def coco_to_smpl(keypoints: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Map COCO-17 keypoints (..., 17, D) and scores (..., 17) onto SMPL-24 slots.

    Direct joints are copied; pelvis, neck and head are derived (mean of hips, of shoulders,
    of ears or the nose). Joints SMPL has but COCO lacks (spine, collars, feet, hands) get
    score 0 and NaN coordinates. Works for 2D pixels and 3D metres alike.
    """
    kp = np.asarray(keypoints, dtype=float)
    sc = np.asarray(scores, dtype=float)
    out = np.full(kp.shape[:-2] + (NUM_JOINTS, kp.shape[-1]), np.nan)
    osc = np.zeros(sc.shape[:-1] + (NUM_JOINTS,))
    out[..., COCO_TO_SMPL_DIRECT[:, 1], :] = kp[..., COCO_TO_SMPL_DIRECT[:, 0], :]
    osc[..., COCO_TO_SMPL_DIRECT[:, 1]] = sc[..., COCO_TO_SMPL_DIRECT[:, 0]]
    for name, (a, b) in COCO_DERIVED.items():
        j = SMPL_JOINT_INDEX[name]
        out[..., j, :] = 0.5 * (kp[..., a, :] + kp[..., b, :])
        osc[..., j] = np.minimum(sc[..., a], sc[..., b])
    # head from the nose when the ears are not seen
    head = SMPL_JOINT_INDEX["head"]
    use_nose = osc[..., head] < 0.5 * sc[..., 0]
    out[..., head, :] = np.where(use_nose[..., None], kp[..., 0, :], out[..., head, :])
    osc[..., head] = np.where(use_nose, sc[..., 0], osc[..., head])
    return out, osc


def smpl_to_coco(joints: np.ndarray, head_rotation: np.ndarray | None = None, height_m=1.70) -> np.ndarray:
    """Place COCO-17 keypoints from SMPL-24 joints (..., 24, 3) metres -> (..., 17, 3).

    Body keypoints copy their SMPL joint; face points are offsets from the head joint rotated
    by ``head_rotation`` (..., 3, 3) (the head's global rotation; identity = rest pose) and
    scaled by ``height_m``.
    """
    j = np.asarray(joints, dtype=float)
    out = np.empty(j.shape[:-2] + (NUM_COCO, 3))
    out[..., COCO_TO_SMPL_DIRECT[:, 0], :] = j[..., COCO_TO_SMPL_DIRECT[:, 1], :]
    h = np.asarray(height_m, dtype=float)[..., None, None]
    face = FACE_OFFSETS_PER_H * h  # (..., 5, 3) or (5, 3)
    if head_rotation is not None:
        face = np.einsum("...ij,...kj->...ki", head_rotation, np.broadcast_to(face, j.shape[:-2] + (5, 3)))
    out[..., 0:5, :] = j[..., SMPL_JOINT_INDEX["head"], None, :] + face
    return out
