"""The matcher's costs: person sizes, normalised re-projection costs, gated assignment, joint distances.

Pure functions of LiDAR joints, camera keypoints, poses and intrinsics. A normalised cost is the
score-weighted mean over a person's joints of min(distance / person size, 1), in [0, 1]: comparable
across people of any size in the image and across proposals. Also the small numeric helpers the
parts share (projection, subsampling, a fast median, rotation angles).
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..bodypose import NUM_PCM
from ..pnp import MIN_POINTS

MIN_JOINTS = MIN_POINTS  # joints a (LiDAR person, camera person) pair must share to be scored: what PnP needs
MEDIAN_PARTITION_AT = 256  # fast_median partitions arrays of at least this many values (a sort is cheaper below)
MAX_LM_POINTS = 80  # LM refinements use at most this many joints, evenly spread: 60-odd joints pin a pose as well as 300


def person_sizes(x2: np.ndarray, w2: np.ndarray) -> np.ndarray:
    """2D person size (D,) px: diagonal of the box of its weighted keypoints (at least 10 px)."""
    if len(x2) == 0:
        return np.zeros(0)
    m = (w2 > 0)[..., None]
    d = np.where(m, x2, -np.inf).max(1) - np.where(m, x2, np.inf).min(1)
    d = np.where(np.isfinite(d), d, 0.0)  # no weighted keypoint: -inf - inf
    return np.maximum(np.sqrt((d * d).sum(-1)), 10.0)


def reprojection_costs(proj: np.ndarray, w3: np.ndarray, x2: np.ndarray, w2: np.ndarray, size: np.ndarray,
                       min_joints: int = MIN_JOINTS, *, return_dist: bool = False):
    """Normalised re-projection cost of LiDAR people against camera people under N poses.

    proj (N, P, J, 2) projected LiDAR joints px (NaN behind the camera); w3 (P, J); x2 (D, J, 2)
    px; w2 (D, J); size (D,) px -> cost (N, P, D) in [0, 1]: the weighted mean over joints of
    min(distance / size, 1); 1 where fewer than ``min_joints`` joints are seen by both. With
    ``return_dist`` also the normalised per-joint distances (N, P, D, J).
    """
    N, P = proj.shape[:2]
    D = len(x2)
    if N == 0 or P == 0 or D == 0:
        return (np.ones((N, P, D)), np.ones((N, P, D, x2.shape[1] if x2.ndim == 3 else NUM_PCM))) if return_dist \
            else np.ones((N, P, D))
    W, sw, ok = pair_weights(w3, w2, min_joints)
    d = joint_distances(proj[..., 0], proj[..., 1], x2, size)       # (N, P, D, J)
    cost = np.where(ok[None], (d * W).sum(-1) / sw, 1.0)
    return (cost, d) if return_dist else cost


def pair_weights(w3: np.ndarray, w2: np.ndarray, min_joints: int):
    """Joint weights of every (LiDAR person, camera person) pair: W (P, D, J) = w3 w2, their sum
    sw (P, D) (at least 1e-12) and ok (P, D): at least ``min_joints`` joints seen by both."""
    W = w3[:, None, :] * w2[None]
    ok = ((w3[:, None, :] > 0) & (w2[None] > 0)).sum(-1) >= min_joints
    return W, np.maximum(W.sum(-1), 1e-12), ok


def joint_distances(u: np.ndarray, v: np.ndarray, x2: np.ndarray, size: np.ndarray) -> np.ndarray:
    """Normalised joint distances min(|proj - x| / size, 1) (..., P, D, J) of projected LiDAR joints
    u, v (..., P, J) px (NaN behind the camera: distance 1) against camera people x2 (D, J, 2) px of
    sizes (D,) px."""
    # the operations of sqrt(du * du + dv * dv) / size in this order, in place (no temporaries: ~35 % cheaper on the
    # (N, P, D, J) arrays of a proposal search, the same values)
    du = u[..., :, None, :] - x2[:, :, 0]
    dv = v[..., :, None, :] - x2[:, :, 1]
    du *= du
    dv *= dv
    du += dv
    d = np.sqrt(du, out=du)
    d /= size[:, None]
    return np.fmin(d, 1.0, out=d)  # fmin: NaN (behind the camera) -> 1




def assign(cost: np.ndarray, gate: float) -> tuple[np.ndarray, np.ndarray, float]:
    """Hungarian assignment on a (P, D) cost with gating -> (rows, cols, total).

    Pairs at or above ``gate`` are left unmatched; the total charges ``gate`` for every camera
    person left unmatched, so totals of different proposals for the same frame compare.
    """
    P, D = cost.shape
    if P == 0 or D == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64), gate * D
    c = np.minimum(cost, gate)
    r, k = linear_sum_assignment(c)
    keep = cost[r, k] < gate
    total = float(c[r, k].sum() + gate * (D - len(r)))
    return r[keep].astype(np.int64), k[keep].astype(np.int64), total


def gather_pairs(X3, w3, x2, w2, rows, cols, mask=None):
    """Pooled correspondences of matched pairs: (X (N, 3), x (N, 2)), pair by pair, joints in order (C-contiguous)."""
    if len(rows) == 0:
        return np.zeros((0, 3)), np.zeros((0, 2))
    m = (w3[rows] > 0) & (w2[cols] > 0)
    if mask is not None:
        m &= mask
    r, j = np.nonzero(m)  # one gather per side (the masked rows of X3[rows] without the (M, J, 3) copy)
    return X3[rows[r], j], x2[cols[r], j]



_SUBSAMPLE_IDX: dict[tuple[int, int], np.ndarray] = {}


def subsample(X, x, n):
    """At most n evenly spread rows of the correspondences (LM cost grows with the points; 60-odd
    joints of several people pin a pose as well as 300)."""
    N = len(X)
    if N <= n:
        return X, x
    idx = _SUBSAMPLE_IDX.get((N, n))
    if idx is None:
        if len(_SUBSAMPLE_IDX) > 4096:
            _SUBSAMPLE_IDX.clear()
        idx = _SUBSAMPLE_IDX[(N, n)] = np.linspace(0, N - 1, n).round().astype(np.int64)
    return X[idx], x[idx]  # fancy indexing copies: contiguous


def quantile80(v: np.ndarray) -> float:
    """np.quantile(v, 0.8) (linear interpolation) of a 1-D array by partial sort, without its overhead."""
    n = len(v)
    h = 0.8 * (n - 1)
    lo = int(h)
    hi = min(lo + 1, n - 1)
    p = np.partition(v, (lo, hi)) if hi > lo else np.partition(v, lo)
    a, b = float(p[lo]), float(p[hi])
    g = h - lo
    d = b - a
    return b - d * (1.0 - g) if g >= 0.5 else a + d * g  # numpy's lerp


def fast_median(v: np.ndarray) -> float:
    """np.median of a non-empty 1-D array of finite values without its overhead (the same value: the middle order
    statistic, or the mean of the two middle ones). A sort for short arrays (the steady-state path calls it per
    frame), a partial sort from :data:`MEDIAN_PARTITION_AT` values on (the static pool's pooled residuals)."""
    k = len(v)
    if k < MEDIAN_PARTITION_AT:
        s = np.sort(v)
    else:
        s = np.partition(v, (k // 2 - 1, k // 2) if k % 2 == 0 else k // 2)
    return float(s[k // 2]) if k % 2 else float(0.5 * (s[k // 2 - 1] + s[k // 2]))






def centre_distance(a, b) -> float:
    """Distance (m) between the camera centres of poses a and b ((R world->camera, t, ...))."""
    return float(np.linalg.norm(-a[0].T @ a[1] + b[0].T @ b[1]))


def same_branch(r, ref):
    """The rotation vector equivalent to ``r`` closest to ``ref`` (rvec charts wrap at pi)."""
    th = math.sqrt(float(r @ r))
    if th < 1e-9:
        return r
    axis = r / th
    best = r
    bd = float((r - ref) @ (r - ref))
    for k in (-1, 1):
        cand = axis * (th + 2 * np.pi * k)
        dc = float((cand - ref) @ (cand - ref))
        if dc < bd:
            best, bd = cand, dc
    return best
