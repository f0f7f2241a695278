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
from ..frames import MAX_TRACK_ID

JUMP_NOISE = 0.15  # sizes: a continuous detection's held displacement between frames at most (noise + a frame's motion)
JUMP_SPEED = 1.0  # sizes per s: how far a person may move in the image per second beyond that (walking: ~0.9)
MIN_COMMON = 4  # joints seen on both frames for the test (fewer: no verdict, the track continues)
MIN_SHIFT_TRACKS = 3  # continuing tracks a frame needs for its common image motion (fewer: none subtracted)
MAX_AGE_S = 2.0  # a tracker id unseen this long is forgotten (the tracker drops its own after 1 s)
MAX_TRACKS = 512  # at most this many tracker ids are kept (the least recently seen go first)
SPLIT_ID_BASE = MAX_TRACK_ID  # ids given to split-off tracks count up from here (never a tracker's: producers' are below)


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


def _masked_median(a: np.ndarray, valid: np.ndarray) -> np.ndarray:
    """Per row of ``a`` (N, J) the median of its ``valid`` (N, J) entries (np.median's: the mean of the two middle
    ones), each row with at least one; a sort, not np.nanmedian's per-row masked arrays."""
    srt = np.sort(np.where(valid, a, np.inf), axis=1)
    n = valid.sum(1)
    r = np.arange(len(a))
    return 0.5 * (srt[r, (n - 1) // 2] + srt[r, n // 2])


class TrackContinuity:
    """The continuity-checked 2D track ids of one camera (module docstring): ``check`` maps each frame's tracker ids
    to the matcher's, splitting a track whose detection jumped. ``splits``: how many detections started a new track."""

    def __init__(self):
        # tracker id -> (time s, matcher id, its frame's PCM keypoints (D, J, 2) px and weights (D, J), its row there)
        self._last: dict[int, tuple[float, int, np.ndarray, np.ndarray, int]] = {}
        self._next = SPLIT_ID_BASE
        self.splits = 0
        self.retired: list[int] = []  # the matcher ids the last check ended (each jumped detection's old id)

    def reset(self) -> None:
        self.__init__()

    def check(self, t: float, tids: np.ndarray, x2: np.ndarray, w2: np.ndarray, size: np.ndarray) -> np.ndarray:
        """One frame's tracker ids ``tids`` (D,) (-1: unusable) with their PCM keypoints ``x2`` (D, J, 2) px, weights
        ``w2`` (D, J) and sizes ``size`` (D,) px at time ``t`` s -> the matcher's ids (D,): the tracker's id while
        its track is continuous, a split-off id (kept from then on) from the frame its detection jumped; the ids
        that stopped naming their body are in ``retired`` until the next check (the matcher drops their committed
        pairs: a tracker id forgotten and seen again later would otherwise come back with the left body's pair).
        Vectorised over the frame's detections (a few numpy calls a frame)."""
        last = self._last
        out = np.asarray(tids, np.int64).copy()
        ids = out.tolist()
        cont = [d for d, tid in enumerate(ids) if tid >= 0 and tid in last]
        jumped = np.zeros(len(ids), bool)
        if cont:
            prev = [last[ids[d]] for d in cont]
            x0 = np.stack([p[2][p[4]] for p in prev])                  # (C, J, 2) px
            w0 = np.stack([p[3][p[4]] for p in prev]) > 0               # (C, J)
            dt = np.maximum(t - np.array([p[0] for p in prev]), 0.0)    # (C,) s
            xn, wn = x2[cont], w2[cont] > 0
            both = wn & w0
            enough = both.sum(1) >= MIN_COMMON
            # the frame's common image motion: the median over the continuing tracks of their median joint displacement
            shift = np.zeros(2)
            if enough.sum() >= MIN_SHIFT_TRACKS:
                dv = (xn - x0)[enough]                                  # (C', J, 2)
                be = both[enough]
                per = np.stack([_masked_median(dv[..., k], be) for k in (0, 1)], -1)   # (C', 2)
                shift = np.median(per, axis=0)
            xs = xn - shift
            best = np.full(len(cont), np.inf)
            for idx in (slice(None), PCM_MIRROR):                       # as detected, and left <-> right mirrored
                b = wn[:, idx] & w0
                e = np.linalg.norm(xs[:, idx] - x0, axis=-1)
                ok = b.sum(1) >= MIN_COMMON
                if ok.any():
                    med = np.full(len(cont), np.inf)
                    med[ok] = _masked_median(e[ok], b[ok]) / np.maximum(size[cont][ok], 1e-9)
                    best = np.minimum(best, med)
            # too few common joints either way (inf): no verdict, the track continues
            jumped[cont] = np.isfinite(best) & (best > JUMP_NOISE + JUMP_SPEED * dt)
        xf, wf = np.array(x2, float), np.array(w2, float)  # this frame's, kept for the next (one copy a frame)
        self.retired = []
        for d, tid in enumerate(ids):
            if tid < 0:
                continue
            prev = last.pop(tid, None)  # re-inserted below: the dict's order is the order last seen
            mid = tid if prev is None else prev[1]
            if jumped[d]:
                self.retired.append(mid)  # it named the body the track left: its evidence is about that body
                mid = self._next
                self._next += 1
                self.splits += 1
            last[tid] = (float(t), mid, xf, wf, d)
            out[d] = mid
        if last:
            old = [k for k, v in last.items() if t - v[0] > MAX_AGE_S]
            for k in old:
                del last[k]
            while len(last) > MAX_TRACKS:
                del last[next(iter(last))]
        return out
