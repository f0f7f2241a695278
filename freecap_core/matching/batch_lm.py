"""Many camera poses refined at once: one vectorised Levenberg-Marquardt over a batch of PnP problems.

The refits evaluate their objective at a candidate (clock offset, focal length) by refining one pose per
window record (``clock_offset_focal.calib_cost_steps``): ~15 small PnP problems of 50-150 joints each, all from
close starts (the records' tracked poses). One OpenCV ``solvePnPRefineLM`` call costs ~150-240 us of which the
projection and its Jacobian are ~30 us: the solver's fixed cost per call. :func:`refine_poses_lm` fits all of
them together in numpy -- the records padded to one (B, N) array, each with its own damping, acceptance and
convergence -- so the per-call cost is paid once per candidate instead of once per record.

Objective and model, per problem b: the sum over its joints of the squared re-projection error (px^2),

    e_bn = pi(K (R_b X_bn + t_b)) - x_bn,      C_b = sum_n |e_bn|^2,

the same objective as ``cv2.solvePnPRefineLM`` (no weights, no robust loss, no distortion), so at convergence
both land on the same minimum (to the solvers' tolerances). Parametrisation: the camera-frame point rotated,
R <- exp([w]x) R, t <- exp([w]x) t + dt (6 parameters per problem; dP/dw = -[P]x for P = R X + t). Residuals are
taken in units of 1 / fx about the principal point (the pixel cost / fx^2: the LM step does not depend on the
scale; v is scaled by fy / fx when they differ), so with xn = P_x / P_z, yn = P_y / P_z, iz = 1 / P_z:

    du/dw = (-xn yn, 1 + xn^2, -yn),     du/dt = (iz, 0, -xn iz),
    dv/dw = (-(1 + yn^2), xn yn, xn),   dv/dt = (0, iz, -yn iz).

Each iteration solves (J^T J + lambda diag(J^T J)) d = -J^T e per problem (Marquardt's scaling, lambda from
:data:`LAMBDA0`), takes the step where it lowers C_b (lambda / 10) and keeps the pose otherwise (lambda x 10). A
problem stops when a step (taken or not) changes C_b by less than ``rel_tol`` of it or moves no parameter by
``step_tol``, or its damping passes 1e12; the loop ends when all have stopped or after ``iterations``.
Deterministic: fixed operations on the inputs (no clock, no random); a problem's fit does not depend on its
batch-mates beyond rounding (each solve is its own; padding rows are exact zeros, but the sums' order may change).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..pnp import MIN_POINTS

LAMBDA0 = 1e-3  # initial Marquardt damping (a close start: nearly Gauss-Newton from the first step)
REL_TOL = 1e-10  # a step changing the cost by less than this fraction of it: converged
STEP_TOL = 1e-10  # ... or changing no parameter (rad, m) by more than this


def rotations_from_rotvecs(w: np.ndarray) -> np.ndarray:
    """Rotation matrices (B, 3, 3) of rotation vectors w (B, 3) radians (Rodrigues' formula, exact at 0)."""
    theta = np.sqrt((w * w).sum(-1))
    small = theta < 1e-12
    th = np.where(small, 1.0, theta)
    k = w / th[:, None]
    s = np.where(small, 0.0, np.sin(theta))[:, None, None]
    c1 = np.where(small, 0.0, 1.0 - np.cos(theta))[:, None, None]
    kx = np.zeros((len(w), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2] = -k[:, 2], k[:, 1]
    kx[:, 1, 0], kx[:, 1, 2] = k[:, 2], -k[:, 0]
    kx[:, 2, 0], kx[:, 2, 1] = -k[:, 1], k[:, 0]
    return np.eye(3) + s * kx + c1 * (kx @ kx)


def _residuals_jacobian(Xh, xn_obs, mf, T, want_jac: bool = True):
    """Normalised residuals e (B, N, 2), costs C (B,) (normalised units^2) and, with ``want_jac``, J (B, N, 2, 6)
    of poses T (B, 4, 3) = [R | t]^T (so that P = Xh @ T = R X + t), against the increment (w, dt) of
    R <- exp([w]x) R, t <- exp([w]x) t + dt (the whole camera-frame point rotated: dP/dw = -[P]x).

    Xh (B, N, 4) homogeneous world points; xn_obs (B, N, 2) the pixels in normalised coordinates
    ((u - cx) / fx, (v - cy) / fx: one scale, so that the cost is the pixel cost / fx^2 when fx = fy); mf (B, N)
    1 at real joints, 0 at padding (whose rows are then 0). The projection is ``cv2.projectPoints``' (1 / z for
    any z != 0, behind the camera too); C is inf where not finite. With xn = X / Z, yn = Y / Z, iz = 1 / Z:

        du/dw = (-xn yn, 1 + xn^2, -yn),     du/dt = (iz, 0, -xn iz),
        dv/dw = (-(1 + yn^2), xn yn, xn),   dv/dt = (0, iz, -yn iz)."""
    P = Xh @ T
    z = P[..., 2]
    iz = mf / np.where(z != 0.0, z, 1.0)
    xn = P[..., 0] * iz
    yn = P[..., 1] * iz
    e = np.empty(xn_obs.shape)
    np.subtract(xn, xn_obs[..., 0], out=e[..., 0])
    np.subtract(yn, xn_obs[..., 1], out=e[..., 1])
    ef = e.reshape(len(e), -1)
    C = np.einsum("bi,bi->b", ef, ef)
    C[~np.isfinite(C)] = np.inf
    if not want_jac:
        return e, C, None
    xy = xn * yn
    J = np.empty(xn_obs.shape[:2] + (2, 6))
    np.negative(xy, out=J[..., 0, 0])
    np.add(mf, xn * xn, out=J[..., 0, 1])
    np.negative(yn, out=J[..., 0, 2])
    J[..., 0, 3] = iz
    J[..., 0, 4] = 0.0
    np.negative(xn * iz, out=J[..., 0, 5])
    np.negative(mf + yn * yn, out=J[..., 1, 0])
    J[..., 1, 1] = xy
    J[..., 1, 2] = xn
    J[..., 1, 3] = 0.0
    J[..., 1, 4] = iz
    np.negative(yn * iz, out=J[..., 1, 5])
    return e, C, J


def refine_poses_lm(Xs, xs, K: np.ndarray, Rs, ts, *, iterations: int = 10, rel_tol: float = REL_TOL,
                    step_tol: float = STEP_TOL) -> list:
    """Levenberg-Marquardt refinement of B camera poses at once -> a list of B (R (3, 3), t (3,)) or None.

    Xs: B world-point arrays (N_b, 3) m; xs: their pixels (N_b, 2) px; K (3, 3) px shared by all (no distortion);
    Rs, ts: the start poses (R_cam_from_world (3, 3), t_cam_from_world (3,) m), world -> camera as OpenCV's.
    Each problem is fitted on its own finite correspondences, minimising its summed squared re-projection error
    in pixels (the objective of ``pnp.refine_lm``); a problem with fewer than ``pnp.MIN_POINTS`` finite joints, a
    start whose cost is not finite, or a non-finite result gives None. ``iterations``: at most this many LM
    iterations (each: one projection and Jacobian of the whole batch, one batched 6x6 solve). A pose returned
    never costs more than its start.
    """
    return refine_packed_lm(pack_problems(Xs, xs), K, Rs, ts, iterations=iterations, rel_tol=rel_tol,
                            step_tol=step_tol)


@dataclass(frozen=True)
class PackedProblems:
    """B PnP problems' correspondences padded to one array (built once, refined at many K and starts).

    count: B; keep (nb,) int: the problems with at least ``pnp.MIN_POINTS`` finite joints, in order; counts (nb,)
    int: their finite joints (a problem's rows come first, padding after them); dropped (nb,) bool: a problem
    had non-finite rows (left out); Xh (nb, N, 4) homogeneous world points m (0 at padding); x (nb, N, 2) px (0 at
    padding); mf (nb, N) 1 at real joints, 0 at padding."""

    count: int
    keep: np.ndarray
    counts: np.ndarray
    dropped: np.ndarray
    Xh: np.ndarray
    x: np.ndarray
    mf: np.ndarray


def pack_problems(Xs, xs) -> PackedProblems:
    """:class:`PackedProblems` of world points Xs (B arrays (N_b, 3) m) and pixels xs (B arrays (N_b, 2) px): each
    problem's finite rows (both finite), padded to the largest."""
    cleaned, keep, dropped = [], [], []
    for b in range(len(Xs)):
        X = np.asarray(Xs[b], np.float64).reshape(-1, 3)
        x = np.asarray(xs[b], np.float64).reshape(-1, 2)
        good = np.isfinite(X).all(1) & np.isfinite(x).all(1)
        some = not good.all()
        if some:
            X, x = X[good], x[good]
        if len(X) >= MIN_POINTS:
            cleaned.append((X, x))
            keep.append(b)
            dropped.append(some)
    nb = len(keep)
    N = max((len(X) for X, _ in cleaned), default=0)
    Xh = np.zeros((nb, N, 4))
    obs = np.zeros((nb, N, 2))
    mf = np.zeros((nb, N))
    for i, (Xi, xi) in enumerate(cleaned):
        n = len(Xi)
        Xh[i, :n, :3], obs[i, :n], mf[i, :n] = Xi, xi, 1.0
    Xh[..., 3] = 1.0
    counts = np.array([len(X) for X, _ in cleaned], np.int64)
    return PackedProblems(len(Xs), np.array(keep, np.int64), counts, np.array(dropped, bool), Xh, obs, mf)


def refine_packed_lm(packed: PackedProblems, K: np.ndarray, Rs, ts, *, iterations: int = 10,
                     rel_tol: float = REL_TOL, step_tol: float = STEP_TOL) -> list:
    """:func:`refine_poses_lm` of problems packed by :func:`pack_problems` (Rs, ts: B start poses, one per problem
    packed, None where there is none: that problem gives None)."""
    out: list = [None] * packed.count
    keep = [b for b in packed.keep.tolist() if Rs[b] is not None and ts[b] is not None]
    if not keep:
        return out
    sel = None if len(keep) == len(packed.keep) else np.searchsorted(packed.keep, keep)
    Xh, mf = (packed.Xh, packed.mf) if sel is None else (packed.Xh[sel], packed.mf[sel])
    nb = len(keep)
    K = np.asarray(K, np.float64)
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    # the pixels in units of 1 / fx about the principal point; padding at the principal point: zero residuals
    obs = (packed.x if sel is None else packed.x[sel]) - (cx, cy)
    obs *= mf[..., None] / fx
    vscale = fy / fx  # v residuals in units of 1 / fx: the pixel cost / fx^2 for any fy
    T = np.empty((nb, 4, 3))
    for i, b in enumerate(keep):
        T[i, :3] = np.asarray(Rs[b], np.float64).reshape(3, 3).T
        T[i, 3] = np.asarray(ts[b], np.float64).reshape(3)
    if vscale != 1.0:
        obs[..., 1] /= vscale  # compared with fy / fx * yn below: kept in fx units by scaling e and J

    def residuals(T):
        """(e, C, J) at poses T, the v rows in fx units (scaled back by fy / fx) and the cost of the scaled rows."""
        e, C, J = _residuals_jacobian(Xh, obs, mf, T)
        if vscale != 1.0:
            e[..., 1] *= vscale
            J[..., 1, :] *= vscale
            C = np.einsum("bi,bi->b", e.reshape(nb, -1), e.reshape(nb, -1))
            C[~np.isfinite(C)] = np.inf
        return e, C, J

    e, C, J = residuals(T)
    start_ok = np.isfinite(C)
    active = start_ok.copy()
    lam = np.full(nb, LAMBDA0)
    eye6 = np.eye(6)
    for _ in range(iterations):
        if not active.any():
            break
        Jf = J.reshape(nb, -1, 6)
        Jt = Jf.transpose(0, 2, 1)
        H = Jt @ Jf
        g = (Jt @ e.reshape(nb, -1, 1))[..., 0]
        A = H + lam[:, None, None] * (H * eye6)
        A[~active] = eye6  # stopped problems: no step
        try:
            d = -np.linalg.solve(A, g[..., None])[..., 0]
        except np.linalg.LinAlgError:  # a singular system (a degenerate problem): it stops
            d = np.zeros((nb, 6))
            for i in np.flatnonzero(active):
                try:
                    d[i] = -np.linalg.solve(A[i], g[i])
                except np.linalg.LinAlgError:
                    active[i] = False
        d[~(active & np.isfinite(d).all(1))] = 0.0
        Et = rotations_from_rotvecs(d[:, :3]).transpose(0, 2, 1)
        Tn = T @ Et
        Tn[:, 3] += d[:, 3:]
        en, Cn, Jn = residuals(Tn)
        take = active & (Cn < C)
        # converged: a step (taken or not) that changed the cost by less than rel_tol of it, or moved nothing
        dmax = np.abs(d).max(1)
        done = active & ((np.abs(C - Cn) <= rel_tol * C) | (dmax < step_tol))
        lam = np.where(take, lam * 0.1, np.where(active, lam * 10.0, lam))
        # a stopped problem's step is 0, so its new values equal the old: only rejected steps need a merge
        keep_old = ~take & active
        if keep_old.any():
            Tn[keep_old], en[keep_old], Jn[keep_old], Cn[keep_old] = T[keep_old], e[keep_old], J[keep_old], C[keep_old]
        T, e, J, C = Tn, en, Jn, Cn
        active &= ~done
        active &= lam < 1e12  # damped to a standstill: no step lowers the cost
    fin = start_ok & np.isfinite(T).all((1, 2))
    for i, b in enumerate(keep):
        if fin[i]:
            out[b] = (T[i, :3].T.copy(), T[i, 3].copy())
    return out


def packed_squared_errors(packed: PackedProblems, K: np.ndarray, poses) -> np.ndarray:
    """Squared re-projection errors (nb, N) px^2 of the packed problems' joints under ``poses`` (one (R, t) or None
    per problem packed, as :func:`refine_packed_lm` returns them), row i for problem ``packed.keep[i]``: NaN at
    padding, for a problem without a pose, and (as ``clock_offset_focal.squared_errors``) for a joint within 1 mm of
    the camera plane or behind it."""
    nb = len(packed.keep)
    T = np.zeros((nb, 4, 3))
    has = np.zeros(nb, bool)
    for i, b in enumerate(packed.keep.tolist()):
        p = poses[b]
        if p is not None:
            T[i, :3] = np.asarray(p[0], np.float64).T
            T[i, 3] = np.asarray(p[1], np.float64).reshape(3)
            has[i] = True
    P = packed.Xh @ T
    z = P[..., 2]
    valid = (z > 1e-3) & (packed.mf > 0) & has[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        z = np.where(valid, z, np.nan)
        du = K[0, 0] * P[..., 0] / z + K[0, 2] - packed.x[..., 0]
        dv = K[1, 1] * P[..., 1] / z + K[1, 2] - packed.x[..., 1]
    return du * du + dv * dv


def trimmed_sums(e2: np.ndarray, counts: np.ndarray, factor: float = 4.0) -> np.ndarray:
    """Per row of e2 (nb, N) (its first counts[i] entries real, NaN after them): the sum of the real entries each
    capped at ``factor`` x the row's 80th percentile (numpy's linear interpolation; + 1e-9), as
    ``np.minimum(v, quantile80(v) * factor + 1e-9).sum()`` of each row's real entries v. NaN among the real entries
    sorts last (as ``np.partition`` puts it), and a NaN entry makes its row's sum NaN."""
    s = np.sort(e2, axis=1)  # NaN last: the real values' order statistics come first
    n = counts.astype(np.int64)
    h = 0.8 * (n - 1)
    lo = h.astype(np.int64)
    hi = np.minimum(lo + 1, n - 1)
    rows = np.arange(len(e2))
    a, b = s[rows, lo], s[rows, hi]
    g = h - lo
    d = b - a
    q = np.where(g >= 0.5, b - d * (1.0 - g), a + d * g)
    capped = np.minimum(e2, q[:, None] * factor + 1e-9)
    real = np.arange(e2.shape[1])[None, :] < n[:, None]
    return np.where(real, capped, 0.0).sum(1)
