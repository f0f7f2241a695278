"""The static pool: a camera that does not move reports the pose pooled over its last seconds of frames.

Every tracked frame pushes its per-frame LM pose with its information; when a linear fit of the poses
over the window shows no drift, the camera counts as static and its pose is the information-weighted
mean of the window's (for a camera without K, also its focal length). See :class:`StaticPool`.
"""

from __future__ import annotations

import math

import numpy as np

from .config import StaticPoolConfig
from .costs import same_branch

CAPACITY = 256  # frames held (8.5 s at 30 fps): the longest window_s that pools every frame
SOLVE_EVERY = 8  # the drift test and pooled solve run every 8 frames (~150 us each); in between the last answer
KEEP_OFFSET_S = 0.03  # a refit moving the clock offset by less keeps the pooled frames (joints move ~1.4 cm / 10 ms)
KEEP_FOCAL = 5e-3  # ... and the focal length by less than this fraction (the refits' own scatter is 0.5-2 %)
FOCAL_SIGMA = 0.02  # the pooled focal length is taken once known to this (relative, 1 sigma)
FOCAL_GATE = 5.0  # a refit's focal length within this many of the pool's sigmas leaves the pool's standing


class StaticPool:
    """Per-frame pose measurements of the last ``window_s`` seconds and the pooled pose of a static camera.

    Every tracked frame pushes its LM pose z = (rvec, tvec) (6,) with its information H (6, 6) =
    J^T J / sigma^2 (the inverse of the LM covariance) and its geometry g = (R row 0, R row 2, camera
    centre) (9,). When a linear fit of g over the window shows no drift (centre < ``drift_m``, axes <
    ``drift_deg`` over the window), the camera is static and :meth:`push` returns the pooled pose: the
    H-weighted mean of the window's z (to first order the Gauss-Newton solution over every matched
    joint of every frame), with one Huber re-weighting of frames whose Mahalanobis distance to the
    mean is implausible. Otherwise None (the caller keeps its filtered pose). Fixed-size ring
    buffers; the test and the pooled solve run every ``every`` frames (~150 us each on the shared
    2-core machine), in between the last answer is returned (a static camera's pooled pose moves by
    far less than its noise in a few frames).
    """

    def __init__(self, config: StaticPoolConfig | None = None, capacity: int = CAPACITY, every: int = SOLVE_EVERY):
        cfg = config or StaticPoolConfig()
        self.window_s, self.min_frames, self.min_span_s = float(cfg.window_s), int(cfg.min_frames), float(cfg.min_span_s)
        self.drift_m, self.drift_rad = float(cfg.drift_m), float(math.radians(cfg.drift_deg))
        self.drift_sigmas = float(cfg.drift_sigmas)
        self.cap = int(capacity)
        self.t = np.full(self.cap, -np.inf)
        self.z = np.zeros((self.cap, 6))
        self.H = np.zeros((self.cap, 6, 6))
        self.g = np.zeros((self.cap, 9))
        self.k = 0
        self.static = False
        self.every = int(every)
        self._last: np.ndarray | None = None
        self.last_drift = (float("nan"), float("nan"))
        # a camera without K: each frame's focal length f0 (px), the (rvec, tvec, f) information H7 (7, 7) and
        # cost gradient g7 (7,) at (z, f0); with them the pooled solve also gives the focal length
        self.f0 = np.zeros(self.cap)
        self.H7 = np.zeros((self.cap, 7, 7))
        self.g7 = np.zeros((self.cap, 7))
        self.has_f = np.zeros(self.cap, bool)
        self.focal: tuple[float, float] | None = None  # pooled (f px, information 1 / px^2) while static

    def clear(self):
        self.t[:] = -np.inf
        self.k = 0
        self.static = False
        self._last = None
        self.focal = None

    def consistent(self, z: np.ndarray, S: np.ndarray, max_d2: float = 40.0) -> bool:
        """Whether a static camera's pooled pose explains the measurement z (6,) of covariance S (6, 6).

        The pose filter resets on an implausible innovation (the camera jerked); its prediction is far
        more confident than the per-frame fit, so a static camera's noisier frames (few people) reset it
        too. Such a frame, within ``max_d2`` (the filter's reset threshold) of the pooled pose, keeps the
        pool."""
        if not self.static or self._last is None:
            return False
        r = z - self._last
        r[:3] = same_branch(z[:3], self._last[:3]) - self._last[:3]
        try:
            return float(r @ np.linalg.solve(S, r)) < max_d2
        except np.linalg.LinAlgError:
            return False

    def push(self, t: float, z: np.ndarray, H: np.ndarray, R: np.ndarray, tvec: np.ndarray,
             focal: tuple[float, np.ndarray, np.ndarray] | None = None) -> np.ndarray | None:
        """Add one frame's measurement; -> pooled z (6,) when the camera is static, else None.

        ``focal`` (f0 px, H7 (7, 7), g7 (7,)): the frame's focal length and the information and gradient of its
        re-projection cost in (rvec, tvec, f) at (z, f0). When every frame of the window has them, the pooled
        solve is one Gauss-Newton step on the sum of the frames' quadratic costs -- the camera's focal length
        from every pooled joint of every frame (:attr:`focal`), and its pose at that focal length."""
        if self.k and self.t[(self.k - 1) % self.cap] == t:
            self.k -= 1  # the same frame again (refined after a refit): replace it
        i = self.k % self.cap
        self.k += 1
        self.t[i] = t
        self.z[i] = z
        self.H[i] = H
        self.has_f[i] = focal is not None
        if focal is not None:
            self.f0[i], self.H7[i], self.g7[i] = focal
        g = self.g[i]
        g[0:3] = R[0]
        g[3:6] = R[2]
        g[6:9] = -R.T @ tvec
        if self.k % self.every and self._last is not None:
            return self._last.copy() if self.static else None  # re-solved every ``every`` frames (speed)
        self._last = self._solve(t)
        return None if self._last is None else self._last.copy()

    def _solve(self, t: float) -> np.ndarray | None:
        sel = self.t >= t - self.window_s
        n = int(sel.sum())
        self.static = False
        if n < self.min_frames:
            return None
        ts = self.t[sel]
        span = float(ts.max() - ts.min())
        if span < self.min_span_s:
            return None
        tau = ts - ts.mean()
        G = self.g[sel]
        slope = tau @ (G - G.mean(0)) / float(tau @ tau)  # (9,) per second
        drift = slope * span
        dc2 = float(drift[6:9] @ drift[6:9])
        dr2 = max(float(drift[0:3] @ drift[0:3]), float(drift[3:6] @ drift[3:6]))
        self.last_drift = (dc2, dr2)  # squared centre (m^2) and axis (rad^2) drift over the window
        lim_c2, lim_r2 = self.drift_m ** 2, self.drift_rad ** 2
        if self.drift_sigmas > 0 and (dc2 > lim_c2 or dr2 > lim_r2):
            # few people: per-frame poses are noisy and so is the fitted drift; the limits widen to
            # drift_sigmas x the drift's standard error (from the scatter about the linear fit)
            res = G - G.mean(0) - tau[:, None] * slope
            se2 = (res * res).sum(0) / max(n - 2, 1) / float(tau @ tau) * span * span  # (9,)
            k2 = self.drift_sigmas ** 2
            lim_c2 = max(lim_c2, k2 * float(se2[6:9].sum()))
            lim_r2 = max(lim_r2, k2 * max(float(se2[0:3].sum()), float(se2[3:6].sum())))
        if dc2 > lim_c2 or dr2 > lim_r2:
            return None
        if self.has_f[sel].all():
            return self._solve_focal(sel)
        self.focal = None
        Z = self.z[sel]
        Hs = self.H[sel]
        HZ = np.matmul(Hs, Z[:, :, None])[:, :, 0]
        try:
            zbar = np.linalg.solve(Hs.sum(0), HZ.sum(0))
            r = Z - zbar
            d2 = (r * np.matmul(Hs, r[:, :, None])[:, :, 0]).sum(1)
            w = np.minimum(1.0, np.sqrt(12.6 / np.maximum(d2, 1e-12)))  # Huber on chi^2(6) 95%
            if (w < 1.0).any():
                zbar = np.linalg.solve(np.tensordot(w, Hs, axes=1), w @ HZ)
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(zbar)):
            return None
        self.static = True
        return zbar

    def _solve_focal(self, sel: np.ndarray) -> np.ndarray | None:
        """The pooled (rvec, tvec, f) minimising the sum of the window frames' quadratic costs, with one Huber
        re-weighting of frames whose own optimum is implausibly far from it -> pooled z (6,); sets :attr:`focal`."""
        self.focal = None
        th = np.concatenate([self.z[sel], self.f0[sel][:, None]], axis=1)  # (n, 7) expansion points
        H7, g7 = self.H7[sel], self.g7[sel]
        b = np.matmul(H7, th[:, :, None])[:, :, 0] - g7  # sum_i H_i (theta - th_i) + g_i = 0
        try:
            Hsum = H7.sum(0)
            theta = np.linalg.solve(Hsum, b.sum(0))
            opt = th - np.linalg.solve(H7, g7[:, :, None])[:, :, 0]  # each frame's own optimum
            r = theta - opt
            d2 = (r * np.matmul(H7, r[:, :, None])[:, :, 0]).sum(1)
            w = np.minimum(1.0, np.sqrt(14.07 / np.maximum(d2, 1e-12)))  # Huber on chi^2(7) 95%
            if (w < 1.0).any():
                Hsum = np.tensordot(w, H7, axes=1)
                theta = np.linalg.solve(Hsum, w @ b)
            var_f = float(np.linalg.inv(Hsum)[6, 6])
        except np.linalg.LinAlgError:
            return None
        if not (np.all(np.isfinite(theta)) and theta[6] > 0 and var_f > 0):
            return None
        self.static = True
        self.focal = (float(theta[6]), 1.0 / var_f)
        return theta[:6].copy()

    def holds_focal(self, f_refit: float) -> bool:
        """Whether a finished refit keeps the focal length this pool holds (it still takes the refit's offset):
        the refit's frames are among the pool's, so it brings no new focal information, and its focal move
        would clear the pool -- when the pool's focal length is certain (:data:`FOCAL_SIGMA`, as for taking
        it) and the refit's ``f_refit`` (px) lies within :data:`FOCAL_GATE` of its sigmas. Else the pool may
        be wrong (built under a wrong pair, or from frames fitted under a focal length far off: its expansion
        is first order) and the refit wins."""
        if not (self.static and self.focal is not None):
            return False
        f, info = self.focal
        sigma = 1.0 / (f * math.sqrt(info))  # relative
        return sigma < FOCAL_SIGMA and abs(math.log(f_refit / f)) < FOCAL_GATE * sigma


def pool_survives(offset_before: float, offset_after: float, f_before: float, f_after: float) -> bool:
    """Whether the static pool's frames stay valid after the clock offset moved from ``offset_before`` to
    ``offset_after`` (s) and the focal length from ``f_before`` to ``f_after`` (px): an offset move under
    :data:`KEEP_OFFSET_S` shifts the LiDAR joints by ~1-4 cm; a focal move under :data:`KEEP_FOCAL` moves
    depths by as little."""
    return abs(offset_after - offset_before) < KEEP_OFFSET_S and abs(f_after - f_before) < KEEP_FOCAL * f_before
