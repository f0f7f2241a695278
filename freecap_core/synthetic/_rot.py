"""Fast vectorised rotation helpers for the simulator's hot paths (closed forms, no per-call overhead).

Agree with :mod:`scipy.spatial.transform` to ~1e-12 (tests/core/synthetic/test_people.py).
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


def matrix_to_rotvec(R: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> axis-angle (..., 3), angle in [0, pi] (via quaternions, Shepperd's method)."""
    m = np.asarray(R, float)
    shp = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], -1)
    k = np.argmax(diag, axis=-1)
    q = np.empty((len(m), 4))  # x, y, z, w
    # case w largest
    w = k == 3
    q[w, 3] = 1 + tr[w]
    q[w, 0] = m[w, 2, 1] - m[w, 1, 2]
    q[w, 1] = m[w, 0, 2] - m[w, 2, 0]
    q[w, 2] = m[w, 1, 0] - m[w, 0, 1]
    for i in range(3):
        sel = k == i
        j, l = (i + 1) % 3, (i + 2) % 3
        q[sel, i] = 1 - tr[sel] + 2 * m[sel, i, i]
        q[sel, j] = m[sel, j, i] + m[sel, i, j]
        q[sel, l] = m[sel, l, i] + m[sel, i, l]
        q[sel, 3] = m[sel, l, j] - m[sel, j, l]
    q /= np.linalg.norm(q, axis=-1, keepdims=True)
    q = np.where(q[:, 3:4] < 0, -q, q)
    vn = np.linalg.norm(q[:, :3], axis=-1)
    ang = 2.0 * np.arctan2(vn, q[:, 3])
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(vn > 1e-12, ang / vn, 2.0 / np.maximum(q[:, 3], 1e-12))
    return (q[:, :3] * scale[:, None]).reshape(shp + (3,))


def rotvec_to_matrix(rv: np.ndarray) -> np.ndarray:
    """Axis-angle (..., 3) -> rotation matrices (..., 3, 3) (Rodrigues)."""
    r = np.asarray(rv, float)
    th = np.linalg.norm(r, axis=-1)
    small = th < 1e-12
    k = r / np.where(small, 1.0, th)[..., None]
    K = np.zeros(r.shape[:-1] + (3, 3))
    K[..., 0, 1], K[..., 0, 2] = -k[..., 2], k[..., 1]
    K[..., 1, 0], K[..., 1, 2] = k[..., 2], -k[..., 0]
    K[..., 2, 0], K[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(th)[..., None, None]
    c = (1 - np.cos(th))[..., None, None]
    return np.eye(3) + s * K + c * (K @ K)
