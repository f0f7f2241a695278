"""The static pool: a camera that does not move reports the pose of one robust fit over its pooled frames.

Every tracked frame pushes its matched pairs (LiDAR joints X, keypoints x) and its per-frame LM pose. A
camera counts as static once a robust linear fit of its per-frame poses over the window shows no drift,
and stays static until a net count of frames that disagree with the pooled pose says it moved (hysteresis
by evidence, never by time: a handful of bad frames cannot flip it). While static its pose -- and, for a
camera without K, its focal length -- is ONE iteratively re-weighted least-squares fit (Cauchy loss on the
re-projection residuals) over every pooled frame's pairs. See :class:`StaticPool`.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix
from .config import StaticPoolConfig
from .costs import fast_median, same_branch

CAPACITY = 256  # frames held (8.5 s at 30 fps): the longest window_s that pools every frame
SOLVE_EVERY = 8  # the drift test and pooled solve run every 8 frames; in between the last answer
KEEP_OFFSET_S = 0.03  # a refit moving the clock offset by less keeps the pooled frames (joints move ~1.4 cm / 10 ms)
KEEP_UNFUSED_OFFSET_S = 0.01  # ... by less, when the refit's offset is not a fused estimate (~1.4 cm of joint motion)
FOCAL_SIGMA = 0.02  # the pooled focal length is taken once known to this (relative, 1 sigma)
FOCAL_GATE = 5.0  # a refit's focal length within this many of the pool's sigmas leaves the pool's standing
IRLS_ITERATIONS = 2  # Gauss-Newton steps per pooled solve (each from the last solve's answer), Cauchy weights re-computed
FRAME_PAIRS = 48  # pairs a frame keeps for the pooled fit (spread over its inliers): <= 12288 pairs per solve
ENTER_AGREE = 0.8  # a camera becomes static only when this share of its window's frames agree with the pooled fit
CAUCHY_C = 2.385  # the Cauchy loss's scale in robust standard deviations (95 % efficiency on Gaussian noise)
DISAGREE_D2 = 22.5  # chi^2(6) 99.9 %: a frame's own pose this far (Mahalanobis) from the pooled one disagrees
LEAVE_DRIFT = 1.25  # a static camera leaves static mode when the robust drift exceeds this x the entry limits
DISAGREE_RATIO = 2.5  # a frame whose median error under the pooled pose exceeds this x its own-pose error disagrees
MIN_BLOCKS = 8  # the focal variance's blocking uses block lengths that leave at least this many blocks of frames


class StaticPool:
    """The frames of the last ``window_s`` seconds and the pooled pose of a static camera.

    Every tracked frame pushes its LM pose z = (rvec, tvec) (6,) with its information H (6, 6) = J^T J /
    sigma^2, its geometry g = (R row 0, R row 2, camera centre) (9,) and its matched pairs (X (n, 3) world m,
    x (n, 2) px, a weight). **Static detection** (hysteresis by evidence, counted in frames):

    * entering: a robust (Cauchy-weighted) linear fit of g over the window shows no drift (centre <
      ``drift_m``, axes < ``drift_deg`` over the window, widened to ``drift_sigmas`` standard errors of the
      fitted drift; the fit's weights make a few bad frames irrelevant to it), and at least
      :data:`ENTER_AGREE` of the window's frames agree with the pooled fit (the test below: a hand-held
      camera's shake has no drift, but its frames disagree with any one pose);
    * leaving, slowly: the same test, with the limits :data:`LEAVE_DRIFT` x wider (hysteresis); not for a
      camera without K, whose per-frame poses move with every focal-length update;
    * leaving, suddenly (the camera was bumped): every frame whose pairs the pooled pose explains clearly worse
      than the frame's own pose does (median re-projection error over :data:`DISAGREE_RATIO` x its own-pose
      one, :meth:`_agrees`), and every frame in which nobody fits (:meth:`note_miss`), adds one to a
      disagreement count; every agreeing frame takes one off; the camera is moving once the count reaches
      ``leave_frames`` (a camera that starts moving disagrees on every frame; one bad frame adds one).

    **Pooled pose** while static: ONE robust fit over every pooled frame's pairs -- Gauss-Newton on the
    re-projection residuals e_k with Cauchy weights w_k = 1 / (1 + (|e_k| / (c s))^2) (s the robust standard
    deviation per coordinate from the residuals' median, c = :data:`CAUCHY_C`) re-computed at every step
    (IRLS), over every pooled pair (at most :data:`FRAME_PAIRS` per frame, chosen once when it is pushed); with
    ``fit_focal`` (a camera without K)
    the focal length f (fx = fy, principal point held) is a seventh parameter of the same fit, and its
    variance comes from the fit's information (:attr:`focal`, every pair counted as independent: the weight the
    refits' prior gets) and, as reported, from the pairs' own scatter clustered by frame, by blocks of consecutive
    frames and by person (:attr:`focal_info_honest`: :func:`blocked_variance`, :func:`clustered_variance`). The
    pose covariance (:attr:`cov`, (6, 6) of
    (rvec, tvec)) is ``inflation`` x s^2 (J^T W J)^-1 scaled to every pooled pair. Frames pushed without pairs
    pool their per-frame poses instead (information-weighted, Cauchy IRLS on their chi^2 distances).

    Pairs pushed with LiDAR joints extrapolated past the newest sweep (``extrapolated``) get the interpolated joints
    once a later sweep brackets their time (:meth:`reinterpolate`): extrapolated limbs overshoot, and the camera
    fitted to them sits farther back.

    :meth:`push` returns the pooled z while static, else None (the caller keeps its filtered pose). The drift
    test and the pooled fit run every ``every`` frames; in between the last answer is returned.
    """

    def __init__(self, config: StaticPoolConfig | None = None, capacity: int = CAPACITY, every: int = SOLVE_EVERY,
                 inflation: float = 1.0):
        cfg = config or StaticPoolConfig()
        self.window_s, self.min_frames, self.min_span_s = float(cfg.window_s), int(cfg.min_frames), float(cfg.min_span_s)
        self.drift_m, self.drift_rad = float(cfg.drift_m), float(math.radians(cfg.drift_deg))
        self.drift_sigmas = float(cfg.drift_sigmas)
        self.leave_frames = int(cfg.leave_frames)
        self.inflation = float(inflation)
        self.cap = int(capacity)
        self.t = np.full(self.cap, -np.inf)
        self.z = np.zeros((self.cap, 6))
        self.H = np.zeros((self.cap, 6, 6))
        self.g = np.zeros((self.cap, 9))
        self.pairs: list = [None] * self.cap  # per frame (X (n, 3), x (n, 2), weight[, person (n,), joint (n,)]) or None
        # frames whose LiDAR joints were extrapolated past the newest sweep when pushed: slot -> (LiDAR time s, the
        # weight the frame gets once its joints are interpolated); :meth:`reinterpolate` replaces their joints
        self.extrapolated: dict[int, tuple[float, float]] = {}
        self.own_error = np.zeros(self.cap)  # per frame: median re-projection error (px) under its own pose
        self.k = 0
        self.static = False
        self.every = int(every)
        self.disagree = 0  # net count of frames that disagree with the pooled pose (static -> moving at leave_frames)
        self._voted_t = -np.inf
        self._last: np.ndarray | None = None
        self._tried = False  # a solve has had enough frames since the last clear (later ones run every ``every``)
        self.cov: np.ndarray | None = None  # (6, 6) covariance of the pooled (rvec, tvec) while static
        self.median_error = 0.0  # px: the pooled fit's median re-projection error
        self.last_drift = (float("nan"), float("nan"))
        self.K: np.ndarray | None = None  # intrinsics (3, 3) of the pooled pairs (principal point; focal start)
        self.fit_focal = False
        self.focal: tuple[float, float] | None = None  # pooled (f px, information 1 / px^2) while static
        # ... and the information about f that the pooled pairs' own scatter shows (1 / px^2): errors shared by a
        # frame's pairs, by consecutive frames and by each person's pairs over the window (what is reported)
        self.focal_info_honest: float | None = None
        self.counts = {"left_static": 0, "disagreed": 0}

    def clear(self):
        self.t[:] = -np.inf
        self.pairs = [None] * self.cap
        self.extrapolated.clear()
        self.k = 0
        self.static = False
        self.disagree = 0
        self._last = None
        self._tried = False
        self.cov = None
        self.focal = None
        self.focal_info_honest = None

    def consistent(self, z: np.ndarray, S: np.ndarray, max_d2: float = DISAGREE_D2) -> bool:
        """Whether a static camera's pooled pose explains the measurement z (6,) of covariance S (6, 6): its
        Mahalanobis distance to the pooled pose is below ``max_d2``. False while not static."""
        if not self.static or self._last is None:
            return False
        r = z - self._last
        r[:3] = same_branch(z[:3], self._last[:3]) - self._last[:3]
        try:
            return float(r @ np.linalg.solve(S, r)) < max_d2
        except np.linalg.LinAlgError:
            return False

    def note_miss(self, t: float) -> None:
        """A tracked frame at camera time ``t`` (s) with people in view in which nobody fits the pose: one frame of
        evidence that a static camera moved."""
        if self.static and t != self._voted_t:
            self._voted_t = t
            self._vote(False)

    def _vote(self, agree: bool) -> None:
        if agree:
            self.disagree = max(0, self.disagree - 1)
            return
        self.counts["disagreed"] += 1
        self.disagree += 1
        if self.disagree >= self.leave_frames:
            # moving: the frames before the disagreeing run describe where the camera was
            self.counts["left_static"] += 1
            self.static = False
            self.disagree = 0
            self._last = None
            self.cov = None
            self.focal = None
            self.focal_info_honest = None
            older = np.argsort(self.t)[:-self.leave_frames]  # the disagreeing run stays: it is where the camera is
            self.t[older] = -np.inf

    def push(self, t: float, z: np.ndarray, H: np.ndarray, R: np.ndarray, tvec: np.ndarray,
             pairs: tuple[np.ndarray, np.ndarray, float] | None = None, K: np.ndarray | None = None,
             fit_focal: bool = False, extrapolated: tuple[float, float] | None = None) -> np.ndarray | None:
        """Add one frame's measurement; -> pooled z (6,) when the camera is static, else None.

        ``pairs`` (X (n, 3) world m, x (n, 2) px, weight[, person (n,)[, joint (n,)]]): the frame's matched inlier
        pairs and their weight in the pooled fit (e.g. 1 / the frame's extrapolation variance factor), optionally
        each pair's person (its LiDAR track id: the honest focal information clusters by it,
        :attr:`focal_info_honest`) and PCM joint index; ``K`` (3, 3): the intrinsics they were matched under;
        ``fit_focal``: the camera has no K -- the pooled fit also estimates f. ``extrapolated`` (LiDAR time s,
        weight): the pairs' LiDAR joints were extrapolated past the newest sweep (they need person and joint):
        :meth:`reinterpolate` replaces them by the interpolated joints, with this weight, once a later sweep
        brackets that time."""
        if self.k and self.t[(self.k - 1) % self.cap] == t:
            self.k -= 1  # the same frame again (refined after a refit): replace it
        i = self.k % self.cap
        self.k += 1
        self.extrapolated.pop(i, None)
        if extrapolated is not None and pairs is not None and len(pairs) >= 5:
            self.extrapolated[i] = (float(extrapolated[0]), float(extrapolated[1]))
        self.t[i] = t
        self.z[i] = z
        self.H[i] = H
        if pairs is not None and len(pairs[0]) > FRAME_PAIRS:
            # evenly spread, the start rotating from frame to frame: over frames every joint of every person is
            # pooled (a fixed pick would pool the same joints of each person, and their systematic errors)
            n = len(pairs[0])
            k = (np.arange(FRAME_PAIRS) * n // FRAME_PAIRS + self.k * 7) % n
            pairs = (pairs[0][k], pairs[1][k], *pairs[2:3], *(p[k] for p in pairs[3:]))
        self.pairs[i] = pairs
        if K is not None:
            self.K = np.array(K, float)
        if pairs is not None and self.K is not None:
            self.own_error[i] = _median_error(pairs[0], pairs[1], R, tvec, self.K)
        self.fit_focal = bool(fit_focal)
        g = self.g[i]
        g[0:3] = R[0]
        g[3:6] = R[2]
        g[6:9] = -R.T @ tvec
        if self.static and t != self._voted_t:
            self._voted_t = t
            self._vote(self._agrees(i))
        if self.k % self.every and (self._last is not None or self._tried):
            # re-solved every ``every`` frames (speed), also while the last solve found the camera moving (a moving
            # camera's drift test, and a shaking one's pooled fit, ran on every frame before)
            return self._last.copy() if self.static and self._last is not None else None
        self._last = self._solve(t)
        return None if self._last is None else self._last.copy()

    def reinterpolate(self, newest_t: float, joints_at) -> int:
        """Frames pushed with extrapolated LiDAR joints whose LiDAR time a sweep at or before ``newest_t`` (s) now
        brackets: their pairs' X replaced by the joints interpolated there, ``joints_at(t)`` -> (track ids (P,),
        PCM joints (P, J, 3) m, weights (P, J)) (the LiDAR buffer's answer), and their weight restored -> frames
        replaced. A pair whose person or joint the answer lacks keeps its extrapolated X.

        Why: the LiDAR joints of a live camera frame are extrapolated from the last two sweeps (up to a sweep
        interval ahead), and constant-velocity extrapolation of swinging limbs overshoots them outwards, so the
        bodies look larger than they are and the fitted camera sits farther back: a bias along the optical axis
        that averaging frames does not remove (train wide seed 5, a static camera 12.9 m from 12 people: -12 cm
        with extrapolated joints, -2 cm interpolated). The pooled pose uses only what has arrived: each pooled
        frame's joints as well as they are known now."""
        done = 0
        for i, (t_l, w) in list(self.extrapolated.items()):
            if t_l > newest_t:
                continue
            del self.extrapolated[i]
            pairs = self.pairs[i]
            if pairs is None or len(pairs) < 5:
                continue
            ids, J, C = joints_at(t_l)
            if len(ids) == 0:
                continue
            lid, jt = np.asarray(pairs[3]), np.asarray(pairs[4])
            order = np.argsort(ids, kind="stable")
            pos = np.minimum(np.searchsorted(ids[order], lid), len(ids) - 1)
            row = order[pos]
            ok = ids[row] == lid
            Xn = J[row, jt]
            ok &= (C[row, jt] > 0) & np.isfinite(Xn).all(-1)
            X = np.where(ok[:, None], Xn, pairs[0])
            self.pairs[i] = (X, pairs[1], w, *pairs[3:])
            done += 1
        return done

    def _agrees(self, i: int) -> bool:
        """Whether frame ``i`` agrees with the pooled pose: its pairs' median re-projection error under the pooled
        pose (and focal length) is below :data:`DISAGREE_RATIO` x its error under its own pose (at least 1 px): a
        few bad joints leave the median alone; a camera that moved, or shook, shifts every joint.
        Frames without pairs: the Mahalanobis distance of their pose to the pooled one (:meth:`consistent`)."""
        pairs = self.pairs[i]
        if pairs is None or self.K is None or self._last is None:
            return self.consistent(self.z[i].copy(), _safe_inv(self.H[i]))
        X, x = pairs[0], pairs[1]
        K = self.K.copy()
        if self.focal is not None:
            K[0, 0] = K[1, 1] = self.focal[0]
        e_pool = _median_error(X, x, opencv_rvec_to_matrix(self._last[:3]), self._last[3:6], K)
        return e_pool <= DISAGREE_RATIO * max(self.own_error[i], 1.0)

    def _solve(self, t: float) -> np.ndarray | None:
        sel = self.t >= t - self.window_s
        n = int(sel.sum())
        if n < self.min_frames:
            self.static = False
            return None
        ts = self.t[sel]
        span = float(ts.max() - ts.min())
        if span < self.min_span_s:
            self.static = False
            return None
        self._tried = True  # enough frames: the next solve waits for its turn (``every``)
        # leaving slowly: the robust drift of the per-frame poses -- unless the focal length is being estimated,
        # whose updates move per-frame centres along the optical axis (no evidence of motion: the disagreement
        # count, which compares re-projections, still sees a camera that moves)
        if (not self.static or not self.fit_focal) and \
                not self._no_drift(sel, ts, span, LEAVE_DRIFT if self.static else 1.0):
            if self.static:
                self.counts["left_static"] += 1
            self.static = False
            return None
        start = self._last if self._last is not None else self.z[(self.k - 1) % self.cap].copy()
        idx = np.flatnonzero(sel)
        if self.K is not None and all(self.pairs[j] is not None for j in idx):
            zbar = self._fit_pairs(idx, start, check_agreement=not self.static)
        else:
            zbar = self._fit_poses(sel)
        if zbar is None:
            self.static = False
            return None
        if not self.static:
            self.disagree = 0
        self.static = True
        return zbar

    def _no_drift(self, sel, ts, span, factor: float = 1.0) -> bool:
        """The drift test: a linear fit of the window's geometry g (Cauchy IRLS over frames, so that a few bad
        frames do not decide it) shows no drift of the centre (m) and axes (rad) over the window beyond ``factor``
        x the limits."""
        n = len(ts)
        tau = ts - ts.mean()
        G = self.g[sel]
        w = np.ones(n)
        for _ in range(3):
            sw = w.sum()
            tm = float(w @ tau) / sw
            Gm = w @ G / sw
            tc = tau - tm
            slope = (w * tc) @ (G - Gm) / max(float((w * tc) @ tc), 1e-12)  # (9,) per second
            res = G - Gm - tc[:, None] * slope
            dc = np.linalg.norm(res[:, 6:9], axis=1)
            da = np.maximum(np.linalg.norm(res[:, 0:3], axis=1), np.linalg.norm(res[:, 3:6], axis=1))
            sc, sa = max(fast_median(dc), 1e-6), max(fast_median(da), 1e-9)
            d2 = (dc / sc) ** 2 + (da / sa) ** 2
            w = 1.0 / (1.0 + d2 / (2 * CAUCHY_C) ** 2)
        drift = slope * span
        dc2 = float(drift[6:9] @ drift[6:9])
        dr2 = max(float(drift[0:3] @ drift[0:3]), float(drift[3:6] @ drift[3:6]))
        self.last_drift = (dc2, dr2)  # squared centre (m^2) and axis (rad^2) drift over the window
        lim_c2, lim_r2 = self.drift_m ** 2, self.drift_rad ** 2
        if self.drift_sigmas > 0 and (dc2 > lim_c2 or dr2 > lim_r2):
            # few people: per-frame poses are noisy and so is the fitted drift; the limits widen to
            # drift_sigmas x the drift's standard error (from the weighted scatter about the linear fit)
            sw = w.sum()
            tc = tau - float(w @ tau) / sw
            se2 = (w[:, None] * res * res).sum(0) / max(sw - 2, 1) / max(float((w * tc) @ tc), 1e-12) * span * span
            k2 = self.drift_sigmas ** 2
            lim_c2 = max(lim_c2, k2 * float(se2[6:9].sum()))
            lim_r2 = max(lim_r2, k2 * max(float(se2[0:3].sum()), float(se2[3:6].sum())))
        return dc2 <= factor ** 2 * lim_c2 and dr2 <= factor ** 2 * lim_r2

    def _fit_pairs(self, idx: np.ndarray, start: np.ndarray, check_agreement: bool) -> np.ndarray | None:
        """The pooled robust fit over every pair of frames ``idx`` from ``start`` (rvec, tvec) -> z (6,); sets
        :attr:`cov`, :attr:`median_error` and, with :attr:`fit_focal`, :attr:`focal`. ``check_agreement`` (a
        camera not yet static): None unless at least :data:`ENTER_AGREE` of the frames agree with the fit
        (:meth:`_agrees`'s test) -- a hand-held camera's shake passes the drift test, not this one."""
        sizes = np.array([len(self.pairs[j][0]) for j in idx])
        X = np.concatenate([self.pairs[j][0] for j in idx])
        x = np.concatenate([self.pairs[j][1] for j in idx])
        wf = np.repeat(np.array([float(self.pairs[j][2]) for j in idx]), sizes)
        wf = wf / max(float(wf.mean()), 1e-12)  # relative frame weights (the covariance takes the residuals' scale)
        n = len(X)
        if n < 6:
            return None
        fx, cx, cy = float(self.K[0, 0]), float(self.K[0, 2]), float(self.K[1, 2])
        free_f = self.fit_focal
        npar = 7 if free_f else 6
        R = opencv_rvec_to_matrix(start[:3])
        t = np.array(start[3:6], float)
        f = fx
        iterations = IRLS_ITERATIONS * (2 if check_agreement else 1)  # a first solve starts from one frame's pose
        for it in range(iterations + 1):
            q = X @ R.T  # (n, 3) rotated points; camera frame = q + t
            pc = q + t
            front = pc[:, 2] > 1e-3
            iz = 1.0 / np.where(front, pc[:, 2], 1.0)
            u = f * pc[:, 0] * iz + cx
            v = f * pc[:, 1] * iz + cy
            ru, rv = u - x[:, 0], v - x[:, 1]
            e = np.hypot(ru, rv)
            s = max(fast_median(e[front]) / 1.1774 if front.any() else 1.0, 0.3)  # per-coordinate sigma
            w = np.where(front, wf / (1.0 + (e / (CAUCHY_C * s)) ** 2), 0.0)
            # d(u, v) / d(pc); left rotation perturbation d: d pc = d x q, so du/dd = q x (du/dpc)
            au = np.stack([f * iz, np.zeros(n), -f * pc[:, 0] * iz * iz], 1)
            av = np.stack([np.zeros(n), f * iz, -f * pc[:, 1] * iz * iz], 1)
            Ju = np.concatenate([np.cross(q, au), au, (pc[:, 0] * iz)[:, None]], 1)[:, :npar]
            Jv = np.concatenate([np.cross(q, av), av, (pc[:, 1] * iz)[:, None]], 1)[:, :npar]
            A = (Ju * w[:, None]).T @ Ju + (Jv * w[:, None]).T @ Jv
            b = (Ju * w[:, None]).T @ ru + (Jv * w[:, None]).T @ rv
            if it == iterations:
                break
            try:
                step = -np.linalg.solve(A + 1e-9 * np.diag(np.diag(A)) + 1e-12 * np.eye(npar), b)
            except np.linalg.LinAlgError:
                return None
            rot = float(np.linalg.norm(step[:3]))
            if rot > 0.2:  # a pooled pose moves little between solves; a huge step is a bad linearisation
                step *= 0.2 / rot
            R = opencv_rvec_to_matrix(step[:3]) @ R
            t = t + step[3:6]
            if free_f:
                f += float(step[6])
                if f <= 0:
                    return None
        s2 = float((w * (ru * ru + rv * rv)).sum() / max(2.0 * w.sum() - npar, 1.0))
        try:
            cov = self.inflation * s2 * np.linalg.inv(A)  # (left perturbation, tvec[, f])
        except np.linalg.LinAlgError:
            return None
        rvec = same_branch(opencv_matrix_to_rvec(R), start[:3])
        if not (np.all(np.isfinite(rvec)) and np.all(np.isfinite(t)) and np.all(np.isfinite(cov))):
            return None
        if check_agreement:
            k = np.concatenate([[0], np.cumsum(sizes)])
            agree = 0
            for a, j in enumerate(idx):
                e_pool = fast_median(e[k[a]:k[a + 1]])
                agree += e_pool <= DISAGREE_RATIO * max(self.own_error[j], 1.0)
            if agree < ENTER_AGREE * len(idx):
                return None
        M = _rvec_jacobian(R, rvec)  # d rvec / d (left perturbation)
        T = np.eye(npar)
        T[:3, :3] = M
        cov = T @ cov @ T.T
        self.cov = cov[:6, :6]
        self.median_error = fast_median(e[front]) if front.any() else float("inf")
        self.focal = (f, 1.0 / float(cov[6, 6])) if free_f and cov[6, 6] > 0 else None
        self.focal_info_honest = None
        if self.focal is not None:
            # what the pooled pairs' own scatter says of the focal length (pairs of a frame share a person's error,
            # consecutive frames a body held still, every frame a person's persistent one): at least the model's
            # variance, which counts every pair as independent
            var_f = float(cov[6, 6])
            share = parameter_shares(A, Ju, Jv, w * ru, w * rv, 6)
            if share is not None:
                order = np.argsort(self.t[idx], kind="stable")
                var_f = max(var_f, blocked_variance(frame_sums(share, sizes)[order]))
                if all(len(self.pairs[j]) > 3 for j in idx):
                    var_f = max(var_f, clustered_variance(share, np.concatenate([self.pairs[j][3] for j in idx])))
            self.focal_info_honest = 1.0 / var_f
        return np.concatenate([rvec, t])

    def _fit_poses(self, sel: np.ndarray) -> np.ndarray | None:
        """Frames pushed without pairs: the information-weighted mean of their poses, Cauchy IRLS on their chi^2
        distances to it -> z (6,); sets :attr:`cov`."""
        self.focal = None
        self.focal_info_honest = None
        Z = self.z[sel]
        Hs = self.H[sel]
        HZ = np.matmul(Hs, Z[:, :, None])[:, :, 0]
        w = np.ones(len(Z))
        try:
            for _ in range(4):
                Hw = np.tensordot(w, Hs, axes=1)
                zbar = np.linalg.solve(Hw, w @ HZ)
                r = Z - zbar
                d2 = (r * np.matmul(Hs, r[:, :, None])[:, :, 0]).sum(1)
                s2 = max(fast_median(d2) / 5.35, 1.0)  # chi^2(6) median 5.35: the scatter's scale
                w = 1.0 / (1.0 + d2 / (CAUCHY_C ** 2 * 6.0 * s2))
            self.cov = self.inflation * np.linalg.inv(np.tensordot(w, Hs, axes=1))
        except np.linalg.LinAlgError:
            return None
        if not np.all(np.isfinite(zbar)):
            return None
        return zbar

    def holds_focal(self, f_refit: float) -> bool:
        """Whether a finished refit keeps the focal length this pool holds (it still takes the refit's offset):
        the refit's frames are among the pool's, so it brings no new focal information -- when the pool's focal
        length is certain (:data:`FOCAL_SIGMA`, as for taking it) and the refit's ``f_refit`` (px) lies within
        :data:`FOCAL_GATE` of its sigmas. Else the pool may be wrong (built under a wrong pair) and the refit
        wins."""
        if not (self.static and self.focal is not None):
            return False
        f, info = self.focal
        sigma = 1.0 / (f * math.sqrt(info))  # relative
        return sigma < FOCAL_SIGMA and abs(math.log(f_refit / f)) < FOCAL_GATE * sigma


def parameter_shares(A: np.ndarray, Ju: np.ndarray, Jv: np.ndarray, wru: np.ndarray, wrv: np.ndarray,
                     i: int) -> np.ndarray | None:
    """Each pair's share (n,) in the move of parameter ``i`` of a pooled weighted least-squares fit of information
    A (p, p) = sum J^T W J: the estimate moves by -A^-1 sum_k g_k with g_k = J_k^T w_k r_k, so parameter i by the sum
    of (A^-1)_i . g_k. Ju, Jv (n, p): the residuals' Jacobians (u and v rows); wru, wrv (n,): the weighted residuals
    px. None when A is singular."""
    try:
        a = np.linalg.solve(A, np.eye(len(A))[i])                                # (A^-1)_i (A symmetric)
    except np.linalg.LinAlgError:
        return None
    return (Ju @ a) * wru + (Jv @ a) * wrv


def frame_sums(shares: np.ndarray, sizes: np.ndarray) -> np.ndarray:
    """Pair shares (n,) summed per frame -> (F,); sizes (F,): the pairs of each frame, consecutive in that order
    (sum(sizes) = n)."""
    cs = np.concatenate([[0.0], np.cumsum(shares)])
    k = np.concatenate([[0], np.cumsum(sizes)])
    return cs[k[1:]] - cs[k[:-1]]


def blocked_variance(frame_shares: np.ndarray, min_blocks: int = MIN_BLOCKS) -> float:
    """The variance of a fitted parameter from its frames' shares (F,) in time order (:func:`parameter_shares`
    summed by :func:`frame_sums`), allowing errors correlated within a frame and over consecutive frames; 0 with
    fewer than ``min_blocks`` frames.

    Independent frames: var = sum (s_f - mean s)^2 F / (F - 1) (the sandwich, frames as clusters: a person's joints
    in one frame share one error). Frames correlated over time: the same over the sums S_b of blocks of b
    consecutive frames (Flyvbjerg-Petersen blocking), var_b = sum_blocks (S_b - mean S)^2 n_b / (n_b - 1); the largest
    over b = 1, 2, 4, ... with at least ``min_blocks`` blocks. A body that stands still for the whole window shares
    its error over every frame, which no blocking sees (as in the pose filter's
    :meth:`~freecap_core.matching.camera_pose_filter.PoseFilter.honest_cov`, whose common part is one frame's
    information; here :func:`clustered_variance` over persons)."""
    F = len(frame_shares)
    best, b = 0.0, 1
    while F >= min_blocks and F // b >= min_blocks:
        nb = F // b
        S = frame_shares[F - nb * b:].reshape(nb, b).sum(1)  # the newest nb * b frames
        best = max(best, float(((S - S.mean()) ** 2).sum()) * nb / (nb - 1) * F / (nb * b))
        b *= 2
    return best


def clustered_variance(shares: np.ndarray, labels: np.ndarray) -> float:
    """The variance of a fitted parameter from its pairs' shares (n,) (:func:`parameter_shares`), allowing every pair
    of a cluster (``labels`` (n,): a person's LiDAR track id) to share one error over the whole window -- the
    sandwich with persons as clusters: var = sum_c (S_c - mean S)^2 C / (C - 1), S_c the sum of cluster c's shares;
    0 with fewer than 2 clusters (one person's persistent error is not told from the truth by any scatter). A
    person's skeleton offset between the LiDAR and the detector and a detector's bias on one body persist for
    seconds, which no blocking over frames shows when the same people stay in view."""
    ids, inv = np.unique(np.asarray(labels), return_inverse=True)
    C = len(ids)
    if C < 2:
        return 0.0
    S = np.bincount(inv, weights=shares, minlength=C)
    return float(((S - S.mean()) ** 2).sum()) * C / (C - 1)


def _rvec_jacobian(R: np.ndarray, rvec: np.ndarray, h: float = 1e-6) -> np.ndarray:
    """d rvec / d delta (3, 3) at R = rotation of ``rvec``, for R' = exp([delta]x) R (central differences)."""
    M = np.zeros((3, 3))
    for k in range(3):
        d = np.zeros(3)
        d[k] = h
        rp = same_branch(opencv_matrix_to_rvec(opencv_rvec_to_matrix(d) @ R), rvec)
        rm = same_branch(opencv_matrix_to_rvec(opencv_rvec_to_matrix(-d) @ R), rvec)
        M[:, k] = (rp - rm) / (2 * h)
    return M


def _median_error(X, x, R, t, K) -> float:
    """Median re-projection error (px) of the pairs X (n, 3) world, x (n, 2) px under (R, t) and K; inf when a
    point is behind the camera."""
    c = X @ R.T + t
    if not (c[:, 2] > 1e-6).all():
        return float("inf")
    uv = c[:, :2] / c[:, 2:3] * np.array([K[0, 0], K[1, 1]]) + K[:2, 2]
    return fast_median(np.linalg.norm(uv - x, axis=1))


def _safe_inv(H: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.eye(len(H)) * 1e12


def pool_survives(offset_before: float, offset_after: float, f_before: float, f_after: float,
                  offset_fused: bool = True) -> bool:
    """Whether the static pool's frames stay valid after the clock offset moved from ``offset_before`` to
    ``offset_after`` (s) and the focal length from ``f_before`` to ``f_after`` (px): an offset move under
    :data:`KEEP_OFFSET_S` shifts the LiDAR joints by ~1-4 cm -- when the new offset is a fused estimate
    (``offset_fused``: the refit kept offset information). A refit that starts its offset estimate over (a jump,
    or a focal length still converging) says the offset the pooled joints were interpolated at was not known yet;
    pairs at that stale offset mixed with pairs at the new one bias the pooled pose and focal length (a camera
    without K kept pairs over moves of 24 and 22 ms: 11 cm / 1.3 % off), so then only a move under
    :data:`KEEP_UNFUSED_OFFSET_S` (~1.4 cm of joint motion) keeps them. The pool holds raw pairs (LiDAR joints,
    pixels), which a focal length does not change: the pooled fit re-estimates it."""
    del f_before, f_after
    return abs(offset_after - offset_before) < (KEEP_OFFSET_S if offset_fused else KEEP_UNFUSED_OFFSET_S)
