"""The geometry floor: rotations, cross-product matrices, pinhole projection, rotation distances, SPD solves.

Every other module calls these instead of writing its own. Units: radians for rotation vectors,
metres for points, pixels for image coordinates. Camera poses are ``R_cam_from_world`` (3, 3) and
``t_cam_from_world`` (3,) metres: a world point X is ``R X + t`` in the camera frame (OpenCV
conventions, +z forward; see docs/conventions.md). Intrinsics ``K`` (3, 3) pixels, no distortion
(the lens model with distortion is :func:`freecap_core.camera.project_points`).

One function per concept, except where two call sites' arithmetic differs and the benchmark figures
depend on the exact bits; then each flavour is one named function here, never a private copy:

- rotation vector -> matrix: :func:`rotvec_to_matrix` (closed form; the IK solver, fusion's slerp),
  :func:`rotvec_to_matrix_scipy` (forward kinematics, metrics, synthetic cameras),
  :func:`opencv_rvec_to_matrix` (rvecs to and from OpenCV calls);
- matrix -> rotation vector: :func:`matrix_to_rotvec`, :func:`matrix_to_rotvec_shepperd` (the synthetic
  people), :func:`opencv_matrix_to_rvec`;
- rotation distance: :func:`rotation_angle` / :func:`geodesic_deg` (vectorised, atan2) and
  :func:`angle_between_deg` (one pair, acos);
- projection: :func:`project_pinhole` (one pose) and :func:`project_pinhole_uv` (N poses, hot path);
- fits: :func:`min_rotation` (smallest rotation between directions) and :func:`weighted_kabsch`
  (weighted rigid fit; the IK solver's swing start and the fuser's posed template).

Keep a function's operation order when editing it: the synthetic scenes and the matcher's hot paths
are bit-for-bit reproducible through them.
"""

from __future__ import annotations

import math

import cv2
import numpy as np
from scipy.linalg import lapack
from scipy.spatial.transform import Rotation

# --------------------------------------------------------------------------- rotations


def skew(v) -> np.ndarray:
    """Cross-product matrices (..., 3, 3) of vectors v (..., 3): ``skew(v) @ u == np.cross(v, u)``.

    >>> skew(np.array([1.0, 2.0, 3.0]))
    array([[ 0., -3.,  2.],
           [ 3.,  0., -1.],
           [-2.,  1.,  0.]])
    """
    v = np.asarray(v, dtype=float)
    S = np.zeros(v.shape[:-1] + (3, 3))
    S[..., 0, 1], S[..., 0, 2] = -v[..., 2], v[..., 1]
    S[..., 1, 0], S[..., 1, 2] = v[..., 2], -v[..., 0]
    S[..., 2, 0], S[..., 2, 1] = -v[..., 1], v[..., 0]
    return S


def rotvec_to_matrix(rotvec) -> np.ndarray:
    """Rotation vectors (..., 3) radians (axis times angle) -> rotation matrices (..., 3, 3).

    Rodrigues in closed form, R = I + a [r]x + b [r]x^2 with a = sin(θ)/θ, b = (1 - cos θ)/θ², and the
    series a = 1 - θ²/6, b = 1/2 - θ²/24 below θ = 1e-4 (exact to rounding there, no 0/0).

    >>> R = rotvec_to_matrix([0.0, 0.0, np.pi / 2])  # +90 deg about z: x -> y
    >>> np.round(R @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    r = np.asarray(rotvec, dtype=float)
    th2 = np.sum(r * r, axis=-1)
    th = np.sqrt(th2)
    small = th < 1e-4
    ths = np.where(small, 1.0, th)
    a = np.where(small, 1.0 - th2 / 6.0, np.sin(ths) / ths)
    b = np.where(small, 0.5 - th2 / 24.0, (1.0 - np.cos(ths)) / (ths * ths))
    x, y, z = r[..., 0], r[..., 1], r[..., 2]
    xx, yy, zz, xy, xz, yz = x * x, y * y, z * z, x * y, x * z, y * z
    R = np.empty(r.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - b * (yy + zz)
    R[..., 1, 1] = 1.0 - b * (xx + zz)
    R[..., 2, 2] = 1.0 - b * (xx + yy)
    R[..., 0, 1] = b * xy - a * z
    R[..., 1, 0] = b * xy + a * z
    R[..., 0, 2] = b * xz + a * y
    R[..., 2, 0] = b * xz - a * y
    R[..., 1, 2] = b * yz - a * x
    R[..., 2, 1] = b * yz + a * x
    return R


def matrix_to_rotvec(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) radians, angle in [0, π].

    Through the unit quaternion: w from the trace (w = sqrt(1 + tr) / 2, accurate while the angle
    is below ~148°); beyond that (tr < -0.7) Shepperd's largest-diagonal branch. At exactly π the
    sign of the axis is arbitrary (both vectors are the same rotation).

    >>> np.round(matrix_to_rotvec(rotvec_to_matrix([0.3, -0.2, 0.1])), 12) + 0.0
    array([ 0.3, -0.2,  0.1])
    """
    m = np.asarray(R, dtype=float)
    tr = m[..., 0, 0] + m[..., 1, 1] + m[..., 2, 2]
    q = np.stack([m[..., 2, 1] - m[..., 1, 2], m[..., 0, 2] - m[..., 2, 0], m[..., 1, 0] - m[..., 0, 1], 1.0 + tr], -1)
    big = tr < -0.7  # angle above ~148°: the w branch loses precision
    if np.any(big):
        mb = m[big]
        c = np.stack([
            np.stack([1 + 2 * mb[:, 0, 0] - tr[big], mb[:, 1, 0] + mb[:, 0, 1], mb[:, 2, 0] + mb[:, 0, 2],
                      mb[:, 2, 1] - mb[:, 1, 2]], -1),
            np.stack([mb[:, 1, 0] + mb[:, 0, 1], 1 + 2 * mb[:, 1, 1] - tr[big], mb[:, 2, 1] + mb[:, 1, 2],
                      mb[:, 0, 2] - mb[:, 2, 0]], -1),
            np.stack([mb[:, 2, 0] + mb[:, 0, 2], mb[:, 2, 1] + mb[:, 1, 2], 1 + 2 * mb[:, 2, 2] - tr[big],
                      mb[:, 1, 0] - mb[:, 0, 1]], -1),
        ], -2)  # (n, 3, 4): the x, y and z branches
        k = np.argmax(np.stack([mb[:, 0, 0], mb[:, 1, 1], mb[:, 2, 2]], -1), axis=-1)
        q[big] = c[np.arange(len(mb)), k]
    q = q / np.sqrt(np.sum(q * q, axis=-1, keepdims=True))
    q = np.where(q[..., 3:4] < 0, -q, q)
    vn = np.sqrt(np.sum(q[..., :3] ** 2, axis=-1))
    ang = 2.0 * np.arctan2(vn, q[..., 3])
    scale = np.where(vn > 1e-12, ang / np.maximum(vn, 1e-300), 2.0)
    return q[..., :3] * scale[..., None]


def rotvec_to_matrix_scipy(rotvec) -> np.ndarray:
    """Rotation vectors (..., 3) radians -> rotation matrices (..., 3, 3), by scipy's ``Rotation``.

    The same rotations as :func:`rotvec_to_matrix` (to ~1e-16) through scipy's quaternion route,
    which rounds differently: forward kinematics (:mod:`freecap_core.kinematics`) and the metrics
    use it, and the benchmark figures depend on its bits.

    >>> np.round(rotvec_to_matrix_scipy([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    rv = np.array(rotvec, dtype=float)  # a writable copy: scipy rejects read-only buffers
    return Rotation.from_rotvec(rv.reshape(-1, 3)).as_matrix().reshape(rv.shape[:-1] + (3, 3))


def matrix_to_rotvec_shepperd(R) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> rotation vectors (..., 3) radians, angle in [0, π].

    The quaternion always by Shepperd's method (the largest of w, x, y, z first). The same rotations
    as :func:`matrix_to_rotvec`, rounded differently: the synthetic scenes' joint rotations are
    written with it, and every benchmark scene depends on its bits.

    >>> np.round(matrix_to_rotvec_shepperd(rotvec_to_matrix([0.3, -0.2, 0.1])), 12) + 0.0
    array([ 0.3, -0.2,  0.1])
    """
    m = np.asarray(R, float)
    shp = m.shape[:-2]
    m = m.reshape(-1, 3, 3)
    tr = m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    diag = np.stack([m[:, 0, 0], m[:, 1, 1], m[:, 2, 2], tr], -1)
    k = np.argmax(diag, axis=-1)
    q = np.empty((len(m), 4))  # x, y, z, w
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


def opencv_rvec_to_matrix(rvec) -> np.ndarray:
    """OpenCV rotation vector (3,) radians -> rotation matrix (3, 3), by ``cv2.Rodrigues``.

    The arithmetic of OpenCV's own solvers (solvePnP, projectPoints): use it for rvecs that go to or
    come from an OpenCV call, so that a round trip through OpenCV is exact.

    >>> np.round(opencv_rvec_to_matrix([0.0, 0.0, np.pi / 2]) @ [1.0, 0.0, 0.0], 12) + 0.0
    array([0., 1., 0.])
    """
    return cv2.Rodrigues(np.asarray(rvec, np.float64).reshape(3, 1))[0]


def opencv_matrix_to_rvec(R) -> np.ndarray:
    """Rotation matrix (3, 3) -> OpenCV rotation vector (3,) radians, by ``cv2.Rodrigues``.

    OpenCV returns exactly zero for angles below ~1e-5 rad (~4e-8 relative error at 2e-5 rad) and
    loses ~1e-7 rad within 1e-7 of π: use :func:`matrix_to_rotvec` where those angles matter.

    >>> np.round(opencv_matrix_to_rvec(opencv_rvec_to_matrix([0.3, -0.2, 0.1])), 12) + 0.0
    array([ 0.3, -0.2,  0.1])
    """
    return cv2.Rodrigues(np.ascontiguousarray(R, np.float64))[0].ravel()


# --------------------------------------------------------------------------- rotation distances


def rotation_angle(R) -> np.ndarray:
    """Rotation angle (...,) radians in [0, π] of rotation matrices (..., 3, 3); NaN in, NaN out.

    ``atan2(|vee(R - R^T)|, tr R - 1)``: accurate near 0 and near π alike.

    >>> round(float(np.degrees(rotation_angle(rotvec_to_matrix([0.0, 0.0, np.pi / 2])))), 6)
    90.0
    """
    R = np.asarray(R, dtype=float)
    v = np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0], R[..., 1, 0] - R[..., 0, 1]], axis=-1)
    tr = R[..., 0, 0] + R[..., 1, 1] + R[..., 2, 2]
    return np.arctan2(np.linalg.norm(v, axis=-1), tr - 1.0)


def geodesic_deg(R_a, R_b) -> np.ndarray:
    """Geodesic distance (...,) degrees between rotation matrices (..., 3, 3): the angle of ``R_a^T R_b``.

    Vectorised and accurate at every angle (:func:`rotation_angle`); NaN in, NaN out.

    >>> round(float(geodesic_deg(np.eye(3), rotvec_to_matrix([0.0, np.radians(30.0), 0.0]))), 9)
    30.0
    """
    a = np.asarray(R_a, dtype=float)
    b = np.asarray(R_b, dtype=float)
    return np.degrees(rotation_angle(np.swapaxes(a, -1, -2) @ b))


def angle_between_deg(R_a, R_b) -> float:
    """Angle (degrees) between two rotation matrices (3, 3), ``acos((tr(R_a R_b^T) - 1) / 2)`` clipped.

    The cheap scalar form for one pair (the matcher's guards, the matching benchmark); it loses
    precision below ~1e-6 degrees, where :func:`geodesic_deg` does not.

    >>> round(angle_between_deg(np.eye(3), rotvec_to_matrix([np.radians(10.0), 0.0, 0.0])), 9)
    10.0
    """
    c = (float(np.trace(R_a @ R_b.T)) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


# --------------------------------------------------------------------------- projection


def project_pinhole(X, R, t, K) -> np.ndarray:
    """World points X (..., 3) metres under one pose (R (3, 3), t (3,) world->camera) -> pixels (..., 2).

    Pinhole, no distortion, ``u = K00 * x / z + K02`` (a true division, in this order); NaN for points
    1 mm or less in front of the camera. The single-pose projection of PnP and of the matcher.

    >>> K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
    >>> project_pinhole(np.array([[0.5, -0.25, 5.0], [0.0, 0.0, -1.0]]), np.eye(3), np.zeros(3), K)
    array([[740., 310.],
           [ nan,  nan]])
    """
    pc = np.asarray(X, float) @ np.asarray(R, float).T + np.asarray(t, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(pc[..., 2] > 1e-3, pc[..., 2], np.nan)
        return np.stack([K[0, 0] * pc[..., 0] / z + K[0, 2], K[1, 1] * pc[..., 1] / z + K[1, 2]], axis=-1)


def project_pinhole_uv(X, R, t, K) -> tuple[np.ndarray, np.ndarray]:
    """World points X (..., 3) metres under N poses R (N, 3, 3), t (N, 3) world->camera -> u, v (N, ...) pixels.

    Pinhole, no distortion, one K (3, 3) for all poses; NaN within 1 mm of the camera plane or behind
    it. One matmul and in-place scaling, the matcher's proposal-search hot path: ``pc = X R^T + t``,
    ``u = (x * (1 / z)) * K00 + K02`` in this order (it rounds differently from :func:`project_pinhole`).

    >>> K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
    >>> project_pinhole_uv(np.array([[[0.5, -0.25, 5.0]]]), np.eye(3)[None], np.zeros((1, 3)), K)
    (array([[[740.]]]), array([[[310.]]]))
    """
    shape = X.shape[:-1]
    pc = np.matmul(X.reshape(1, -1, 3), R.transpose(0, 2, 1))
    pc += t[:, None, :]
    z = pc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        iz = 1.0 / np.where(z > 1e-3, z, np.nan)
    u = pc[..., 0] * iz
    u *= K[0, 0]
    u += K[0, 2]
    v = pc[..., 1] * iz
    v *= K[1, 1]
    v += K[1, 2]
    return u.reshape((-1,) + shape), v.reshape((-1,) + shape)


def min_rotation(a, b) -> np.ndarray:
    """Smallest rotations (..., 3, 3) taking directions a onto b (..., 3) (any lengths > 0).

    R = I + [v]x + [v]x^2 / (1 + c) with v = a x b, c = a . b (unit a, b): Rodrigues about v by
    atan2(|v|, c) without trigonometry; antiparallel pairs (c near -1) turn by π about an axis
    perpendicular to a (any such axis is a smallest rotation).

    >>> R = min_rotation(np.array([1.0, 0, 0]), np.array([0, 0, -2.0]))
    >>> (np.round(R @ [1.0, 0, 0], 12) + 0.0).tolist()
    [0.0, 0.0, -1.0]
    >>> (np.round(min_rotation(np.array([1.0, 0, 0]), np.array([-1.0, 0, 0])) @ [1.0, 0, 0], 12) + 0.0).tolist()
    [-1.0, 0.0, 0.0]
    """
    a = a / np.maximum(np.sqrt(np.sum(a * a, axis=-1, keepdims=True)), 1e-12)
    b = b / np.maximum(np.sqrt(np.sum(b * b, axis=-1, keepdims=True)), 1e-12)
    ax, ay, az = a[..., 0], a[..., 1], a[..., 2]
    bx, by, bz = b[..., 0], b[..., 1], b[..., 2]
    x, y, z = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    c = ax * bx + ay * by + az * bz
    s2 = x * x + y * y + z * z
    anti = (s2 < 1e-18) & (c < 0)
    k = 1.0 / np.maximum(1.0 + c, 1e-12)
    xx, yy, zz, xy, xz, yz = k * x * x, k * y * y, k * z * z, k * x * y, k * x * z, k * y * z
    R = np.empty(a.shape[:-1] + (3, 3))
    R[..., 0, 0] = 1.0 - yy - zz
    R[..., 1, 1] = 1.0 - xx - zz
    R[..., 2, 2] = 1.0 - xx - yy
    R[..., 0, 1] = xy - z
    R[..., 1, 0] = xy + z
    R[..., 0, 2] = xz + y
    R[..., 2, 0] = xz - y
    R[..., 1, 2] = yz - x
    R[..., 2, 1] = yz + x
    if np.any(anti):  # π about a unit axis n perpendicular to a: R = 2 n n^T - I
        n = np.cross(a, np.where(np.abs(a[..., :1]) < 0.9, [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]))
        n = n / np.maximum(np.linalg.norm(n, axis=-1, keepdims=True), 1e-12)
        R = np.where(anti[..., None, None], 2.0 * n[..., :, None] * n[..., None, :] - np.eye(3), R)
    return R


def weighted_kabsch(src, dst, w, *, translate: bool = True):
    """Weighted rigid fits dst ~ R src + t per batch row: src, dst (P, n, 3), weights w (P, n) >= 0.

    Minimises sum_i w_i |R src_i + t - dst_i|^2 over rotations R (P, 3, 3) (proper: det +1) and,
    with ``translate``, translations t (P, 3) (else t = 0: a rotation about the origin, e.g. of
    bone vectors). Returns (R, t, singular values (P, 3) of the weighted cross-covariance,
    descending): points on one line leave the second one at ~0, which is how a caller tells a fit
    that does not fix the rotation.

    >>> src = np.array([[[1.0, 0, 0], [0, 1, 0], [0, 0, 1]]])
    >>> R, t, S = weighted_kabsch(src, src @ min_rotation(np.array([1.0, 0, 0]), np.array([0, 1.0, 0])).T + 2.0,
    ...                           np.ones((1, 3)))
    >>> (np.round(R[0] @ [1.0, 0, 0], 12) + 0.0).tolist(), np.round(t[0], 12).tolist()
    ([0.0, 1.0, 0.0], [2.0, 2.0, 2.0])
    """
    src = np.asarray(src, float)
    dst = np.asarray(dst, float)
    w = np.asarray(w, float)
    if translate:
        ws = np.maximum(w.sum(-1), 1e-12)
        cs = (src * w[..., None]).sum(-2) / ws[:, None]
        cd = (dst * w[..., None]).sum(-2) / ws[:, None]
        src, dst = src - cs[:, None], dst - cd[:, None]
    M = np.einsum("pn,pni,pnj->pij", w, dst, src)  # sum_i w_i dst_i src_i^T
    U, S, Vt = np.linalg.svd(M)
    d = np.sign(np.linalg.det(U @ Vt))
    D = np.ones(U.shape[:-1])
    D[..., -1] = np.where(d == 0, 1.0, d)
    R = (U * D[..., None, :]) @ Vt
    t = cd - np.einsum("pij,pj->pi", R, cs) if translate else np.zeros(R.shape[:-1])
    return R, t, S


# --------------------------------------------------------------------------- linear algebra


def spd_solve(H, g) -> np.ndarray:
    """Solve the symmetric positive-definite systems H (P, n, n) x = g (P, n) -> x (P, n).

    Cholesky (LAPACK posv: potrf and potrs in one call) per system, on the lower triangle of H: at n = 60-72
    about 1.8x faster than the batched LU of ``np.linalg.solve``; a system that is not numerically positive
    definite falls back to LU. Each (C-ordered) H is given to LAPACK as its transpose, which is Fortran-ordered
    (no reordering copy): its upper triangle is H's lower one.

    >>> spd_solve(np.array([[[4.0, 2.0], [2.0, 3.0]]]), np.array([[2.0, 1.0]]))
    array([[0.5, 0. ]])
    """
    out = np.empty(g.shape)
    for i in range(len(H)):
        _, out[i], info = lapack.dposv(H[i].T, g[i], lower=False)
        if info != 0:
            out[i] = np.linalg.solve(H[i], g[i])
    return out


__all__ = [
    "angle_between_deg", "geodesic_deg", "matrix_to_rotvec", "min_rotation", "weighted_kabsch", "matrix_to_rotvec_shepperd", "opencv_matrix_to_rvec",
    "opencv_rvec_to_matrix", "project_pinhole", "project_pinhole_uv", "rotation_angle", "rotvec_to_matrix",
    "rotvec_to_matrix_scipy", "skew", "spd_solve",
]
