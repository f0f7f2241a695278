"""The pose filter of a tracked camera: a decaying velocity on (rotation vector, camera centre), robust.

A hand-held camera shakes in rotation while its centre drifts slowly, and tvec = -R c couples the two
(0.8 deg of shake moves tvec by ~14 cm at 10 m), so the state is (rvec, camera centre in world metres)
rather than (rvec, tvec): only a centre state can be smoothed without lagging the rotation. Single-frame
outliers (a frame of bad wrists, a wrong match) are down-weighted or rejected, never followed; a real
jerk of the camera is recognised by a run of mutually consistent rejected frames, from which a
constant-velocity fit over that short window restarts the filter. The velocity is a zero-mean prior that decays
between frames (``FilterConfig.velocity_tau_s``), and one body's measurement never updates it: a camera that is
coasting stops instead of running on at a velocity it learnt from a wrong detection.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..geometry import opencv_matrix_to_rvec, opencv_rvec_to_matrix, skew
from .config import FilterConfig
from .costs import same_branch

_EYE3 = np.eye(3)
REJECT_NIS = 40.0  # normalised innovation (chi^2, 6 dof) beyond which a measurement is rejected (not followed)
ADAPT_NIS = 12.6  # chi^2(6) 95 %: innovations above it restore the full process noise and are down-weighted
JERK_RUN = 3  # this many consecutive rejected measurements that agree with each other: the camera jerked
JERK_CHI2 = 22.5  # chi^2(6) 99.9 %: the run's constant-velocity fit residual (6 dof for 3 frames) below it agrees
HONEST_WINDOW = 128  # measurements whose scatter and autocorrelation say how many of them were independent
HONEST_REFIT = 8  # kappa and the VIF are re-estimated every this many new measurements (they change slowly)
HONEST_MIN = 8  # fewer measurements than this: their error is taken as common to all (one frame's information)
CHI2_3_95 = 7.815  # chi^2(3) 95 %: a rotation (or centre) error inside its covariance's 95 % ellipsoid


class PoseFilter:
    """Robust Kalman filter on the camera pose: state x (12,) = (rvec, camera centre m, their velocities per s),
    covariance P (12, 12). Process model: an integrated Ornstein-Uhlenbeck velocity of correlation time tau =
    ``velocity_tau_s`` (:meth:`predict`; constant velocity with tau = 0).

    Measurements are (rvec, tvec) (6,) with their covariance (6, 6) from the LM fit, converted to the
    state's coordinates (:meth:`to_state`). With NIS the normalised innovation (chi^2, 6 dof):

    * NIS <= :data:`ADAPT_NIS`: the Kalman update;
    * ADAPT_NIS < NIS <= :data:`REJECT_NIS`: the update with the measurement covariance scaled by NIS /
      ADAPT_NIS (a Huber weight: the measurement's pull is bounded), and the full process noise restored;
    * NIS > REJECT_NIS and the frame's own data reject the prediction (``supported``: every joint moved, a
      jerk): the filter restarts on the measurement, keeping its velocity;
    * a measurement from one body (``one_body``): rejected above ADAPT_NIS already, and never part of a run;
      taken in, it updates the pose only -- the velocity is a consider state (Schmidt-Kalman: its gain is 0, its
      covariance and cross-covariance propagate exactly), since one body's fit cannot tell the camera's motion
      from the body's own;
    * NIS > REJECT_NIS otherwise: rejected -- the state is the prediction (a bad frame is never followed). When
      :data:`JERK_RUN` consecutive measurements are rejected and a constant-velocity fit over them explains
      them (residual chi^2 below :data:`JERK_CHI2`), the camera really moved: the filter restarts on that
      fit's pose and velocity (``resets`` counts these).

    While innovations stay consistent the process noise shrinks to ``adaptive_min`` of ``accel_*`` and a
    steady camera's poses average over time. :meth:`hold` pins the state to a static camera's pooled pose.

    ``P`` is the filter's own covariance, which treats every frame's measurement as independent;
    :meth:`honest_cov` is the pose covariance to report, corrected for errors correlated over frames.
    """

    def __init__(self, config: FilterConfig | None = None):
        cfg = config or FilterConfig()
        self.q = np.array([cfg.accel_rot] * 3 + [cfg.accel_trans] * 3)
        self.adaptive_min = float(cfg.adaptive_min)
        self.velocity_tau_s = float(cfg.velocity_tau_s)
        self.scale = 1.0
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self._fq = None  # ((dt, scale), F, Q) of the last prediction
        self.resets = 0  # times the filter restarted on a run of rejected measurements (the camera jerked)
        self.rejected = 0  # measurements rejected in all
        self._run: deque = deque(maxlen=JERK_RUN)  # the current run of rejected measurements (t, z (6,), S (6, 6))
        # the last measurements in the state's coordinates (t, z (6,), S (6, 6)), for :meth:`honest_cov`
        self._hist: deque = deque(maxlen=HONEST_WINDOW)
        self._hist_added = 0  # measurements added to _hist since it was last cleared
        self._shown = None  # (_hist_added when fitted, kappa (6,), VIF (6,)): refitted every HONEST_REFIT measurements
        # residuals z - x (6,) of the state just after each of the last HONEST_REFIT measurements it took in: their
        # mean is how far the state lags its own measurements (:meth:`honest_cov`)
        self._lag: deque = deque(maxlen=HONEST_REFIT)
        self._honest_memo = None  # (the objects, the counts, the covariance) of the last honest_cov (its state's key)

    def reset(self):
        self.x = self.P = self.t = None
        self.scale = 1.0
        self._run.clear()
        self._forget()

    def hold(self, t, z, S, R=None) -> None:
        """Pin the state to a static camera's pose z = (rvec, tvec) (6,) of covariance S (6, 6) at time t, with
        zero velocity: the next prediction is that pose, whatever the last frame measured."""
        zs, Ss = self.to_state(z, S, R)
        if self.x is not None:
            zs[:3] = same_branch(zs[:3], self.x[:3])
        self.x = np.concatenate([zs, np.zeros(6)])
        P = np.zeros((12, 12))
        P[:6, :6] = Ss
        P[6:, 6:] = np.diag(np.array([1e-3] * 3 + [1e-2] * 3) ** 2)
        self.P = P
        self.t = float(t)
        self._run.clear()

    @property
    def ready(self) -> bool:
        return self.x is not None

    def to_state(self, z, S, R=None):
        """Measurement (rvec, tvec) (6,) with covariance S (6, 6) -> the state's coordinates: (rvec, camera
        centre in world metres) and the propagated covariance. R: the rotation matrix of rvec when the caller has it."""
        r = z[:3]
        if R is None:
            R = opencv_rvec_to_matrix(r)
        c = -R.T @ z[3:6]
        # dc/dr = [c]x Jr(r) (Jr the right Jacobian of SO(3)), dc/dt = -R^T
        th2 = float(r @ r)
        W = skew(r)
        if th2 < 1e-12:
            Jr = _EYE3 - 0.5 * W
        else:
            th = math.sqrt(th2)
            Jr = _EYE3 - ((1 - math.cos(th)) / th2) * W + ((th - math.sin(th)) / (th2 * th)) * (W @ W)
        J = np.zeros((6, 6))
        J[0, 0] = J[1, 1] = J[2, 2] = 1.0
        J[3:, :3] = skew(c) @ Jr
        J[3:, 3:] = -R.T
        return np.concatenate([r, c]), J @ S @ J.T

    def pose_vector(self, x) -> np.ndarray:
        """State x (>= 6,) -> (rvec, tvec) (6,)."""
        return np.concatenate([x[:3], -opencv_rvec_to_matrix(x[:3]) @ x[3:6]])

    def pose(self, x=None) -> tuple[np.ndarray, np.ndarray]:
        """(R world->camera (3, 3), tvec (3,) m) of the state x (12,) (default: the current state)."""
        x = self.x if x is None else x
        R = opencv_rvec_to_matrix(x[:3])  # one Rodrigues: pose_vector's R, the same rvec
        return R, -R @ x[3:6]

    def init(self, t, z, S, R=None):
        z, S = self.to_state(z, S, R)
        self.x = np.concatenate([z, np.zeros(6)])
        self.P = np.zeros((12, 12))
        self.P[:6, :6] = S
        self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
        self.t = float(t)
        self._forget()
        self._remember(self.t, z, S)

    def predict(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pose at t -> (x (12,), P (12, 12)), without committing.

        Per component, pose p and velocity v driven by white acceleration of spectral density q (``accel_*`` x the
        adaptive scale) with the velocity decaying at rate 1 / tau: dv = -v / tau dt + dW. Over dt, with
        a = exp(-dt / tau): p' = p + tau (1 - a) v, v' = a v, and the process noise
        Q_vv = q tau (1 - a^2) / 2, Q_pv = q tau^2 (1 - a)^2 / 2, Q_pp = q tau^2 (dt - 2 tau (1 - a) + tau (1 - a^2) / 2)
        (-> q dt, q dt^2 / 2, q dt^3 / 3 of the constant-velocity model when dt << tau). A velocity v carries the
        pose at most tau v however long the camera coasts, and the pose variance grows as q tau^2 dt, not q dt^3 / 3:
        the process noise of 0.5 s of coasting at its full scale is 13.8 deg of 1 sigma against 16.5 with constant
        velocity (1 s: 33 against 47), and a velocity's own uncertainty adds tau (1 - a) of it, not dt of it."""
        dt = max(0.0, float(t) - self.t)
        key = (dt, self.scale)
        if self._fq is None or self._fq[0] != key:  # camera frames come at a steady rate: dt repeats
            F = np.eye(12)
            q = self.q * self.scale
            Q = np.zeros((12, 12))
            i6 = np.arange(6)
            tau = self.velocity_tau_s
            if tau > 0:
                a = math.exp(-dt / tau)
                F[:6, 6:] = tau * (1 - a) * np.eye(6)
                F[6:, 6:] = a * np.eye(6)
                Q[i6, i6] = q * tau ** 2 * max(0.0, dt - 2 * tau * (1 - a) + 0.5 * tau * (1 - a * a))
                Q[i6, i6 + 6] = Q[i6 + 6, i6] = q * tau ** 2 * (1 - a) ** 2 / 2
                Q[i6 + 6, i6 + 6] = q * tau * (1 - a * a) / 2
            else:
                F[:6, 6:] = dt * np.eye(6)
                Q[i6, i6] = q * dt ** 3 / 3
                Q[i6, i6 + 6] = Q[i6 + 6, i6] = q * dt ** 2 / 2
                Q[i6 + 6, i6 + 6] = q * dt
            self._fq = (key, F, Q)
        _, F, Q = self._fq
        return F @ self.x, F @ self.P @ F.T + Q

    def update(self, t, z, S, prediction=None, R=None, supported: bool = False, one_body: bool = False) -> np.ndarray:
        """Fuse the measurement z = (rvec, tvec) (6,) of covariance S (6, 6) at time t -> the filtered (rvec, tvec)
        (6,). ``prediction``: :meth:`predict`'s answer for t when the caller has it. ``supported``: the frame's own
        data reject the prediction (its pairs' median re-projection error under the predicted pose is several
        times that under the measured one: every joint moved, not a few) -- an implausible innovation is then a
        jerk of the camera, and the filter restarts on the measurement (keeping its velocity) instead of
        rejecting it. ``one_body``: the measurement rests on one matched person, whose detection can be wrong as a
        whole (two people merged into one body, a mixed skeleton) and is then fitted well by a wrong pose: it is
        rejected already beyond :data:`ADAPT_NIS` (no Huber band) and never joins a run of rejected measurements,
        so one body moves the pose only through ordinary Kalman updates (while coasting, the prediction's covariance
        grows until it covers the measurement), and never the velocity: its update is a Schmidt-Kalman one with the
        velocity as a consider state (gain rows 0; P+ = (I - K H) P (I - K H)^T + K S K^T, the Joseph form, exact
        for this gain)."""
        x, P = self.predict(t) if prediction is None else prediction
        z, S = self.to_state(z.copy(), S, R)
        z[:3] = same_branch(z[:3], x[:3])  # rvec is a chart: keep the measurement on the prediction's branch
        y = z - x[:6]
        try:
            nis = float(y @ np.linalg.solve(P[:6, :6] + S, y))
        except np.linalg.LinAlgError:
            nis = np.inf
        # adaptive process noise: consistent innovations (a steady camera) shrink it towards
        # ``adaptive_min`` so that poses average over time; surprising ones restore it at once
        if np.isfinite(nis) and nis > ADAPT_NIS:
            self.scale = min(1.0, self.scale * 8.0)
        else:
            self.scale = max(self.adaptive_min, self.scale * 0.85)
        self.t = float(t)
        if supported and np.isfinite(nis) and nis > REJECT_NIS:
            self.resets += 1
            self.x = np.concatenate([z, x[6:]])
            self.P = np.zeros((12, 12))
            self.P[:6, :6] = S
            self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
            self._run.clear()
            self._forget()  # the frames before the jerk measured another pose
            self._remember(t, z, S)
            return self.pose_vector(self.x)
        if not np.isfinite(nis) or nis > (ADAPT_NIS if one_body else REJECT_NIS):
            self.rejected += 1
            if one_body:  # one body cannot show that the camera moved, alone or over a run of frames
                self._run.clear()
                self.x, self.P = x, P
                return self.pose_vector(self.x)
            self._run.append((float(t), z, S))
            fit = self._jerk_fit() if len(self._run) == JERK_RUN else None
            if fit is None:
                self.x, self.P = x, P  # rejected: the prediction stands
            else:
                self.resets += 1
                self.x, self.P = fit
                self._forget()
                for tk, zk, Sk in self._run:
                    self._remember(tk, zk, Sk)
                self._run.clear()
            return self.pose_vector(self.x)
        self._run.clear()
        if nis > ADAPT_NIS:
            S = S * (nis / ADAPT_NIS)  # Huber: the pull of a surprising measurement is bounded
        self._remember(t, z, S)  # a measurement the state takes in (rejected ones are not)
        H_P = P[:6]
        try:
            K = np.linalg.solve(P[:6, :6] + S, H_P).T
        except np.linalg.LinAlgError:
            self.x, self.P = x, P
            return self.pose_vector(self.x)
        if one_body:
            # one body's fit cannot tell the camera's motion from the body's own (a merged detection moves with its
            # people): its information on the velocity is taken as none
            K[6:] = 0.0
            IKH = np.eye(12)
            IKH[:, :6] -= K
            self.x = x + K @ y
            self.P = IKH @ P @ IKH.T + K @ S @ K.T
        else:
            self.x = x + K @ y
            self.P = P - K @ H_P
        self._lag.append(z - self.x[:6])
        return self.pose_vector(self.x)

    def _jerk_fit(self):
        """A constant-velocity fit (pose at the newest measurement and velocity) of the run of rejected
        measurements, weighted by their covariances -> (x (12,), P (12, 12)) when its residual chi^2 says they
        agree with each other (the camera moved), else None (scattered bad frames: keep rejecting)."""
        run = list(self._run)
        t_last = run[-1][0]
        ref = run[-1][1][:3]
        A_rows, b_rows, W_blocks = [], [], []
        for tk, zk, Sk in run:
            zk = zk.copy()
            zk[:3] = same_branch(zk[:3], ref)
            A = np.zeros((6, 12))
            A[:, :6] = np.eye(6)
            A[:, 6:] = (tk - t_last) * np.eye(6)
            A_rows.append(A)
            b_rows.append(zk)
            try:
                W_blocks.append(np.linalg.inv(Sk))
            except np.linalg.LinAlgError:
                return None
        N = sum(A.T @ W @ A for A, W in zip(A_rows, W_blocks))
        rhs = sum(A.T @ W @ b for A, W, b in zip(A_rows, W_blocks, b_rows))
        try:
            x = np.linalg.solve(N, rhs)
            P = np.linalg.inv(N)
        except np.linalg.LinAlgError:
            return None
        chi2 = sum(float((b - A @ x) @ W @ (b - A @ x)) for A, W, b in zip(A_rows, W_blocks, b_rows))
        if not (np.all(np.isfinite(x)) and chi2 < JERK_CHI2):
            return None
        return x, P


    def _remember(self, t, z, S) -> None:
        self._hist.append((float(t), np.array(z, float), S))
        self._hist_added += 1

    def _forget(self) -> None:
        self._lag.clear()
        self._hist.clear()
        self._hist_added = 0
        self._shown = None

    def honest_cov(self) -> np.ndarray | None:
        """The covariance (6, 6) of the current (rvec, camera centre m) to report, or None before the first
        measurement: :attr:`P` corrected for measurement errors that are correlated over frames (a person's
        pose error, a keypoint detector's bias on a body held still), which the filter's update counts as
        independent information every frame.

        Per state component i over the last :data:`HONEST_WINDOW` measurements z_k of claimed variance s_k (the
        LM information inflated by the residuals), whitened u_k = (z_k - trend_k) / sqrt(s_k) about a quadratic
        trend in time (the camera's own motion): kappa = mean u^2 (> 1: the measurements scatter more than they
        claim) and the variance inflation of their average by correlation, by blocking (Flyvbjerg-Petersen):
        VIF = max over block lengths b (at least 8 blocks) of b var(means of b consecutive u) / var(u) -- 1 for
        independent frames, b for frames that all agree within blocks of b. The claimed variance s splits into
        the part the scatter shows (kappa s), which averages like VIF says, and the rest ((1 - kappa)+ s),
        common to every frame of the window (a person's pose error, a bias no scatter shows), which does not
        average. The filter's P_ii ~ s / n treats n = s / P_ii frames as independent; n / VIF are. So the
        reported covariance is D P D + E S_last E (:func:`_blend`) with D_ii^2 = max(1, kappa min(n, VIF)) and
        E_ii^2 = (1 - kappa)+: the averaged part in P's shape, the common part with one frame's covariance S_last
        and its shape. With fewer than :data:`HONEST_MIN` measurements: P + S_last (one frame's information).
        kappa and VIF are re-estimated every :data:`HONEST_REFIT` measurements (a count, never a clock).

        Plus the state's lag behind its own measurements, b b^T with b (6,) the mean residual z_k - x_k (the state
        just after taking z_k in) over the last :data:`HONEST_REFIT` measurements it took in: a state still
        travelling back from a run of biased frames (or one that smooths a real turn) sits off the frames it is fed,
        which no per-frame covariance shows; for a state that follows its measurements b is noise, ~ 1 / 8 of a
        residual's variance."""
        if self.P is None:
            return None
        # the same state gives the same covariance: a tracked frame asks before its update (the scale evidence's
        # systematic variance) what the last frame's estimate asked after it. The key holds the objects it compares
        # (P and the newest remembered measurement and residual are replaced, never changed, by every update)
        objs = (self.P, self._hist[-1] if self._hist else None, self._lag[-1] if self._lag else None)
        counts = (self._hist_added, len(self._hist), len(self._lag))
        memo = self._honest_memo
        if memo is not None and memo[1] == counts and all(a is b for a, b in zip(memo[0], objs)):
            return memo[2].copy()
        cov = self._honest_cov()
        self._honest_memo = (objs, counts, cov)
        return cov.copy()

    def _honest_cov(self) -> np.ndarray:
        """:meth:`honest_cov` computed afresh (P set)."""
        P = np.array(self.P[:6, :6])
        if not self._hist:
            return P
        s_last = np.maximum(np.diag(self._hist[-1][2]), 1e-18)
        n = np.maximum(1.0, s_last / np.maximum(np.diag(P), 1e-18))  # frames the filter averages, per component
        m = len(self._hist)
        S_last = self._hist[-1][2]
        if m < HONEST_MIN:
            return _blend(P, np.ones(6), S_last, np.ones(6))  # too few to tell: one frame's information
        if self._shown is None or self._hist_added - self._shown[0] >= HONEST_REFIT:
            self._shown = (self._hist_added, *self._scatter())
        _, kappa, vif = self._shown
        # the part of the claimed variance the scatter shows averages as vif says; the rest (1 - kappa)+ is
        # common to every frame of the window (a bias no scatter shows) and does not average at all
        return _blend(P, kappa * np.minimum(n, vif), S_last, np.maximum(0.0, 1.0 - kappa)) + self._lag_cov()

    def _lag_cov(self) -> np.ndarray:
        """b b^T (6, 6), b the mean residual of the state's last :data:`HONEST_REFIT` measurements (:meth:`honest_cov`);
        zero before it has that many."""
        if len(self._lag) < HONEST_REFIT:
            return np.zeros((6, 6))
        b = np.mean(np.array(self._lag), axis=0)
        return np.outer(b, b)


    def _scatter(self) -> tuple[np.ndarray, np.ndarray]:
        """(kappa (6,), VIF (6,)) of the remembered measurements (:meth:`honest_cov`)."""
        m = len(self._hist)
        ts = np.array([h[0] for h in self._hist])
        Z = np.array([h[1] for h in self._hist])
        if np.ptp(Z[:, :3], axis=0).max() > np.pi:  # the filter keeps measurements on its branch: rarely needed
            Z[:, :3] = np.array([same_branch(z[:3], Z[-1, :3]) for z in Z[:, :3]])
        sd = np.sqrt(np.maximum(np.array([np.diag(h[2]) for h in self._hist]), 1e-18))
        dt = ts - ts[-1]
        A = np.stack([np.ones_like(dt), dt, dt ** 2], axis=1)
        coef, *_ = np.linalg.lstsq(A, Z, rcond=None)
        U = (Z - A @ coef) / sd  # whitened scatter about the camera's motion (m, 6)
        kappa = np.maximum((U ** 2).sum(0) / max(m - 3, 1), 1e-12)
        vif = np.ones(6)
        b = 2
        while m // b >= 8:
            k = m // b
            means = U[m - k * b:].reshape(k, b, 6).mean(1)
            vif = np.maximum(vif, b * means.var(0, ddof=1) / kappa)
            b *= 2
        return kappa, vif


def _blend(P, seen, S, common) -> np.ndarray:
    """D P D + E S E with D = diag(sqrt(seen)), E = diag(sqrt(common)): the averaged part of the error (P's
    structure, inflated by ``seen`` (6,)) plus the part common to every frame (one frame's S, its share ``common``
    (6,), at least 1)."""
    d = np.sqrt(np.maximum(seen, 1.0))
    e = np.sqrt(np.maximum(common, 0.0))
    return P * d[:, None] * d[None, :] + S * e[:, None] * e[None, :]


def rotation_sigma_deg(cov) -> float:
    """The rotation's standard deviation along its least certain axis, deg, of ``cov`` ((6, 6) of (rvec, centre)
    or (3, 3)): 2 x this is the bound the matcher's ``ok`` / ``ambiguous`` decision holds against 5 deg."""
    lam = float(np.linalg.eigvalsh(np.asarray(cov, float)[:3, :3])[-1])
    return math.degrees(math.sqrt(max(lam, 0.0)))


def rotation_error_mahalanobis(R_est, R_true, cov) -> float:
    """Squared Mahalanobis distance of an estimated rotation (world -> camera, (3, 3)) from the true one under the
    rotation block of ``cov`` ((6, 6) of (rvec, centre) or (3, 3)), in the rotation-vector chart the covariance
    is expressed in: d^2 = (r_est - r_true)^T cov_rr^-1 (r_est - r_true), r_true on r_est's branch. d^2 <=
    :data:`CHI2_3_95` for 95 % of frames when the covariance is calibrated."""
    r_e = opencv_matrix_to_rvec(np.asarray(R_est, float))
    r_t = same_branch(opencv_matrix_to_rvec(np.asarray(R_true, float)), r_e)
    d = r_e - r_t
    C = np.asarray(cov, float)[:3, :3]
    try:
        return float(d @ np.linalg.solve(C, d))
    except np.linalg.LinAlgError:
        return float("inf")
