"""The searching state (the paper's Alg. 1): evidence over a window of frames until a match is committed.

Per searched frame: a re-lock on the pose held before a recent loss (or on the motion it had) is tried
first; then body-pose similarity averaged over the window gives C_init by Hungarian assignment and
M_init by robust PnP -- if M_init's camera centre varies less than ``search.delta_m2`` over the window
and the pose explains the frame, C_init is accepted; otherwise OptMatch runs on the frame and its
per-pair costs are accumulated into Q per (LiDAR track, 2D track); Hungarian on Q gives the match. The
OptMatch is sliced by counted work (``search.steps_per_frame`` units of one SQPnP solve per call, its steps weighted
by their work, the body pose and M_init counted against the first call; the matcher counts the commit against the
same budget): the frames in between wait for its answer (:attr:`Acquisition.pending`), and an answer
found on an earlier frame says so (:attr:`Acquired.t`) for the matcher to carry the pose to the current frame.
:class:`Acquisition` owns that evidence and the memory of the last loss; the commit itself (refits,
filter start) is the matcher's transition to tracking.
"""

from __future__ import annotations

import math
from collections import deque
from typing import NamedTuple

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..geometry import angle_between_deg
from .config import MatchingConfig
from .costs import MIN_JOINTS, assign, centre_distance
from .optmatch import advance_units, window_similarity
from .tracking import PoseTracker
from .types import FrameContext, HeldPose, MotionState

RELOCK_MOTION_MAX_S = 3.0  # the motion before a loss is carried on for at most this long (s)
REACQUIRE_SINGLE_DEG = 45.0  # within relock_s of a loss, an acquisition from one pair must be this near (deg) ...
REACQUIRE_SINGLE_M = 4.0  # ... and this near (m, camera centre) the pose held before the loss
ACQUIRE_FOCAL_STEPS = 9  # focal lengths tried (log-spread over refit.focal_range) at a first acquisition without K
ACQUIRE_FOCAL_RATIO = 0.8  # one is taken when its best assignment costs less than this x the guess's
# the counted work of a searched frame's start and of a commit in OptMatch's units (one SQPnP proposal solve each,
# optmatch.FIT_STEP_UNITS; ratios of CPU times measured on the benchmark scenes at 3-20 people): the body-pose
# similarity ~10 + 0.15 per (LiDAR, camera) pair, M_init's robust PnP (RANSAC) ~30, the commit (assignment, pose
# filter start, the flip check of a new track) ~44 + 0.07 per pair, each of the carried pose's fits (assignment and
# LM) ~5
SIMILARITY_STEPS_FIXED = 10
SIMILARITY_STEPS_PER_PAIR = 0.15
INIT_POSE_STEPS = 30
COMMIT_STEPS_FIXED = 44
COMMIT_STEPS_PER_PAIR = 0.07
CARRY_FIT_STEPS = 5


def commit_steps(P: int, D: int) -> int:
    """Counted work (SQPnP-solve units) of a commit (searching -> tracking) with P LiDAR people and D camera people."""
    return COMMIT_STEPS_FIXED + math.ceil(COMMIT_STEPS_PER_PAIR * P * D)


def similarity_steps(P: int, D: int) -> int:
    """Counted work (SQPnP-solve units) of the body-pose similarity of P LiDAR people with D camera people."""
    return SIMILARITY_STEPS_FIXED + math.ceil(SIMILARITY_STEPS_PER_PAIR * P * D)


class Acquired(NamedTuple):
    """A search's answer: the pose to commit, whether it is the pose held before a loss (a re-lock), and the time
    (s, camera clock) of the frame it was found on when that is an earlier frame than the one it is committed on
    (a sliced search: the commit carries the pose to the current frame), else None."""

    pose: tuple
    relock: bool = False
    t: float | None = None


class Acquisition:
    """The searching camera's evidence: Q per (LiDAR track, 2D track), the frames searched, M_init's camera
    centres; and the memory of the last loss (the pose held, the motion it had) for a quick re-lock."""

    def __init__(self, config: MatchingConfig, tracker: PoseTracker):
        self.config = config
        self.tracker = tracker
        self.search_Q: dict[tuple[int, int], list] = {}
        self.search_frames = 0
        self.init_centres: deque = deque(maxlen=config.search.window)
        self.lost_pose: HeldPose | None = None  # the pose before the last loss, with its last good time
        self.lost_state: MotionState | None = None  # the motion at the last loss
        self.retries = 0  # acquisitions dropped under a guessed focal length
        self.pending = None  # a sliced OptMatch in progress: (its step generator, the searched frame's context)
        self.spent = 0  # units of counted work (optmatch.FIT_STEP_UNITS) done by the last call of search()

    def clear_evidence(self) -> None:
        self.pending = None
        self.search_Q.clear()
        self.search_frames = 0
        self.init_centres.clear()

    def remember_loss(self, held: HeldPose | None, motion: MotionState | None) -> None:
        self.lost_pose = held
        self.lost_state = motion

    # ------------------------------------------------------------------ the search
    def search(self, ctx: FrameContext, window) -> Acquired | None:
        """One searched frame -> the pose to commit, or None (still searching). ``window``: the matcher's
        window records (this frame's last). :attr:`spent`: the counted work this call did."""
        self.spent = 0
        if self.pending is not None:  # a sliced search of an earlier frame: its next steps, not a new search
            return self._advance(window)
        cfg = self.config
        scfg = cfg.search
        tracker = self.tracker
        ps = tracker.search
        frame, K, rec, X3, w3, lids = ctx.frame, ctx.K, ctx.rec, ctx.X3, ctx.w3, ctx.lids
        x2, w2, size, tids = rec.x2, rec.w2, rec.size, rec.tids
        usable = (w2 > 0).sum(1) >= MIN_JOINTS
        if len(lids) == 0 or not usable.any():
            return None
        lp = self.lost_pose
        if lp is not None:
            if frame.t - lp.t > scfg.relock_s:
                self.lost_pose = None
            elif self.relocks(ctx, lp.pose, usable):
                # the pose before the loss explains this frame at once (the camera did not move): resume
                # without the evidence window of a fresh search
                self.lost_pose = None
                return Acquired(lp.pose, relock=True)
            else:
                pose_x = self._relock_extrapolated(ctx, usable)
                if pose_x is not None:
                    self.lost_pose = None
                    return Acquired(pose_x)
        sim = ps.similarity(X3, w3, x2, w2, K, frame.image_size)
        rec.sim, rec.sim_lids = sim, lids
        # --- C_init, M_init from body pose averaged over the window; the variance check
        avg = window_similarity(list(window)[-scfg.window:], lids, tids)
        bp_cost = np.where(usable[None], 1.0 - avg, 1.0)
        r0, c0, _ = assign(bp_cost, 0.5)
        pose0, _, _ = ps.pose_from_pairs(X3, w3, x2, w2, r0, c0, K)
        self.spent = similarity_steps(len(lids), len(tids)) + INIT_POSE_STEPS
        if pose0 is not None:
            self.init_centres.append(-pose0[0].T @ pose0[1])
        extra = [pose0] if pose0 is not None else []
        if pose0 is not None and len(self.init_centres) >= scfg.min_acquire_frames:
            C = np.array(self.init_centres)[-scfg.min_acquire_frames:]
            v = float(((C - C.mean(0)) ** 2).sum(1).mean())
            if v < scfg.delta_m2 and self._verify(ctx, pose0, r0, c0, usable) \
                    and not (len(r0) == 1 and self.far_from_lost(pose0)):
                # C_init is consistent over the window and its pose explains the frame: accept it
                return Acquired(pose0)
        # --- OptMatch on this frame (sliced: search.steps_per_frame steps per call), accumulated into Q per
        # (LiDAR track, 2D track)
        self.pending = (ps.opt_match_steps(X3, w3, x2, w2, size, K, bp_cost=bp_cost, gate=cfg.search_gate, extra=extra,
                                           per_person=scfg.proposals_per_person), ctx)
        # sliced: the body pose and M_init count against this call's steps, OptMatch takes what is left of them
        spent = self.spent
        if scfg.steps_per_frame > 0 and spent >= scfg.steps_per_frame:
            return None
        return self._advance(window, scfg.steps_per_frame - spent if scfg.steps_per_frame > 0 else 0)

    def _advance(self, window, steps: int | None = None) -> Acquired | None:
        """The pending OptMatch's next ``steps`` steps (default ``search.steps_per_frame``; 0: all); when it is done,
        its evidence (on the frame it searched) and, once enough frames were searched, the match -> the pose to
        commit or None."""
        gen, ctx = self.pending
        done, res, n = advance_units(gen, self.config.search.steps_per_frame if steps is None else steps)
        self.spent += n
        if not done:
            return None
        self.pending = None
        out = self._evidence(ctx, window, res)
        if out is None or ctx.rec is window[-1]:
            return out
        return Acquired(out.pose, out.relock, t=ctx.frame.t)

    def _evidence(self, ctx: FrameContext, window, res) -> Acquired | None:
        """A searched frame's OptMatch answer ``res`` into Q; Hungarian on Q once ``search.min_acquire_frames``
        frames were searched -> the pose to commit (on ``ctx``'s frame) or None."""
        cfg = self.config
        scfg = cfg.search
        tracker = self.tracker
        ps = tracker.search
        K, rec, X3, w3, lids = ctx.K, ctx.rec, ctx.X3, ctx.w3, ctx.lids
        x2, w2, tids = rec.x2, rec.w2, rec.tids
        if res is None:
            return None
        rows, cols, pose, total, costs = res
        self.search_frames += 1
        for r, c, cst in zip(rows, cols, costs):
            key = (int(lids[r]), int(tids[c]))
            q = self.search_Q.setdefault(key, [0.0, 0])
            q[0] += cfg.search_gate - float(cst)
            q[1] += 1
        rec.opt = {int(tids[c]): int(lids[r]) for r, c in zip(rows, cols)}
        if self.search_frames < scfg.min_acquire_frames:
            return None
        # Hungarian on the accumulated Q of the tracks present now
        Q = np.zeros((len(lids), len(tids)))
        H = np.zeros((len(lids), len(tids)))
        for a, lid in enumerate(lids):
            for b, tid in enumerate(tids):
                q = self.search_Q.get((int(lid), int(tid)))
                if q is not None:
                    Q[a, b], H[a, b] = q
        if not Q.any():
            return None
        seen = np.array([self._frames_seen(window, int(t)) for t in tids], float)
        ratio = H / np.maximum(seen[None], 1.0)
        r, c = linear_sum_assignment(-Q)
        keep = (Q[r, c] > 0) & (ratio[r, c] >= scfg.min_hit_ratio) & (H[r, c] >= min(scfg.min_acquire_frames, 3))
        r, c = r[keep], c[keep]
        if len(r) == 0:
            self._trim_search()
            return None
        pose1, _, _ = ps.pose_from_pairs(X3, w3, x2, w2, r, c, K, init=pose)
        if pose1 is None or (len(r) == 1 and self.far_from_lost(pose1)):
            return None
        for a, b in zip(r, c):
            tracker.pairs.pairs[int(tids[b])] = int(lids[a])
        return Acquired(pose1)

    def far_from_lost(self, pose) -> bool:
        """Is ``pose`` implausibly far from the pose held before a recent loss (over
        :data:`REACQUIRE_SINGLE_DEG` or :data:`REACQUIRE_SINGLE_M` away)? One matched person fits almost any
        LiDAR person under some pose -- the mirrored camera, on the far side of the scene, among them -- so a
        re-acquisition from one pair has to be near where the camera was."""
        lp = self.lost_pose
        if lp is None:
            return False
        return angle_between_deg(pose[0], lp.pose[0]) > REACQUIRE_SINGLE_DEG or \
            centre_distance(pose, lp.pose) > REACQUIRE_SINGLE_M

    def _verify(self, ctx: FrameContext, pose, rows, cols, usable) -> bool:
        """Does ``pose`` explain the frame? Under it, the tight-gate assignment must reproduce at least
        80% of the pairs (rows, cols), with a mean cost below half the gate, and match at least half of
        the usable camera people. Guards the variance-check shortcut: a static scene is consistent
        over time under a wrong solution too."""
        r, c, costs, _ = self.tracker.assign(ctx, pose, self.config.gate)
        if len(r) == 0 or 2 * len(r) < int(usable.sum()):
            return False
        got = set(zip(r.tolist(), c.tolist()))
        same = sum((int(a), int(b)) in got for a, b in zip(rows, cols))
        return same >= 0.8 * len(rows) and float(np.mean(costs)) < 0.5 * self.config.gate

    def relocks(self, ctx: FrameContext, pose, usable) -> bool:
        """Does the pose held before a loss explain this frame? Under it, the tight-gate assignment must
        match at least 2 and at least 60% of the usable camera people with a mean cost below 40% of the
        gate (a camera that moved meanwhile fails this and searches from scratch)."""
        r, c, costs, _ = self.tracker.assign(ctx, pose, self.config.gate)
        n = int(usable.sum())
        return len(r) >= 2 and len(r) >= 0.6 * n and float(np.mean(costs)) < 0.4 * self.config.gate

    def _relock_extrapolated(self, ctx: FrameContext, usable):
        """A moving camera lost for a while (people out of view, a blackout): its motion before the loss
        carried on to this frame, refined three times on the people it matches under the loose gate
        ``guards.gate`` -> that pose when it passes :meth:`relocks`, else None."""
        if self.lost_state is None:
            return None
        tracker = self.tracker
        x, t0 = self.lost_state
        dt = ctx.frame.t - t0
        if not (0.0 < dt <= RELOCK_MOTION_MAX_S):
            return None
        if float(np.linalg.norm(x[9:12])) < 0.05 and float(np.linalg.norm(x[6:9])) < 0.005:
            return None  # it was not moving (< 5 cm/s, < 0.3 deg/s): the held pose was tried
        xp = x.copy()
        xp[:6] += dt * x[6:12]
        pose = tracker.carry_fit(ctx, tracker.filter.pose(xp), self.config.guards.gate, fits=3, min_people=2)
        return pose if pose is not None and self.relocks(ctx, pose, usable) else None

    def _frames_seen(self, window, tid: int) -> int:
        """Searched frames (of the last ``search_frames``) in which 2D track ``tid`` was present."""
        searched = [r for r in window if r.opt is not None][-self.search_frames:] if self.search_frames else []
        return sum(bool(np.any(r.tids == tid)) for r in searched)

    def _trim_search(self):
        """Keep Q to the evidence of the last ``search.window`` search frames (decay)."""
        if self.search_frames > self.config.search.window:
            for q in self.search_Q.values():
                q[0] *= 0.8
                q[1] *= 0.8

    # ------------------------------------------------------------------ at the commit
    def acquire_focal(self, ctx: FrameContext, pose):
        """A camera without K at its first acquisition: OptMatch on this frame under focal lengths over
        ``refit.focal_range``; a focal length whose best assignment costs clearly less than the current
        guess's is taken (into the calibration), with its pose -> (K, pose)."""
        gen = self.acquire_focal_steps(ctx, pose)
        while True:
            try:
                next(gen)
            except StopIteration as stop:
                return self.take_focal(ctx, *stop.value)

    def take_focal(self, ctx: FrameContext, f, pose):
        """The answer of :meth:`acquire_focal_steps` (focal px or None, pose) -> (K for ``ctx``'s frame, pose)."""
        calib = self.tracker.calib
        if f is not None:
            calib.f_est = f
        return calib.intrinsics(ctx.frame), pose

    def acquire_focal_steps(self, ctx: FrameContext, pose):
        """:meth:`acquire_focal` as a step generator (OptMatch's steps, :func:`~freecap_core.matching.optmatch.
        opt_match_steps`, on ``ctx``'s frame): returns (the focal length to take (px) or None, its pose)."""
        cfg = self.config
        ps = self.tracker.search
        frame, K, rec, X3, w3 = ctx.frame, ctx.K, ctx.rec, ctx.X3, ctx.w3
        f_cur = float(K[0, 0])
        # every pair proposes (bounding the proposals by body pose, as the search does, picked worse focal lengths for
        # moving cameras: centre errors 2x in tests/core/matching/test_matcher.py)
        base = yield from ps.opt_match_steps(X3, w3, rec.x2, rec.w2, rec.size, K, extra=[pose])
        if base is None:
            return None, pose
        best_total, best_f, best_pose = base.total, f_cur, pose
        f_ref = float(math.hypot(*frame.image_size))
        lo, hi = cfg.refit.focal_range
        for g in np.linspace(math.log(lo), math.log(hi), ACQUIRE_FOCAL_STEPS):
            f = f_ref * math.exp(g)
            if abs(math.log(f / f_cur)) < 0.05:
                continue
            Kf = K.copy()
            Kf[0, 0] = Kf[1, 1] = f
            r = yield from ps.opt_match_steps(X3, w3, rec.x2, rec.w2, rec.size, Kf)
            if r is not None and r.total < best_total:
                best_total, best_f, best_pose = r.total, f, r.pose
        if best_f != f_cur and best_total < ACQUIRE_FOCAL_RATIO * base.total:
            return best_f, best_pose
        return None, pose

    def retry_under_guessed_focal(self, ctx: FrameContext, pose) -> bool:
        """Under a guessed focal length, is ``pose`` likely a wrong pairing (it explains, tight gate, fewer than
        half of the usable people in view) with retries left? Then the evidence is dropped (search again)."""
        if self.config.search.acquire_retries <= self.retries:
            return False
        n_usable = int(((ctx.rec.w2 > 0).sum(1) >= MIN_JOINTS).sum())
        if 2 * len(self.tracker.assign(ctx, pose, self.config.gate).rows) >= n_usable:
            return False
        self.retries += 1
        self.tracker.pairs.pairs.clear()
        self.clear_evidence()
        return True
