"""The pose filter of a tracked camera: constant velocity on (rotation vector, camera centre).

A hand-held camera shakes in rotation while its centre drifts slowly, and tvec = -R c couples the two
(0.8 deg of shake moves tvec by ~14 cm at 10 m), so the state is (rvec, camera centre in world metres)
rather than (rvec, tvec): only a centre state can be smoothed without lagging the rotation.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import opencv_rvec_to_matrix, skew
from .config import FilterConfig

_EYE3 = np.eye(3)
RESET_NIS = 40.0  # normalised innovation (chi^2, 6 dof) beyond which the filter jumps onto the measurement
ADAPT_NIS = 12.6  # chi^2(6) 95 %: innovations above it restore the full process noise


class PoseFilter:
    """Constant-velocity Kalman filter on the camera pose: state x (12,) = (rvec, camera centre m, their
    velocities per s), covariance P (12, 12).

    Measurements are (rvec, tvec) (6,) with their covariance (6, 6) from the LM fit, converted to the
    state's coordinates (:meth:`to_state`). A measurement whose normalised innovation is implausible (the
    camera jerked) resets the filter onto it, so a hand-held camera is followed without lag; while
    innovations stay consistent the process noise shrinks to ``adaptive_min`` of ``accel_*`` and a steady
    camera's poses average over time.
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
        self.resets = 0  # times the filter jumped onto a measurement (implausible innovation)

    def reset(self):
        self.x = self.P = self.t = None
        self.scale = 1.0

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

    def update(self, t, z, S, prediction=None, R=None) -> np.ndarray:
        x, P = self.predict(t) if prediction is None else prediction
        z, S = self.to_state(z.copy(), S, R)
        # rvec is a chart: keep the measurement on the same branch as the prediction
        y = z - x[:6]
        H_P = P[:6]
        Sy = P[:6, :6] + S
        try:
            Z = np.linalg.solve(Sy, np.concatenate([y[:, None], H_P], axis=1))  # one factorisation
            nis = float(y @ Z[:, 0])
            K = Z[:, 1:].T
        except np.linalg.LinAlgError:
            nis = np.inf
        # adaptive process noise: consistent innovations (a steady camera) shrink it towards
        # ``adaptive_min`` so that poses average over time; surprising ones restore it at once
        if np.isfinite(nis) and nis > ADAPT_NIS:
            self.scale = min(1.0, self.scale * 8.0)
        else:
            self.scale = max(self.adaptive_min, self.scale * 0.85)
        if not np.isfinite(nis) or nis > RESET_NIS:
            self.resets += 1
            dt = max(1e-3, float(t) - self.t)
            vel = (z - self.x[:6]) / dt if nis < 400.0 else np.zeros(6)
            self.x = np.concatenate([z, vel])
            self.P = np.zeros((12, 12))
            self.P[:6, :6] = S
            self.P[6:, 6:] = np.diag(np.array([0.5] * 3 + [2.0] * 3) ** 2)
        else:
            self.x = x + K @ y
            self.P = P - K @ H_P
        self.t = float(t)
        return self.pose_vector(self.x)

