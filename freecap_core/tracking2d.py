"""Per-camera 2D multi-person tracker: COCO-17 keypoints (+ boxes) in, stable track ids out.

Standalone (numpy + scipy only) so that any camera-side code can reuse it::

    tracker = Tracker2D(Tracker2DConfig())
    ids = tracker.update(keypoints, scores, t)   # keypoints (D, 17, 2) px, scores (D, 17), t seconds -> (D,) int64

Each track keeps its last keypoints and a keypoint velocity (px/s, smoothed). A new frame is
associated to the tracks by the Hungarian algorithm on a normalised keypoint distance: the
score-weighted mean distance between the detection's keypoints and the track's
constant-velocity prediction, divided by the track's size (the diagonal of its keypoint box).
Pairs above ``gate`` are never associated; unassociated detections start new tracks (ids count
up from 0 and are never reused); tracks unseen for ``max_age_s`` are dropped. NaN keypoints or
score-0 keypoints are ignored; a detection with fewer than ``min_keypoints`` usable keypoints
gets id -1 and never touches a track.

>>> import numpy as np
>>> tr = Tracker2D()
>>> kp = np.random.default_rng(0).uniform(0, 100, (2, 17, 2)) + np.array([[[0, 0]], [[500, 0]]])
>>> tr.update(kp, np.ones((2, 17)), 0.0).tolist()
[0, 1]
>>> tr.update(kp[::-1] + 2.0, np.ones((2, 17)), 0.033).tolist()
[1, 0]
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment

from .errors import ShapeError
from .skeleton import NUM_COCO


@dataclass(frozen=True)
class Tracker2DConfig:
    """gate: largest normalised keypoint distance (fraction of the person's size) still associated;
    max_age_s: a track unseen this long is dropped; velocity_smoothing: weight of the newest
    velocity measurement (0..1); min_keypoints: keypoints with score >= min_score a detection needs;
    max_predict_s: the constant-velocity prediction is capped at this horizon."""

    gate: float = 0.5
    max_age_s: float = 1.0
    velocity_smoothing: float = 0.5
    min_keypoints: int = 4
    min_score: float = 0.05
    max_predict_s: float = 0.3

    def __post_init__(self):
        if not (self.gate > 0 and self.max_age_s > 0 and 0 < self.velocity_smoothing <= 1):
            raise ShapeError("Tracker2DConfig: gate and max_age_s must be > 0, velocity_smoothing in (0, 1]")


class Tracker2D:
    """Hungarian keypoint tracker for one camera (module docstring)."""

    def __init__(self, config: Tracker2DConfig | None = None):
        self.config = config or Tracker2DConfig()
        self._next_id = 0
        self._ids = np.zeros(0, np.int64)
        self._kp = np.zeros((0, NUM_COCO, 2))     # last keypoints, px (0 where unknown)
        self._w = np.zeros((0, NUM_COCO))         # 1 where the keypoint is known
        self._vel = np.zeros((0, NUM_COCO, 2))    # px / s
        self._t = np.zeros(0)                     # last time seen, s
        self._sz = np.zeros(0)                    # size of the last keypoints, px (``_size``)
        self._last_t: float | None = None

    @property
    def track_ids(self) -> np.ndarray:
        """Ids of the live tracks."""
        return self._ids.copy()

    def reset(self) -> None:
        self.__init__(self.config)

    def update(self, keypoints: np.ndarray, scores: np.ndarray, t: float, boxes: np.ndarray | None = None) -> np.ndarray:
        """Associate one frame's detections (keypoints (D, 17, 2) px, scores (D, 17), time t s) -> ids (D,).

        ``boxes`` (D, 4) is accepted for API symmetry with detectors and only used for a detection's
        size when its keypoints span less than a pixel. A frame older than the previous one resets
        the tracker (a camera restarted or a recording looped). Raises :class:`ShapeError` only on
        arrays of the wrong shape.
        """
        kp = np.asarray(keypoints, float)
        sc = np.asarray(scores, float)
        if kp.ndim != 3 or kp.shape[1:] != (NUM_COCO, 2) or sc.shape != kp.shape[:2]:
            raise ShapeError(f"Tracker2D.update: keypoints (D, 17, 2) and scores (D, 17) expected, got {kp.shape}, {sc.shape}")
        cfg = self.config
        t = float(t)
        if self._last_t is not None and t < self._last_t:
            self.reset()
        self._last_t = t
        D = len(kp)
        ok_kp = np.isfinite(kp).all(-1) & (sc >= cfg.min_score)
        w = ok_kp.astype(float)
        kp0 = np.where(ok_kp[..., None], kp, 0.0)
        usable = ok_kp.sum(1) >= cfg.min_keypoints
        # drop stale tracks
        alive = (t - self._t) <= cfg.max_age_s
        if not alive.all():
            self._keep(alive)
        out = np.full(D, -1, np.int64)
        det = np.flatnonzero(usable)
        T = len(self._ids)
        assigned_det = np.zeros(len(det), bool)
        if T and len(det):
            dt = np.clip(t - self._t, 0.0, cfg.max_predict_s)               # (T,)
            pred = self._kp + self._vel * dt[:, None, None]                 # (T, 17, 2)
            size = self._sz                                                 # (T,) kept up to date
            wd = w[det]                                                     # (Dd, 17)
            kd = kp0[det]
            du = pred[:, None, :, 0] - kd[None, :, :, 0]                    # (T, Dd, 17)
            dv = pred[:, None, :, 1] - kd[None, :, :, 1]
            du *= du
            dv *= dv
            du += dv
            dist = np.sqrt(du, out=du)                                      # (T, Dd, 17) px
            n = self._w @ wd.T                                              # (T, Dd) keypoints known to both
            num = np.einsum("tk,dk,tdk->td", self._w, wd, dist)             # sum_k w_t w_d dist
            cost = num / (np.maximum(n, 1e-12) * size[:, None])
            big = 1e6
            # too few common keypoints (none: cost 0 / 1e-12 = 0) -> big
            c = np.where(n >= max(cfg.min_keypoints, 1), np.fmin(cost, big), big)
            r, k = linear_sum_assignment(c)
            good = c[r, k] <= cfg.gate
            r, k = r[good], k[good]
            if len(r):
                di = det[k]
                dtr = t - self._t[r]
                a = cfg.velocity_smoothing
                v_new = (kp0[di] - self._kp[r]) / np.maximum(dtr, 1e-3)[:, None, None]
                both = (self._w[r] * w[di])[..., None] > 0
                v_new = np.where(both & (dtr[:, None, None] > 0), v_new, self._vel[r])
                self._vel[r] = (1 - a) * self._vel[r] + a * v_new
                self._kp[r] = np.where(w[di][..., None] > 0, kp0[di], pred[r])
                self._w[r] = np.maximum(w[di], self._w[r])
                self._sz[r] = self._size(self._kp[r], self._w[r])
                self._t[r] = t
                out[di] = self._ids[r]
                assigned_det[k] = True
        new = det[~assigned_det]
        if len(new):
            ids = np.arange(self._next_id, self._next_id + len(new), dtype=np.int64)
            self._next_id += len(new)
            self._ids = np.concatenate([self._ids, ids])
            self._kp = np.concatenate([self._kp, kp0[new]])
            self._w = np.concatenate([self._w, w[new]])
            self._vel = np.concatenate([self._vel, np.zeros((len(new), NUM_COCO, 2))])
            self._t = np.concatenate([self._t, np.full(len(new), t)])
            self._sz = np.concatenate([self._sz, self._size(kp0[new], w[new])])
            out[new] = ids
        return out

    def _keep(self, mask):
        self._ids, self._kp, self._w = self._ids[mask], self._kp[mask], self._w[mask]
        self._vel, self._t, self._sz = self._vel[mask], self._t[mask], self._sz[mask]

    @staticmethod
    def _size(kp, w):
        """Diagonal (T,) px of the box of each track's known keypoints (at least 10 px)."""
        known = w > 0
        if known.all():  # the usual case (a track's keypoints stay known once seen): no masking
            d = kp.max(1) - kp.min(1)
        else:
            known = known[..., None]
            d = np.where(known, kp, -1e12).max(1) - np.where(known, kp, 1e12).min(1)  # (T, 2)
            d = np.maximum(d, 0.0)  # no known keypoint: -2e12
        return np.maximum(np.sqrt((d * d).sum(-1)), 10.0)


__all__ = ["Tracker2D", "Tracker2DConfig"]
