"""Robust Perspective-n-Point helpers for body keypoints (world -> camera, OpenCV conventions).

Every function takes world points ``X`` (N, 3) metres and image points ``x`` (N, 2) pixels
with intrinsics ``K`` (3, 3) pixels (no distortion) and returns poses as
``R_cam_from_world`` (3, 3), ``t_cam_from_world`` (3,) metres (see docs/conventions.md).
None of them raises on degenerate input: too few points, NaN, a failed OpenCV call or a
solution with points behind the camera all give ``None`` / ``ok=False``.

Measured behaviour: SQPnP is the cheap, reliable proposal solver on clean joints (~45 us for 12
points); with outlier joints use :func:`solve_pnp_robust` (RANSAC on SQPnP proposals, then Levenberg-Marquardt on inliers).

>>> import numpy as np
>>> rng = np.random.default_rng(0)
>>> X = rng.uniform(-1, 1, (20, 3)) + [0, 0, 8]
>>> K = np.array([[1000.0, 0, 640], [0, 1000, 360], [0, 0, 1]])
>>> from freecap_core.geometry import project_pinhole
>>> x = project_pinhole(X, np.eye(3), np.zeros(3), K)
>>> res = solve_pnp_robust(X, x, K)
>>> bool(res.ok), round(float(np.abs(res.t_cam_from_world).max()), 6)
(True, 0.0)
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix, project_pinhole

#: SQPnP/EPnP need at least this many correspondences to give a meaningful pose.
MIN_POINTS = 6


@dataclass(frozen=True)
class PnPResult:
    """A camera pose from PnP with its quality.

    ok: a pose was found. R_cam_from_world (3, 3); t_cam_from_world (3,) metres; inliers (N,)
    bool over the input points; err_px (N,) re-projection error of every input point (NaN
    where not finite); median_err_px over the inliers; reason: why not ok (empty when ok).
    """

    ok: bool
    R_cam_from_world: np.ndarray | None = None
    t_cam_from_world: np.ndarray | None = None
    inliers: np.ndarray | None = None
    err_px: np.ndarray | None = None
    median_err_px: float = float("nan")
    reason: str = ""

    @property
    def num_inliers(self) -> int:
        return 0 if self.inliers is None else int(self.inliers.sum())


def _fail(reason: str) -> PnPResult:
    return PnPResult(ok=False, reason=reason)


def _clean(X, x):
    X = np.ascontiguousarray(X, dtype=np.float64).reshape(-1, 3)
    x = np.ascontiguousarray(x, dtype=np.float64).reshape(-1, 2)
    good = np.isfinite(X).all(1) & np.isfinite(x).all(1)
    return X, x, good


def _usable(X, x, clean: bool):
    """The finite correspondences as contiguous float64 (X (N, 3), x (N, 2)), or (None, None) when fewer
    than MIN_POINTS. ``clean=True``: the caller guarantees finite contiguous float64 input (no copy)."""
    if not clean:
        X, x, good = _clean(X, x)
        if not good.all():
            X, x = np.ascontiguousarray(X[good]), np.ascontiguousarray(x[good])
    if len(X) < MIN_POINTS:
        return None, None
    return X, x


def reprojection_errors(X, x, K, R, t) -> np.ndarray:
    """Per-point re-projection error (N,) pixels of world points X (N, 3) against pixels x (N, 2)."""
    return np.linalg.norm(project_pinhole(X, R, t, K) - np.asarray(x, float), axis=-1)


def solve_sqpnp(X: np.ndarray, x: np.ndarray, K: np.ndarray, *, clean: bool = False):
    """SQPnP on clean correspondences -> (R (3, 3), t (3,)) or None (too few points, failure,
    or the scene's centroid behind the camera). The cheap proposal solver.

    ``clean=True`` skips the finiteness check: the caller guarantees finite float64 arrays X (N, 3),
    x (N, 2) and K (3, 3) (the proposal loop of the matcher, ~100 calls per search)."""
    X, x = _usable(X, x, clean)
    if X is None:
        return None
    try:
        ok, rvec, tvec = cv2.solvePnP(X, x, K, None, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    # the six values checked as Python floats: the same test as np.isfinite(...).all(), ~4 us less per proposal (a
    # tenth of the wrapper's cost around OpenCV's ~20-90 us solve, ~100 solves per search)
    if not ok or not all(map(math.isfinite, rvec.ravel().tolist() + tvec.ravel().tolist())):
        return None
    R = opencv_rvec_to_matrix(rvec)
    t = tvec.ravel()
    if (X.sum(0) @ R[2]) / len(X) + t[2] <= 0.0:
        return None
    return R, t


def refine_lm(X, x, K, R, t, *, iterations: int = 20, clean: bool = False, rvec=None):
    """Levenberg-Marquardt refinement of (R, t) on the given correspondences -> (R, t) or None.

    ``clean=True`` skips the finiteness check: the caller guarantees finite, C-contiguous float64
    X (N, 3), x (N, 2), K (3, 3) and R (the matcher's per-frame path). ``rvec`` (3,): R's rotation vector
    (``opencv_matrix_to_rvec(R)``) when the caller has it, saving the conversion (the refits start every
    candidate's fit of a frame from the same pose)."""
    X, x = _usable(X, x, clean)
    if X is None:
        return None
    rvec = (opencv_matrix_to_rvec(R) if rvec is None else np.array(rvec, np.float64)).reshape(3, 1)
    tvec = np.array(t, np.float64).reshape(3, 1)
    try:
        crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, iterations, 1e-10)
        rvec, tvec = cv2.solvePnPRefineLM(X, x, K, None, rvec, tvec, criteria=crit)
    except cv2.error:
        return None
    if not (np.isfinite(rvec).all() and np.isfinite(tvec).all()):
        return None
    return opencv_rvec_to_matrix(rvec), tvec.ravel()


def refine_gn(X, x, K, R, t, *, iterations: int = 2, clean: bool = False):
    """Gauss-Newton refinement of (R, t) from a close start -> (R, t) or None.

    The same objective and parametrisation (rvec, tvec) as :func:`refine_lm`, without the damping:
    each step solves the normal equations of ``cv2.projectPoints``' analytic Jacobian. From a
    tracked camera's prediction it converges as far as 2 LM iterations do in about half the time
    (~50 us for 80 points, 2 steps). When a step does not lower the squared re-projection error,
    or the system is degenerate, it falls back to :func:`refine_lm` from the start pose, so it is
    never worse than the LM. X (N, 3) world metres, x (N, 2) px; ``clean`` as in :func:`refine_lm`.
    """
    X, x = _usable(X, x, clean)
    if X is None:
        return None
    rvec = opencv_matrix_to_rvec(R).reshape(3, 1)
    tvec = np.array(t, np.float64).reshape(3, 1)
    xf = x.reshape(-1)
    prev = np.inf
    step = last = np.inf
    try:
        for _ in range(iterations):
            p, J = cv2.projectPoints(X, rvec, tvec, K, None)
            r = p.reshape(-1) - xf
            cost = float(r @ r)
            if not cost < prev:  # the last step diverged (or went non-finite): hand over to the damped LM
                return refine_lm(X, x, K, R, t, iterations=iterations, clean=True)
            prev = cost
            J6 = J[:, :6]
            ok, d = cv2.solve(J6.T @ J6, (J6.T @ r).reshape(6, 1), flags=cv2.DECOMP_CHOLESKY)
            if not ok:
                return refine_lm(X, x, K, R, t, iterations=iterations, clean=True)
            rvec = rvec - d[:3]
            tvec = tvec - d[3:]
            last, step = step, float(np.abs(d).max())
    except cv2.error:
        return None
    Rn = opencv_rvec_to_matrix(rvec)
    tn = tvec.ravel()
    if not step < 0.5 * last:
        # the last step was not checked by a cost evaluation, and did not shrink the way converging
        # Gauss-Newton steps do: check it (points in front, a lower cost) before trusting it
        Pc = X @ Rn.T + tn
        e = (Pc[:, :2] / Pc[:, 2:]) @ K[:2, :2].T + K[:2, 2] - x
        if not ((Pc[:, 2] > 0).all() and float((e * e).sum()) < prev):
            return refine_lm(X, x, K, R, t, iterations=iterations, clean=True)
    return Rn, tn


def solve_pnp_robust(
    X: np.ndarray,
    x: np.ndarray,
    K: np.ndarray,
    *,
    init: tuple[np.ndarray, np.ndarray] | None = None,
    threshold_px: float = 8.0,
    iterations: int = 100,
    rng_seed: int = 0,
) -> PnPResult:
    """Robust pose of world points X (N, 3) m seen at pixels x (N, 2): RANSAC then LM on inliers.

    With ``init`` (R, t), the RANSAC stage is replaced by LM from that pose followed by an
    inlier selection at ``threshold_px`` (the steady-state path of a tracked camera). Without
    it, ``cv2.solvePnPRansac`` with the SQPnP kernel runs first. The inlier set is re-selected
    after refinement, and LM runs once more on it. Never raises: degenerate input gives
    ``ok=False`` with a reason such as ``"4 points, PnP needs 6"``.
    """
    X, x, good = _clean(X, x)
    n = int(good.sum())
    if n < MIN_POINTS:
        return _fail(f"{n} points, PnP needs {MIN_POINTS}")
    idx = np.flatnonzero(good)
    Xg, xg = np.ascontiguousarray(X[idx]), np.ascontiguousarray(x[idx])
    K = np.ascontiguousarray(K, np.float64)
    if init is not None:
        pose = refine_lm(Xg, xg, K, init[0], init[1])
        if pose is None:
            return _fail("LM refinement from the initial pose failed")
    else:
        try:
            cv2.setRNGSeed(int(rng_seed))
            ok, rvec, tvec, inl = cv2.solvePnPRansac(
                Xg, xg, K, None, iterationsCount=int(iterations), reprojectionError=float(threshold_px),
                confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            ok = False
        if not ok or inl is None or len(inl) < MIN_POINTS:
            pose = solve_sqpnp(Xg, xg, K)
            if pose is None:
                return _fail("RANSAC found no consistent pose")
        else:
            inl = inl.ravel()
            pose = refine_lm(Xg[inl], xg[inl], K, opencv_rvec_to_matrix(rvec), tvec.ravel())
            if pose is None:
                return _fail("LM refinement after RANSAC failed")
    R, t = pose
    for _ in range(2):
        err = reprojection_errors(Xg, xg, K, R, t)
        inl = np.isfinite(err) & (err < threshold_px)
        if inl.sum() < MIN_POINTS:
            return _fail(f"{int(inl.sum())} inliers below {threshold_px:g} px, PnP needs {MIN_POINTS}")
        pose = refine_lm(Xg[inl], xg[inl], K, R, t)
        if pose is None:
            return _fail("LM refinement on inliers failed")
        R, t = pose
    err_all = np.full(len(X), np.nan)
    err_all[idx] = reprojection_errors(Xg, xg, K, R, t)
    inliers = np.zeros(len(X), bool)
    inliers[idx] = np.isfinite(err_all[idx]) & (err_all[idx] < threshold_px)
    if inliers.sum() < MIN_POINTS:
        return _fail(f"{int(inliers.sum())} inliers after refinement, PnP needs {MIN_POINTS}")
    return PnPResult(True, R, t, inliers, err_all, float(np.median(err_all[inliers])))


def pose_jacobian(X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Jacobian (2N, 6) of the projections of X (N, 3) with respect to (rvec, tvec)."""
    X = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    _, J = cv2.projectPoints(X, opencv_matrix_to_rvec(R), np.asarray(t, np.float64), K, None)
    return J[:, :6]


def pose_focal_jacobian(X: np.ndarray, R: np.ndarray, t: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Projections (N, 2) px of X (N, 3) world and their Jacobian (2N, 7) with respect to (rvec, tvec, f),
    for intrinsics K with one focal length f = fx = fy px (the principal point held)."""
    X = np.ascontiguousarray(X, np.float64).reshape(-1, 3)
    uv, J = cv2.projectPoints(X, opencv_matrix_to_rvec(R), np.asarray(t, np.float64), K, None)
    return uv.reshape(-1, 2), np.concatenate([J[:, :6], J[:, 6:7] + J[:, 7:8]], axis=1)


__all__ = [
    "MIN_POINTS", "PnPResult", "reprojection_errors", "solve_sqpnp", "refine_lm", "solve_pnp_robust",
    "refine_gn", "pose_jacobian", "pose_focal_jacobian",
]
