"""LiDAR keypoints at any instant, and clock-offset search.

LiDAR and cameras are not synchronised and run at different rates. :class:`LidarBuffer` keeps
a bounded history of LiDAR persons frames (LiDAR clock, seconds) and returns every track's
joints at an arbitrary time: linear interpolation between the two bracketing frames, or
constant-velocity extrapolation past the newest frame (bounded by ``max_extrapolation_s``),
per track id. :func:`search_offset` is the 1-D coarse-to-fine search used to estimate a
camera's clock offset (``t_lidar = t_camera + offset``) from any objective. :class:`FrameInterval`
is a stream's frame interval from its own timestamps (the matcher's refit slices, the fuser's
load shedder).

Resumable searches: :func:`search_offset_steps` and :func:`minimize_bounded_steps` are the same
searches written as generators over an objective that is itself a generator (it may ``yield``
between pieces of its work and ``return`` its value), so a caller can run a search a few
milliseconds at a time (``next()`` advances it to the objective's next ``yield``) and
:func:`run_steps` runs one to completion. The matcher's clock/focal refits run this way, time-sliced
over camera frames.

>>> import numpy as np
>>> buf = LidarBuffer(horizon_s=2.0)
>>> j = np.zeros((1, 24, 3))
>>> buf.push(0.0, np.array([7]), j, np.ones((1, 24)))
>>> buf.push(0.1, np.array([7]), j + 1.0, np.ones((1, 24)))
>>> ids, joints, conf = buf.at(0.05)
>>> ids.tolist(), round(float(joints[0, 0, 0]), 3)
([7], 0.5)
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import numpy as np

from .skeleton import NUM_JOINTS


class FrameInterval:
    """A stream's frame interval, s: the median of its last ``samples`` positive frame-to-frame gaps on its own
    clock. A gap that is not positive (a repeated frame, a clock jump back) is no interval and is not kept.

    >>> iv = FrameInterval(samples=4)
    >>> for t in (0.0, 0.1, 0.2, 0.15, 0.35):
    ...     iv.push(t)
    >>> round(iv.median_s, 3)
    0.1
    """

    def __init__(self, samples: int):
        if samples < 1:
            raise ValueError(f"samples must be >= 1, got {samples}")
        self._gaps: deque[float] = deque(maxlen=int(samples))
        self._last_t: float | None = None

    def push(self, t: float | None) -> None:
        """A frame at ``t`` s (the stream's clock; None or non-finite: not known, ignored)."""
        if t is None or not math.isfinite(t):
            return
        if self._last_t is not None and t > self._last_t:
            self._gaps.append(float(t) - self._last_t)
        self._last_t = float(t)

    def restart(self) -> None:
        """A new stream: the next frame has no previous one (the gaps kept stay)."""
        self._last_t = None

    @property
    def median_s(self) -> float | None:
        """The median of the kept gaps, s (None before the second frame)."""
        if not self._gaps:
            return None
        return float(np.median(np.fromiter(self._gaps, float, len(self._gaps))))


def frames_for_camera_time(frames: int, interval_s: float | None, reference_fps: float | None) -> int:
    """Frames of a camera whose frame interval is ``interval_s`` (s, its clock; :class:`FrameInterval`) that stand
    for the camera time of ``frames`` frames at ``reference_fps``: max(1, round(frames / reference_fps /
    interval_s)), never more than ``frames`` (a camera at or faster than the reference rate: ``frames`` unchanged);
    ``frames`` unchanged too while the interval is not known yet or no reference rate is set (0 / None); 0 stays 0.
    Used for the matcher's schedules that stand for time, not for a number of samples (the refit slots, the flip
    checks).

    >>> frames_for_camera_time(10, 1 / 30, 30.0), frames_for_camera_time(10, 1 / 60, 30.0), frames_for_camera_time(240, 0.2, 30.0)
    (10, 10, 40)
    >>> frames_for_camera_time(10, 0.2, 30.0), frames_for_camera_time(20, 1.0, 30.0), frames_for_camera_time(10, None, 30.0)
    (2, 1, 10)
    """
    frames = int(frames)
    if frames <= 0 or not reference_fps or interval_s is None or not interval_s > 0:
        return frames
    return int(min(frames, max(1, round(frames / float(reference_fps) / float(interval_s)))))


@dataclass(frozen=True)
class _LidarFrame:
    t: float
    ids: np.ndarray      # (P,) int64, sorted
    joints: np.ndarray   # (P, 24, 3) metres, world
    conf: np.ndarray     # (P, 24)


class LidarBuffer:
    """Bounded, time-ordered history of LiDAR persons frames with per-track interpolation.

    horizon_s: how much history to keep (seconds of LiDAR clock); max_extrapolation_s: how far
    past the newest (or before the oldest) frame :meth:`at` still answers, using the velocity
    of the last two frames of each track; max_gap_s: two bracketing frames further apart than
    this are not interpolated (the nearer one is used instead). reduce: optional
    ``f(joints (P, 24, 3), confidence (P, 24)) -> (joints (P, J, 3), confidence (P, J))`` applied once
    per pushed frame (after non-finite joints got confidence 0); :meth:`at` then returns the reduced
    joints. It must commute with linear interpolation -- selecting joints, averaging them, taking
    minima of confidences -- e.g. :func:`~freecap_core.bodypose.lidar_pcm_joints` (the matcher
    interpolates its 15 PCM joints instead of reducing 24 interpolated joints every camera frame).
    """

    def __init__(self, horizon_s: float = 3.0, max_extrapolation_s: float = 0.35, max_gap_s: float = 0.5,
                 reduce=None):
        self.reduce = reduce
        self.horizon_s = float(horizon_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.max_gap_s = float(max_gap_s)
        self._frames: deque[_LidarFrame] = deque()
        self._times = np.zeros(0)

    def __len__(self) -> int:
        return len(self._frames)

    @property
    def t_range(self) -> tuple[float, float] | None:
        """(oldest, newest) LiDAR time held, or None when empty."""
        if not self._frames:
            return None
        return self._frames[0].t, self._frames[-1].t

    def push(self, t: float, track_ids, joints, confidence) -> None:
        """Add one frame: track_ids (P,), joints (P, 24, 3) metres, confidence (P, 24).

        Frames older than the newest are ignored (time order is required); non-finite joints get
        confidence 0. Never raises on a well-formed :class:`~freecap_core.frames.LidarPersons`.
        """
        t = float(t)
        if self._frames and t <= self._frames[-1].t:
            return
        ids = np.asarray(track_ids, np.int64).reshape(-1)
        order = np.argsort(ids, kind="stable")
        J = np.asarray(joints, float).reshape(len(ids), NUM_JOINTS, 3)[order]
        C = np.asarray(confidence, float).reshape(len(ids), NUM_JOINTS)[order].copy()
        bad = ~np.isfinite(J).all(-1)
        if bad.any():
            C[bad] = 0.0
            J = np.where(bad[..., None], 0.0, J)
        if self.reduce is not None:
            J, C = self.reduce(J, C)
        self._frames.append(_LidarFrame(t, ids[order], J, C))
        while len(self._frames) > 2 and self._frames[-1].t - self._frames[1].t >= self.horizon_s:
            self._frames.popleft()
        self._times = np.fromiter((f.t for f in self._frames), float, len(self._frames))

    def snapshot(self) -> LidarBuffer:
        """A frozen copy of the history held now (O(frames): frames are immutable and shared).

        Later :meth:`push` calls on either buffer do not affect the other, so a search that runs over
        many camera frames (the matcher's time-sliced refits) keeps exactly the history it started with,
        however much of it the live buffer has dropped meanwhile."""
        out = LidarBuffer(self.horizon_s, self.max_extrapolation_s, self.max_gap_s, reduce=self.reduce)
        out._frames = deque(self._frames)
        out._times = self._times  # replaced, never modified in place
        return out

    def clear(self) -> None:
        self._frames.clear()
        self._times = np.zeros(0)

    def at(self, t: float):
        """Every track's joints at LiDAR time ``t``.

        Returns (track_ids (P,), joints (P, 24, 3) metres, confidence (P, 24)); empty arrays
        when ``t`` lies outside the buffer by more than ``max_extrapolation_s``. Tracks seen in
        both bracketing frames are interpolated; a track in only one of them is taken as is
        (it appeared, left, or the LiDAR missed it once); past the newest frame, tracks are
        extrapolated with the velocity between their last two frames (a track missing from the
        newest frame is held at its previous position).
        """
        n = len(self._frames)
        nj = self._frames[0].joints.shape[1] if n else NUM_JOINTS
        empty = (np.zeros(0, np.int64), np.zeros((0, nj, 3)), np.zeros((0, nj)))
        if n == 0 or not np.isfinite(t):
            return empty
        times = self._times
        k = int(np.searchsorted(times, t, side="right"))  # times[k-1] <= t < times[k]
        if k == 0:
            if times[0] - t > self.max_extrapolation_s:
                return empty
            f = self._frames[0]
            return f.ids, f.joints, f.conf
        if k == n:
            f1 = self._frames[-1]
            dt = t - f1.t
            if dt > self.max_extrapolation_s:
                return empty
            if n == 1 or dt <= 0.0:
                return f1.ids, f1.joints, f1.conf
            f0 = self._frames[-2]
            if f1.t - f0.t > self.max_gap_s:
                return f1.ids, f1.joints, f1.conf
            # a track the newest sweep missed is held at its previous position (a one-sweep dropout)
            return self._blend(f0, f1, 1.0 + dt / (f1.t - f0.t), keep="both")
        f0, f1 = self._frames[k - 1], self._frames[k]
        if f1.t - f0.t > self.max_gap_s:
            f = f0 if t - f0.t <= f1.t - t else f1
            return f.ids, f.joints, f.conf
        return self._blend(f0, f1, (t - f0.t) / (f1.t - f0.t), keep="near")

    def brackets(self, t: float) -> bool:
        """Whether ``t`` (LiDAR clock, s) is a held frame's time or two held frames bracket it no more than
        ``max_gap_s`` apart: :meth:`at` then measures or interpolates, neither extrapolating past the newest frame
        nor holding the oldest or the nearer one."""
        n = len(self._frames)
        if n < 2 or not np.isfinite(t):
            return False
        k = int(np.searchsorted(self._times, t, side="right"))  # times[k-1] <= t < times[k]
        if k > 0 and t == self._times[k - 1]:
            return True  # a sweep's own time: its joints as measured
        return 0 < k < n and self._times[k] - self._times[k - 1] <= self.max_gap_s

    @staticmethod
    def _blend(f0: _LidarFrame, f1: _LidarFrame, a: float, keep: str):
        """(1 - a) f0 + a f1 for common tracks; other tracks copied from the frame they are in."""
        if len(f0.ids) == len(f1.ids) and (f0.ids == f1.ids).all():
            # the usual case, the same people in both frames (ids sorted): no set intersection needed
            return f1.ids, (1.0 - a) * f0.joints + a * f1.joints, np.minimum(f0.conf, f1.conf)
        common, i0, i1 = np.intersect1d(f0.ids, f1.ids, assume_unique=True, return_indices=True)
        J = (1.0 - a) * f0.joints[i0] + a * f1.joints[i1]
        C = np.minimum(f0.conf[i0], f1.conf[i1])
        # extrapolation: only tracks of the newest frame exist now; interpolation: a track in one
        # of the two frames only (it appeared, left, or the LiDAR missed it once) is taken as is
        parts = [(f1, i1)] if keep == "b" else [(f0, i0), (f1, i1)]  # "both": any track of either frame
        extra = []
        for f, idx in parts:
            if len(idx) < len(f.ids):
                only = np.ones(len(f.ids), bool)
                only[idx] = False
                extra.append((f.ids[only], f.joints[only], f.conf[only]))
        if not extra:
            return common, J, C  # the usual case: the same people in both frames
        ids = np.concatenate([common] + [e[0] for e in extra])
        J = np.concatenate([J] + [e[1] for e in extra])
        C = np.concatenate([C] + [e[2] for e in extra])
        order = np.argsort(ids, kind="stable")
        return ids[order], J[order], C[order]


def run_steps(gen):
    """Run a step generator (an objective or a search below) to completion -> its return value."""
    while True:
        try:
            next(gen)
        except StopIteration as stop:
            return stop.value


def _plain(objective):
    """A plain ``f(x) -> float`` as a step generator function (no intermediate steps)."""
    def steps(x):
        return float(objective(x))
        yield  # pragma: no cover -- makes this a generator function
    return steps


def search_offset(objective, lo: float, hi: float, *, coarse_step: float, fine_step: float) -> tuple[float, float]:
    """Minimise a 1-D ``objective(offset_s) -> float`` over [lo, hi] seconds, coarse to fine.

    Evaluates a grid at ``coarse_step``, then a grid at ``fine_step`` within one coarse step of
    the best coarse point. Non-finite objective values count as +inf. Returns (best offset,
    its objective value); (nan, inf) when every value is non-finite.

    >>> search_offset(lambda o: (o - 0.123) ** 2, -0.3, 0.3, coarse_step=0.05, fine_step=0.005)[0]
    0.125
    """
    return run_steps(search_offset_steps(_plain(objective), lo, hi, coarse_step=coarse_step, fine_step=fine_step))


def search_offset_steps(objective_steps, lo: float, hi: float, *, coarse_step: float, fine_step: float):
    """:func:`search_offset` as a generator: ``objective_steps(x)`` is a generator function whose
    return value is the objective; its yields pass through. Returns (best offset, value)."""
    def grid(a, b, step):
        m = max(1, int(round((b - a) / step)))
        return np.linspace(a, b, m + 1)

    best_x, best_f = float("nan"), float("inf")
    for x in grid(lo, hi, coarse_step):
        f = float((yield from objective_steps(float(x))))
        if np.isfinite(f) and f < best_f:
            best_x, best_f = float(x), f
    if not np.isfinite(best_f):
        return best_x, best_f
    a, b = max(lo, best_x - coarse_step), min(hi, best_x + coarse_step)
    for x in grid(a, b, fine_step):
        f = float((yield from objective_steps(float(x))))
        if np.isfinite(f) and f < best_f:
            best_x, best_f = float(x), f
    return round(best_x, 9), best_f


_GOLDEN = 0.5 * (3.0 - math.sqrt(5.0))
_SQRT_EPS = math.sqrt(2.2e-16)


def minimize_bounded_steps(objective_steps, lo: float, hi: float, *, xatol: float = 1e-5, max_evals: int = 500):
    """Bounded 1-D minimisation (Brent: golden sections with parabolic steps) as a generator.

    ``objective_steps(x)`` is a generator function returning the objective at x (its yields pass
    through, so the search can be run a slice at a time); it must return finite values. The steps,
    tolerances and stopping rule are those of ``scipy.optimize.minimize_scalar(method="bounded")``
    (``options={"xatol": xatol}``), so the same objective gives the same evaluations and the same
    answer. Returns (x, objective at x); at most ``max_evals`` evaluations.
    """
    if not (math.isfinite(lo) and math.isfinite(hi)) or lo > hi:
        raise ValueError(f"minimize_bounded_steps: bounds ({lo}, {hi}) must be finite with lo <= hi")
    a, b = float(lo), float(hi)
    fulc = a + _GOLDEN * (b - a)
    nfc = xf = fulc
    rat = e = 0.0
    fx = float((yield from objective_steps(xf)))
    num = 1
    ffulc = fnfc = fx
    xm = 0.5 * (a + b)
    tol1 = _SQRT_EPS * abs(xf) + xatol / 3.0
    tol2 = 2.0 * tol1
    while abs(xf - xm) > tol2 - 0.5 * (b - a):
        golden = True
        if abs(e) > tol1:  # try a parabola through the three best points
            golden = False
            r = (xf - nfc) * (fx - ffulc)
            q = (xf - fulc) * (fx - fnfc)
            p = (xf - fulc) * q - (xf - nfc) * r
            q = 2.0 * (q - r)
            if q > 0.0:
                p = -p
            q = abs(q)
            r = e
            e = rat
            if abs(p) < abs(0.5 * q * r) and p > q * (a - xf) and p < q * (b - xf):
                rat = (p + 0.0) / q
                x = xf + rat
                if (x - a) < tol2 or (b - x) < tol2:
                    si = float(np.sign(xm - xf)) + ((xm - xf) == 0)
                    rat = tol1 * si
            else:
                golden = True
        if golden:
            e = (a - xf) if xf >= xm else (b - xf)
            rat = _GOLDEN * e
        si = float(np.sign(rat)) + (rat == 0)
        x = xf + si * max(abs(rat), tol1)
        fu = float((yield from objective_steps(x)))
        num += 1
        if fu <= fx:
            if x >= xf:
                a = xf
            else:
                b = xf
            fulc, ffulc = nfc, fnfc
            nfc, fnfc = xf, fx
            xf, fx = x, fu
        else:
            if x < xf:
                a = x
            else:
                b = x
            if fu <= fnfc or nfc == xf:
                fulc, ffulc = nfc, fnfc
                nfc, fnfc = x, fu
            elif fu <= ffulc or fulc == xf or fulc == nfc:
                fulc, ffulc = x, fu
        xm = 0.5 * (a + b)
        tol1 = _SQRT_EPS * abs(xf) + xatol / 3.0
        tol2 = 2.0 * tol1
        if num >= max_evals:
            break
    return xf, fx


__all__ = ["FrameInterval", "LidarBuffer", "frames_for_camera_time", "minimize_bounded_steps", "run_steps", "search_offset", "search_offset_steps"]
