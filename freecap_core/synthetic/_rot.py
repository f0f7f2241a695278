"""Fast vectorised Euler-angle rotations for the simulator's hot paths (closed forms, no per-call overhead).

Agree with :mod:`scipy.spatial.transform` to ~1e-12 (tests/core/synthetic/test_synthetic_people.py).
Axis-angle conversions are in :mod:`freecap_core.geometry`.
"""

from __future__ import annotations

import numpy as np


def euler_zyx_to_matrix(euler_deg: np.ndarray) -> np.ndarray:
    """Extrinsic z-y-x Euler angles (..., 3) in degrees, columns (z, y, x) -> ``Rx(x) Ry(y) Rz(z)`` (..., 3, 3)."""
    e = np.deg2rad(np.asarray(euler_deg, float))
    cz, sz = np.cos(e[..., 0]), np.sin(e[..., 0])
    cy, sy = np.cos(e[..., 1]), np.sin(e[..., 1])
    cx, sx = np.cos(e[..., 2]), np.sin(e[..., 2])
    R = np.empty(e.shape[:-1] + (3, 3))
    # Rx Ry Rz
    R[..., 0, 0] = cy * cz
    R[..., 0, 1] = -cy * sz
    R[..., 0, 2] = sy
    R[..., 1, 0] = sx * sy * cz + cx * sz
    R[..., 1, 1] = -sx * sy * sz + cx * cz
    R[..., 1, 2] = -sx * cy
    R[..., 2, 0] = -cx * sy * cz + sx * sz
    R[..., 2, 1] = cx * sy * sz + sx * cz
    R[..., 2, 2] = cx * cy
    return R


def rot_z(angle_rad: np.ndarray) -> np.ndarray:
    """Rotations (..., 3, 3) about z by ``angle_rad`` (...)."""
    a = np.asarray(angle_rad, float)
    c, s = np.cos(a), np.sin(a)
    R = np.zeros(a.shape + (3, 3))
    R[..., 0, 0] = c
    R[..., 0, 1] = -s
    R[..., 1, 0] = s
    R[..., 1, 1] = c
    R[..., 2, 2] = 1.0
    return R
