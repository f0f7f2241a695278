"""The pose filter of a tracked camera: constant velocity on (rotation vector, camera centre), robust.

A hand-held camera shakes in rotation while its centre drifts slowly, and tvec = -R c couples the two
(0.8 deg of shake moves tvec by ~14 cm at 10 m), so the state is (rvec, camera centre in world metres)
rather than (rvec, tvec): only a centre state can be smoothed without lagging the rotation. Single-frame
outliers (a frame of bad wrists, a wrong match) are down-weighted or rejected, never followed; a real
jerk of the camera is recognised by a run of mutually consistent rejected frames, from which a
constant-velocity fit over that short window restarts the filter.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np

from ..geometry import opencv_rvec_to_matrix, skew
from .config import FilterConfig
from .costs import same_branch

_EYE3 = np.eye(3)
REJECT_NIS = 40.0  # normalised innovation (chi^2, 6 dof) beyond which a measurement is rejected (not followed)
ADAPT_NIS = 12.6  # chi^2(6) 95 %: innovations above it restore the full process noise and are down-weighted
JERK_RUN = 3  # this many consecutive rejected measurements that agree with each other: the camera jerked
JERK_CHI2 = 22.5  # chi^2(6) 99.9 %: the run's constant-velocity fit residual (6 dof for 3 frames) below it agrees


class PoseFilter:
    """Robust constant-velocity Kalman filter on the camera pose: state x (12,) = (rvec, camera centre m, their
    velocities per s), covariance P (12, 12).

    Measurements are (rvec, tvec) (6,) with their covariance (6, 6) from the LM fit, converted to the
    state's coordinates (:meth:`to_state`). With NIS the normalised innovation (chi^2, 6 dof):

    * NIS <= :data:`ADAPT_NIS`: the Kalman update;
    * ADAPT_NIS < NIS <= :data:`REJECT_NIS`: the update with the measurement covariance scaled by NIS /
      ADAPT_NIS (a Huber weight: the measurement's pull is bounded), and the full process noise restored;
    * NIS > REJECT_NIS and the frame's own data reject the prediction (``supported``: every joint moved, a
      jerk): the filter restarts on the measurement, keeping its velocity;
    * NIS > REJECT_NIS otherwise: rejected -- the state is the prediction (a bad frame is never followed). When
      :data:`JERK_RUN` consecutive measurements are rejected and a constant-velocity fit over them explains
      them (residual chi^2 below :data:`JERK_CHI2`), the camera really moved: the filter restarts on that
      fit's pose and velocity (``resets`` counts these).

    While innovations stay consistent the process noise shrinks to ``adaptive_min`` of ``accel_*`` and a
    steady camera's poses average over time. :meth:`hold` pins the state to a static camera's pooled pose.
    """

    def __init__(self, config: FilterConfig | None = None):
        cfg = config or FilterConfig()
        self.q = np.array([cfg.accel_rot] * 3 + [cfg.accel_trans] * 3)
        self.adaptive_min = float(cfg.adaptive_min)
        self.scale = 1.0
        self.x: np.ndarray | None = None
        self.P: np.ndarray | None = None
        self.t: float | None = None
        self._fq = None  # ((dt, scale), F, Q) of the last prediction
        self.resets = 0  # times the filter restarted on a run of rejected measurements (the camera jerked)
        self.rejected = 0  # measurements rejected in all
        self._run: deque = deque(maxlen=JERK_RUN)  # the current run of rejected measurements (t, z (6,), S (6, 6))

    def reset(self):
        self.x = self.P = self.t = None
        self.scale = 1.0
        self._run.clear()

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
        v = self.pose_vector(self.x if x is None else x)
        return opencv_rvec_to_matrix(v[:3]), v[3:6]

    def init(self, t, z, S, R=None):
        z, S = self.to_state(z, S, R)
        self.x = np.concatenate([z, np.zeros(6)])
        self.P = np.zeros((12, 12))
        self.P[:6, :6] = S
        self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
        self.t = float(t)

    def predict(self, t) -> tuple[np.ndarray, np.ndarray]:
        """Predicted pose at t -> (x (12,), P (12, 12)), without committing."""
        dt = max(0.0, float(t) - self.t)
        key = (dt, self.scale)
        if self._fq is None or self._fq[0] != key:  # camera frames come at a steady rate: dt repeats
            F = np.eye(12)
            F[:6, 6:] = dt * np.eye(6)
            q = self.q * self.scale
            Q = np.zeros((12, 12))
            i6 = np.arange(6)
            Q[i6, i6] = q * dt ** 3 / 3
            Q[i6, i6 + 6] = Q[i6 + 6, i6] = q * dt ** 2 / 2
            Q[i6 + 6, i6 + 6] = q * dt
            self._fq = (key, F, Q)
        _, F, Q = self._fq
        return F @ self.x, F @ self.P @ F.T + Q

    def update(self, t, z, S, prediction=None, R=None, supported: bool = False) -> np.ndarray:
        """Fuse the measurement z = (rvec, tvec) (6,) of covariance S (6, 6) at time t -> the filtered (rvec, tvec)
        (6,). ``prediction``: :meth:`predict`'s answer for t when the caller has it. ``supported``: the frame's own
        data reject the prediction (its pairs' median re-projection error under the predicted pose is several
        times that under the measured one: every joint moved, not a few) -- an implausible innovation is then a
        jerk of the camera, and the filter restarts on the measurement (keeping its velocity) instead of
        rejecting it."""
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
            return self.pose_vector(self.x)
        if not np.isfinite(nis) or nis > REJECT_NIS:
            self.rejected += 1
            self._run.append((float(t), z, S))
            fit = self._jerk_fit() if len(self._run) == JERK_RUN else None
            if fit is None:
                self.x, self.P = x, P  # rejected: the prediction stands
            else:
                self.resets += 1
                self.x, self.P = fit
                self._run.clear()
            return self.pose_vector(self.x)
        self._run.clear()
        if nis > ADAPT_NIS:
            S = S * (nis / ADAPT_NIS)  # Huber: the pull of a surprising measurement is bounded
        H_P = P[:6]
        try:
            K = np.linalg.solve(P[:6, :6] + S, H_P).T
        except np.linalg.LinAlgError:
            self.x, self.P = x, P
            return self.pose_vector(self.x)
        self.x = x + K @ y
        self.P = P - K @ H_P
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

