"""Ghosts: a LiDAR track lost a moment ago keeps the 2D track it was committed to.

In a crowd the LiDAR loses people behind others for a few sweeps to seconds while a camera still sees them. Their
detection then lies on the ray of a LiDAR person the camera does not see (hidden behind them), and the assignment,
which has only its fixed gate for "someone the LiDAR does not report", gives it to that person. On wide train seeds
0, 3, 12, 17, 18 (docs/experiments/match-ghost-2026-12-22.md) 26 of 120 false matches were such: the 2D track had been
rightly matched to LiDAR track X, the LiDAR stopped reporting X 0.2-0.5 s before, and the 2D track -- still X's person
-- went to a neighbour.

A ghost is such a committed pair whose LiDAR track is absent from the frame's LiDAR people and was reported less than
``tracking.ghost_s`` ago. It is an extra row of the tracked assignment, finite on its committed 2D track's detection
only, at the cost that pair had on its last matched frame times the committed pair's hysteresis: the cost the pair would
have if the LiDAR still reported X (a right pair's cost is steady from frame to frame), in the assignment's units. A
live LiDAR person takes the detection only by fitting it better than X did. The ghost needs no position: the 2D track's
identity is what carries it, and :mod:`~freecap_core.matching.continuity` ends that identity the frame the track jumps
onto another body (the ghost then has no detection). What it cannot see -- the LiDAR reporting X again under a new id
-- is bounded by ``ghost_s``. A detection the ghost takes is matched to nobody (counted ``ghosted``).

Held or moved joints as the ghost's cost were measured too (the lost track's last joints, or moved at its velocity, with
a tolerance growing at 0.5 m/s): the same false matches on the five seeds, but on the test scene of a LiDAR person
behind the lost one they cost more than the neighbour within 0.1-0.3 s (a walker leaves its held joints at ~1 m/s;
the LiDAR buffer holds a track missing from the newest sweep at its previous position, so the last joints are already
stale), and the neighbour took the detection as without ghosts.

Bounded: one entry per LiDAR track seen within ``ghost_s`` (at most :data:`MAX_GHOSTS`, the least recently seen go).
"""

from __future__ import annotations

import numpy as np

MAX_GHOSTS = 256  # LiDAR tracks kept at most


class LostTracks:
    """When each LiDAR track seen within ``max_age_s`` was last among a frame's LiDAR people (module docstring)."""

    def __init__(self, max_age_s: float):
        self.max_age_s = float(max_age_s)
        self._last: dict[int, float] = {}  # LiDAR id -> the last frame time (s, camera clock) it was among the people
        self._seen_ctx = None

    def clear(self) -> None:
        self._last.clear()
        self._seen_ctx = None

    def seen(self, ctx) -> None:
        """Record the LiDAR people of frame context ``ctx`` (once per context) as seen at its time."""
        if ctx is self._seen_ctx:
            return
        self._seen_ctx = ctx
        t = float(ctx.t)
        last = self._last
        for lid in ctx.lids.tolist():
            last.pop(lid, None)  # re-inserted: the dict's order is the order last seen
            last[lid] = t
        while last:
            k = next(iter(last))
            if t - last[k] <= self.max_age_s and len(last) <= MAX_GHOSTS:
                break
            del last[k]

    def candidates(self, ctx, pairs: dict[int, int]):
        """The ghosts of ``ctx``'s frame: each detection whose 2D track is committed (``pairs``: 2D track id -> LiDAR
        id) to a track absent from the frame's LiDAR people and seen within ``max_age_s`` -> (LiDAR ids (G,), the
        detections' columns (G,), the time since each was seen (G,) s), or None when there is none."""
        if not pairs or not self._last:
            return None
        here = set(ctx.lids.tolist())
        t = float(ctx.t)
        ids, cols, ages = [], [], []
        for d, tid in enumerate(ctx.rec.tids.tolist()):
            lid = pairs.get(tid)
            if lid is None or lid in here:
                continue
            t0 = self._last.get(lid)
            if t0 is None or t - t0 > self.max_age_s:
                continue
            ids.append(lid)
            cols.append(d)
            ages.append(t - t0)
        if not ids:
            return None
        return np.array(ids, np.int64), np.array(cols, np.int64), np.array(ages)
