"""Forward kinematics of the SMPL-24 skeleton, vectorised over any leading batch axes.

Conventions: ``theta`` (..., 24, 3) are per-joint axis-angle rotations (radians) in SMPL's
kinematic tree, each relative to its parent; ``theta[..., 0, :]`` is the global orientation
mapping the y-up template into the world frame. ``root_m`` (..., 3) is the pelvis position
in the world (LiDAR) frame, metres. Joint positions follow
``p_j = p_parent + G_parent @ offset_j`` and ``G_j = G_parent @ R_j``.

The world frame is the LiDAR's and is z-up; :data:`TEMPLATE_TO_ZUP` is the rotation that
stands a y-up template upright in it, facing world -y.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from .errors import ShapeError
from .geometry import rotvec_to_matrix_scipy
from .skeleton import NUM_JOINTS, SMPL_LEVELS, SMPL_PARENTS

#: Rotation (3, 3) taking the SMPL template's +y (up) to world +z: +90 deg about x.
TEMPLATE_TO_ZUP = Rotation.from_euler("x", 90, degrees=True).as_matrix()


def heading_orientation(yaw_rad) -> np.ndarray:
    """Global orientation (..., 3) axis-angle for an upright person turned ``yaw_rad`` about world z.

    Yaw 0 faces world -y (the template's +z after :data:`TEMPLATE_TO_ZUP`); positive yaw turns
    counter-clockwise seen from above.
    """
    yaw = np.asarray(yaw_rad, dtype=float)
    rz = Rotation.from_euler("z", yaw.reshape(-1, 1))  # (N, 1): one angle per rotation
    r = rz * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    return r.as_rotvec().reshape(yaw.shape + (3,))


def forward_kinematics(
    theta: np.ndarray,
    root_m: np.ndarray,
    offsets_m: np.ndarray,
    *,
    return_rotations: bool = False,
):
    """Joint positions (..., 24, 3) metres (world frame) from pose, root position and bone offsets.

    theta: (..., 24, 3) axis-angle, radians. root_m: (..., 3) pelvis position, metres.
    offsets_m: (..., 24, 3) rest-pose parent->child offsets (see
    :func:`freecap_core.skeleton.template_offsets`), broadcast against theta's batch axes.
    With ``return_rotations`` also returns the global joint rotations (..., 24, 3, 3).

    >>> import numpy as np
    >>> from freecap_core.skeleton import template_offsets
    >>> j = forward_kinematics(np.zeros((24, 3)), np.zeros(3), template_offsets(1.7))
    >>> round(float(j[15, 1] - j[0, 1]), 3)  # head above pelvis in the rest pose, metres
    0.629
    """
    theta = np.asarray(theta, dtype=float)
    if theta.shape[-2:] != (NUM_JOINTS, 3):
        raise ShapeError(f"theta: expected shape (..., 24, 3), got {theta.shape}")
    pos, glob = forward_kinematics_from_matrices(rotvec_to_matrix_scipy(theta), root_m, offsets_m)
    if return_rotations:
        return pos, glob
    return pos


def forward_kinematics_from_matrices(local: np.ndarray, root_m: np.ndarray, offsets_m: np.ndarray):
    """Forward kinematics from local rotation matrices (..., 24, 3, 3) -> (joints (..., 24, 3) m, global rotations).

    The recursion of :func:`forward_kinematics` without the axis-angle conversion, level by
    level of the tree (vectorised over the batch and over the joints of one level).
    """
    local = np.asarray(local, dtype=float)
    if local.shape[-3:] != (NUM_JOINTS, 3, 3):
        raise ShapeError(f"local rotations: expected shape (..., 24, 3, 3), got {local.shape}")
    batch = local.shape[:-3]
    root = np.broadcast_to(np.asarray(root_m, dtype=float), batch + (3,))
    offsets = np.broadcast_to(np.asarray(offsets_m, dtype=float), batch + (NUM_JOINTS, 3))
    glob = np.empty_like(local)
    pos = np.empty(batch + (NUM_JOINTS, 3))
    glob[..., 0, :, :] = local[..., 0, :, :]
    pos[..., 0, :] = root
    for level in SMPL_LEVELS[1:]:
        par = SMPL_PARENTS[level]
        gp = glob[..., par, :, :]
        glob[..., level, :, :] = gp @ local[..., level, :, :]
        pos[..., level, :] = pos[..., par, :] + np.einsum("...ij,...j->...i", gp, offsets[..., level, :])
    return pos, glob
