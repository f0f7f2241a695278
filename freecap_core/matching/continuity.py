"""2D track continuity: a 2D track whose detection jumps onto another body is split into a new track.

The 2D tracker (:class:`~freecap_core.tracking2d.Tracker2D`, or the producer's own) associates a frame's detections
with its tracks within a loose gate (half a person's size). When a person walks behind another in the image, their
track's prediction lies on the nearer person's detection and the track carries on there: the track id now names
another body. Every piece of the matcher's evidence is keyed by the 2D track id -- the committed pair (hysteresis,
``keep_gate``), its hits, its image-scale evidence -- so the new body inherits the old body's LiDAR partner. On wide
train seeds 0, 3, 12, 17, 18 (docs/experiments/match-ghost-2026-12-22.md) 56 of 120 false matches were such carried
pairs: the 2D track had been rightly matched to LiDAR person p, moved onto another person q (the LiDAR reports q on
19 of them, not on 37) and stayed matched to p.

The test is what the 2D tracker does not do: the detection's keypoints against the same track's keypoints on its
previous frame, held (no velocity: a velocity from two noisy frames doubles their noise), less the frame's common
image motion (a hand-held camera that shakes moves every body alike: the median over the continuing tracks of their
median joint displacement), as the median over the joints seen in both of |x_now - x_prev| / size_now, mirror-invariant (the detector's left-right swap exchanges limbs, not
bodies: the smaller of the distance as detected and mirrored). A continuous person moves by the noise of its
keypoints plus its motion, :data:`JUMP_NOISE` + :data:`JUMP_SPEED` x dt (sizes, dt s since the track's last frame);
on those seeds the held displacement of continuous tracks has its 99th percentile at 0.21 (median 0.057), that of a
track that changed person its median at 0.29. A detection beyond it gets a fresh track id (from :data:`SPLIT_ID_BASE`
up, never a tracker's), which it keeps while the tracker's track continues smoothly from there.

The table is bounded: one entry per tracker id seen within :data:`MAX_AGE_S` (and at most :data:`MAX_TRACKS`).
"""

from __future__ import annotations

import numpy as np

from ..bodypose import PCM_MIRROR

JUMP_NOISE = 0.15  # sizes: a continuous detection's held displacement between frames at most (noise + a frame's motion)
JUMP_SPEED = 1.0  # sizes per s: how far a person may move in the image per second beyond that (walking: ~0.9)
MIN_COMMON = 4  # joints seen on both frames for the test (fewer: no verdict, the track continues)
MIN_SHIFT_TRACKS = 3  # continuing tracks a frame needs for its common image motion (fewer: none subtracted)
MAX_AGE_S = 2.0  # a tracker id unseen this long is forgotten (the tracker drops its own after 1 s)
MAX_TRACKS = 512  # at most this many tracker ids are kept (the least recently seen go first)
SPLIT_ID_BASE = 1 << 40  # ids given to split-off tracks count up from here (never a tracker's or a producer's id)


def held_displacement(x_now: np.ndarray, w_now: np.ndarray, x_prev: np.ndarray, w_prev: np.ndarray,
                      size: float) -> float:
    """Median over the joints seen in both of |x_now - x_prev| / ``size`` (sizes), the smaller of the detection as it
    is and mirrored (left <-> right joints exchanged); NaN with fewer than :data:`MIN_COMMON` common joints.
    ``x_*`` (J, 2) px PCM keypoints, ``w_*`` (J,) weights (> 0: seen), ``size`` px."""
    best = np.nan
    for idx in (None, PCM_MIRROR):
        xn, wn = (x_now, w_now) if idx is None else (x_now[idx], w_now[idx])
        both = (wn > 0) & (w_prev > 0)
        if both.sum() < MIN_COMMON:
            continue
        d = xn[both] - x_prev[both]
        e = float(np.median(np.sqrt((d * d).sum(-1)))) / max(float(size), 1e-9)
        if not e >= best:  # NaN-safe minimum
            best = e
    return best


class TrackContinuity:
    """The continuity-checked 2D track ids of one camera (module docstring): ``check`` maps each frame's tracker ids
    to the matcher's, splitting a track whose detection jumped. ``splits``: how many detections started a new track."""

    def __init__(self):
        # tracker id -> (time s, matcher id, PCM keypoints (J, 2) px, weights (J,))
        self._last: dict[int, tuple[float, int, np.ndarray, np.ndarray]] = {}
        self._next = SPLIT_ID_BASE
        self.splits = 0

    def reset(self) -> None:
        self.__init__()

    def _common_shift(self, tids: np.ndarray, x2: np.ndarray, w2: np.ndarray) -> np.ndarray:
        """The frame's common image motion (2,) px since each track's previous frame: the component-wise median over
        the continuing tracks (at least :data:`MIN_SHIFT_TRACKS`) of each one's median joint displacement -- a turning
        or shaking camera moves every body alike; zero with fewer tracks."""
        v = []
        for d, tid in enumerate(tids.tolist()):
            prev = self._last.get(tid) if tid >= 0 else None
            if prev is None:
                continue
            both = (w2[d] > 0) & (prev[3] > 0)
            if both.sum() >= MIN_COMMON:
                v.append(np.median(x2[d][both] - prev[2][both], axis=0))
        if len(v) < MIN_SHIFT_TRACKS:
            return np.zeros(2)
        return np.median(np.array(v), axis=0)

    def check(self, t: float, tids: np.ndarray, x2: np.ndarray, w2: np.ndarray, size: np.ndarray) -> np.ndarray:
        """One frame's tracker ids ``tids`` (D,) (-1: unusable) with their PCM keypoints ``x2`` (D, J, 2) px, weights
        ``w2`` (D, J) and sizes ``size`` (D,) px at time ``t`` s -> the matcher's ids (D,): the tracker's id while
        its track is continuous, a split-off id (kept from then on) from the frame its detection jumped."""
        last = self._last
        out = np.asarray(tids, np.int64).copy()
        shift = self._common_shift(out, x2, w2)
        for d, tid in enumerate(out.tolist()):
            if tid < 0:
                continue
            prev = last.get(tid)
            mid = tid
            if prev is not None:
                t0, mid, x0, w0 = prev
                dt = max(t - t0, 0.0)
                jump = held_displacement(x2[d] - shift, w2[d], x0, w0, size[d])
                if jump > JUMP_NOISE + JUMP_SPEED * dt:  # NaN (too few common joints): no verdict
                    mid = self._next
                    self._next += 1
                    self.splits += 1
                last.pop(tid)  # re-inserted below: the dict's order is the order last seen
            last[tid] = (float(t), mid, x2[d].copy(), w2[d].copy())
            out[d] = mid
        if last:
            old = [k for k, v in last.items() if t - v[0] > MAX_AGE_S]
            for k in old:
                del last[k]
            while len(last) > MAX_TRACKS:
                del last[next(iter(last))]
        return out
