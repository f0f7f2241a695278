"""The tracking state: committed pairs, the pose filter and static pool, the per-frame assign-and-refine.

:class:`PairBook` holds which 2D track is which LiDAR track and the evidence behind each pair;
:class:`PoseTracker` owns the pose filter (:class:`~freecap_core.matching.PoseFilter`) and the static
pool (:class:`~freecap_core.matching.StaticPool`) and, per tracked frame, projects every LiDAR person
under the predicted pose, assigns them (gated Hungarian, hysteresis on committed pairs), refines the
pose by LM on the inlier joints of every matched person and updates filter and pool
(:meth:`PoseTracker.refine`); when the fit degrades for a few frames it runs a full proposal search
(:meth:`PoseTracker.degraded_search`).
"""

from __future__ import annotations

from collections import deque

import numpy as np

from ..bodypose import NUM_PCM, PCM_MIRROR
from ..geometry import (
    opencv_matrix_to_rvec,
    opencv_rvec_to_matrix,
    project_pinhole,
    project_pinhole_uv,
)
from ..pnp import MIN_POINTS, pose_jacobian, refine_gn, refine_lm
from .camera_pose_filter import PoseFilter
from .clock_offset_focal import Calibration
from .config import MatchingConfig
from .costs import (
    MAX_LM_POINTS,
    MIN_JOINTS,
    assign,
    fast_median,
    joint_distances,
    pair_weights,
    same_branch,
    subsample,
)
from .ghosts import LostTracks
from .image_scale import ScaleCheck, systematic_variance
from .optmatch import ProposalSearch, advance_units
from .static_camera import StaticPool
from .types import FrameContext, MotionState, Refined, TrackedAssignment
from .visibility import hidden_fraction, hidden_joints

TRACK_MIN_JOINTS = 4  # joints a tracked person needs to be assigned (the pose pools everyone's joints)
TRACK_LM_ITERATIONS = 2  # Gauss-Newton iterations from the filter's prediction: ~2 um of camera centre
TWO_PASS_FIT = 0.5  # a tracked frame whose every detection is matched below this x gate skips the loose pass
MOTION_WINDOW_S = 1.5  # the motion carried through a loss is fitted over this many seconds of tracked frames
MAX_HITS = 30.0  # evidence (frames) of a pair saturates here
JERK_SUPPORT = 2.5  # a frame whose median error under the prediction is this x that under its fit has jerked
JERK_MIN_PEOPLE = 2  # people whose own pairs must each show a jerk before one frame restarts the filter
JERK_MIN_JOINTS = 3  # inlier pairs a person needs to count in that test
SWAP_RATIO = 0.5  # a detection is mirrored (left <-> right) when its mirror fits a LiDAR person at under this x the cost
HIDDEN_REUSE_DEG = 0.5  # a frame's hidden joints are reused for a later pose of the frame within this many degrees ...
HIDDEN_REUSE_M = 0.1  # ... and metres of camera centre (at 10 m and f = 1000 px: ~9 px, 1 % of depth)
_HIDDEN_REUSE_COS = float(np.cos(np.deg2rad(HIDDEN_REUSE_DEG)))


_JTJ_FLOOR = 1e-9 * np.eye(6)  # added to the frame's J^T J before its inverse (a degenerate fit stays invertible)


def _point_errors(p: np.ndarray, x: np.ndarray) -> np.ndarray:
    """|p - x| (N,) of points p, x (N, 2) px: ``np.linalg.norm(p - x, axis=-1)``'s operations (sqrt of the summed
    squares) without its per-call overhead."""
    d = p - x
    d *= d
    return np.sqrt(d.sum(-1))


class SearchJob:
    """A tracked camera's sliced proposal search in progress (the few-people guard's, a degraded frame's): ``steps``,
    its step generator of counted OptMatch work (:meth:`ProposalSearch.opt_match_steps`); ``ctx``, the context of
    the frame it searches; ``tracked_frames``, the tracker's tracked-frame count when it started (a tracking
    restarted since makes it stale); ``done`` and ``answer`` (its Proposal on ``ctx``'s frame, or None) once it
    ended."""

    __slots__ = ("steps", "ctx", "tracked_frames", "done", "answer")

    def __init__(self, steps, ctx: FrameContext, tracked_frames: int):
        self.steps, self.ctx, self.tracked_frames = steps, ctx, tracked_frames
        self.done, self.answer = False, None

    def stale(self, tracker: PoseTracker) -> bool:
        """Has the tracking it was searched for been restarted since (a new acquisition, a taken flip)?"""
        return tracker.tracked_frames < self.tracked_frames

    def advance(self, units: int) -> int:
        """Its next steps while less than ``units`` of work are done (0: to its end; :func:`~.optmatch.advance_units`)
        -> the units done; sets ``done`` and ``answer``."""
        self.done, self.answer, n = advance_units(self.steps, units)
        return n

    def pose_on(self, tracker: PoseTracker, ctx: FrameContext, *, gate: float, fits: int):
        """The answer's pose on ``ctx``'s frame: fitted robustly on all its pairs on the searched frame
        (:meth:`ProposalSearch.pose_from_pairs`, from the answer's pose), then, when ``ctx`` is a later frame,
        carried there (:meth:`PoseTracker.carry_fit` under ``gate``, ``fits`` LM fits) -> (R, t), or None (no
        answer, or a fit failed)."""
        om, ctx0 = self.answer, self.ctx
        if om is None or not len(om.rows):
            return None
        rec0 = ctx0.rec
        pose, _, _ = tracker.search.pose_from_pairs(ctx0.X3, ctx0.w3, rec0.x2, rec0.w2, om.rows, om.cols, ctx0.K,
                                                    init=om.pose)
        if pose is not None and ctx0.rec is not ctx.rec:  # searched on an earlier frame (sliced): carried here
            pose = tracker.carry_fit(ctx, pose, gate, fits=fits)
        return pose


def jerk_shown_by_people(person: np.ndarray, e_pred: np.ndarray, e_fit: np.ndarray) -> bool:
    """Whether a frame's inlier pairs show a camera jerk person by person: ``person`` (N,) the matched person of each
    pair, ``e_pred`` / ``e_fit`` (N,) its re-projection error (px) under the filter's prediction and under the frame's
    fit. True when at least :data:`JERK_MIN_PEOPLE` people have :data:`JERK_MIN_JOINTS` pairs or more and every
    one of them has its median error under the prediction above :data:`JERK_SUPPORT` x that under the fit (>= 1 px):
    a camera that moved moves every person's joints; a single wrong detection moves only its own."""
    ids, counts = np.unique(person, return_counts=True)
    shown = 0
    for p in ids[counts >= JERK_MIN_JOINTS].tolist():
        sel = person == p
        if fast_median(e_pred[sel]) <= JERK_SUPPORT * max(fast_median(e_fit[sel]), 1.0):
            return False
        shown += 1
    return shown >= JERK_MIN_PEOPLE


def match_margins(cost: np.ndarray, rows: np.ndarray, cols: np.ndarray) -> np.ndarray:
    """Each match's margin (M,) in a (P, D) cost: the cheaper of the detection's next-best LiDAR person and the
    LiDAR person's next-best detection, minus the match's own cost (1 - cost when there is no other choice:
    costs are at most 1). Small or negative: the second-best assignment explains the pair about as well."""
    if len(rows) == 0:
        return np.zeros(0)
    own = cost[rows, cols]
    col = cost[:, cols].copy()
    col[rows, np.arange(len(rows))] = np.inf
    row = cost[rows].copy()
    row[np.arange(len(rows)), cols] = np.inf
    alt = np.minimum(col.min(0) if len(cost) > 1 else np.inf, row.min(1) if cost.shape[1] > 1 else np.inf)
    return np.where(np.isfinite(alt), alt, 1.0) - own


#: PairBook's tables (keyed by outside ids: the producer's 2D track ids) are cut to their newest
#: ``PAIRS_KEEP`` entries when they pass ``PAIRS_MAX`` (a camera tracks a few dozen people at once).
PAIRS_MAX = 4096
PAIRS_KEEP = 1024


class PairBook:
    """Committed pairs ``pairs`` (2D track id -> LiDAR track id) and the evidence ``hits`` (frames, capped)
    of every (LiDAR track id, 2D track id) seen matched. Bounded: ``pairs`` and ``cost`` keep the
    ``PAIRS_KEEP`` 2D tracks matched last once they pass ``PAIRS_MAX``, ``hits`` its strongest."""

    def __init__(self):
        self.pairs: dict[int, int] = {}  # in the order last matched (oldest first)
        self.hits: dict[tuple[int, int], float] = {}
        self.cost: dict[int, float] = {}  # 2D track id -> the cost of its committed pair on its last matched frame

    def count(self, lids, tids, costs=None) -> None:
        """One tracked frame's matches (LiDAR ids, 2D track ids, and their costs): one more frame of evidence, and
        committed."""
        hits, pairs = self.hits, self.pairs
        for lid, tid in zip(lids, tids):
            hits[(lid, tid)] = min(hits.get((lid, tid), 0.0) + 1.0, MAX_HITS)
            pairs.pop(tid, None)  # re-inserted: the dict's order is the order last matched
            pairs[tid] = lid
        if costs is not None:
            for tid, c in zip(tids, costs):
                self.cost.pop(tid, None)
                self.cost[tid] = float(c)
        if len(hits) > PAIRS_MAX:
            self.hits = dict(sorted(hits.items(), key=lambda kv: -kv[1])[:PAIRS_KEEP])
        if len(pairs) > PAIRS_MAX:
            self.pairs = dict(list(pairs.items())[-PAIRS_KEEP:])
        if len(self.cost) > PAIRS_MAX:
            self.cost = dict(list(self.cost.items())[-PAIRS_KEEP:])

    def retire(self, tids) -> None:
        """2D track ids that no longer name the body they were matched as (a track split off: continuity.py):
        their committed pairs, costs and evidence go."""
        gone = set(int(t) for t in tids)
        if not gone:
            return
        for tid in gone:
            self.pairs.pop(tid, None)
            self.cost.pop(tid, None)
        self.hits = {k: v for k, v in self.hits.items() if k[1] not in gone}


class PoseTracker:
    """The tracked camera's pose: filter, static pool and the frame's assignment and refinement.

    ``calib``: the matcher's clock offset / focal length (a camera without K pushes focal information to
    the pool, and takes the pooled focal length); ``pairs``: the committed pairs; ``search``: the proposal
    search of a degraded frame.
    """

    def __init__(self, config: MatchingConfig, calib: Calibration, pairs: PairBook, search: ProposalSearch):
        self.config = config
        self.calib = calib
        self.pairs = pairs
        self.search = search
        self.filter = PoseFilter(config.filter)
        self.pool = StaticPool(config.static_pool, inflation=config.filter.meas_inflation)
        self.pool_pose = None  # the last pooled pose while the camera counts as static
        self.prev_matched = 0
        self.prediction = None  # the filter's prediction for the first refinement of a frame
        self._pw_cache = None
        # (pose, record, w3, x2, joint distances (P, D, J), projected LiDAR joints (u, v) (P, J) px) of the last mirror
        # check
        self._dist_cache = None
        self.last_gate_cost = np.ones((0, 0))  # gate-test costs (P, D) of the last assign()
        self.state_hist: deque = deque(maxlen=64)  # (t, filter state (6,)) of the last tracked frames
        self.bad_frames = 0
        self.tracked_frames = 0
        self.last_good_t: float | None = None
        self.counts = {"mirrored": 0, "ghosted": 0}  # detections mirrored (left <-> right) before assignment
        self.scale = ScaleCheck()  # the image-scale evidence of every pair (image_scale.py)
        self._scale_sys = None  # (frame context, systematic variance (P,)) of the scale evidence
        self._hidden_cache = None  # (frame context, its X3, R, t, hidden joints (P, J)) of the last occlusion test
        self.lost = LostTracks(config.tracking.ghost_s)  # when each LiDAR track was last seen (ghosts.py)
        self.ghost_cols = np.zeros(0, np.int64)  # detections a ghost took in the last tracked assignment

    @property
    def is_static(self) -> bool:
        return self.pool.static

    def lose(self) -> None:
        """Tracking given up: the filter and its history go; a static camera's pool is kept for a re-lock on
        the pose it held."""
        self.state_hist.clear()
        self.filter.reset()
        if not self.pool.static:
            self.pool.clear()
        self.bad_frames = 0
        self.last_good_t = None
        self.scale.clear()
        self.lost.clear()  # the pairs its ghosts came from go too (the matcher's _lose)

    def start(self) -> None:
        """A new acquisition: the filter restarts and the tracked-frame count with it (and the scale evidence)."""
        self.filter.reset()
        self.tracked_frames = 0
        self.scale.clear()

    # ------------------------------------------------------------------ assignment
    def assign(self, ctx: FrameContext, pose, gate: float, hysteresis: bool = False) -> TrackedAssignment:
        """Project every LiDAR person under ``pose`` and assign (gated Hungarian; with ``hysteresis``, committed
        pairs are cheaper to keep) -> rows, cols, costs (M,), normalised joint distances (M, J)."""
        R, t = pose
        rec, X3, w3, lids = ctx.rec, ctx.X3, ctx.w3, ctx.lids
        K = ctx.K
        if len(X3) == 0 or len(rec.x2) == 0:
            e = np.zeros(0, np.int64)
            return TrackedAssignment(e, e, np.zeros(0), np.zeros((0, NUM_PCM)))
        W, sw, okp = self.frame_pair_weights(w3, rec)
        dc = self._dist_cache
        if dc is not None and dc[0] is pose and dc[1] is rec and dc[2] is w3 and dc[3] is rec.x2:
            dist, uv = dc[4], dc[5]  # this pose's joint distances on this frame, from the mirror check just before
        else:
            u, v = project_pinhole_uv(X3, np.asarray(R, float)[None], np.asarray(t, float)[None], K)
            uv = (u[0], v[0])                                                    # (P, J) px each
            dist = joint_distances(uv[0], uv[1], rec.x2, rec.size)               # (P, D, J)
        cost = np.where(okp, (dist * W).sum(-1) / sw, 1.0)
        tcfg = self.config.tracking
        if tcfg.occlusion_cost > 0:
            # a LiDAR person hidden from the camera behind nearer LiDAR people is unlikely to be detected: its pairs
            # need more evidence, the more of it is hidden (visibility.py)
            hid = self.hidden(ctx, R, t, uv)
            if hid.any():
                frac = hidden_fraction(hid, w3, uv, ctx.frame.image_size)
                cost = np.where(okp, np.minimum(cost + tcfg.occlusion_cost * frac[:, None], 1.0), cost)
        if tcfg.scale_evidence:  # a pair whose image scale says "another person" is not matched, nor kept (keep_gate)
            cost = self.scale.veto(lids, rec.tids, X3, w3, rec.x2, rec.w2, rec.size, pose, K, cost,
                                   gate * max(1.0, tcfg.keep_gate), self.scale_sys(ctx, pose), key=(ctx, rec.x2),
                                   t=ctx.t, uv=uv)
        c = cost
        pairs = self.pairs.pairs
        if hysteresis and pairs and len(lids):
            # hysteresis: a committed (LiDAR track, 2D track) pair is cheaper to keep in the assignment
            want = np.array([pairs.get(tid, -1) for tid in rec.tids.tolist()], np.int64)
            committed = lids[:, None] == want[None, :]
            c = np.where(committed, cost * self.config.tracking.hysteresis, cost)
        if hysteresis:
            self.ghost_cols = np.zeros(0, np.int64)
        g = None
        if hysteresis and tcfg.ghost_s > 0:
            self.lost.seen(ctx)
            g = self.lost.candidates(ctx, pairs)
        if g is not None:
            # a lost LiDAR track's ghost keeps its committed 2D track's detection (ghosts.py): one more row, finite on
            # that detection only, at the cost the pair had on its last matched frame with the committed pair's
            # hysteresis
            gid, gcol, _ = g
            last = self.pairs.cost
            gcost = np.array([last.get(tid, gate) for tid in rec.tids[gcol].tolist()]) * tcfg.hysteresis
            rows_g = np.ones((len(gid), c.shape[1]))
            rows_g[np.arange(len(gid)), gcol] = gcost
            rows, cols, _ = assign(np.concatenate([c, rows_g]), gate)
            ghost = rows >= len(lids)
            self.ghost_cols = cols[ghost]
            rows, cols = rows[~ghost], cols[~ghost]
        else:
            rows, cols, _ = assign(c, gate)
        keep = cost[rows, cols] < gate
        rows, cols = rows[keep], cols[keep]
        self.last_gate_cost = cost
        return TrackedAssignment(rows, cols, cost[rows, cols], dist[rows, cols])

    def hidden(self, ctx: FrameContext, R, t, uv=None) -> np.ndarray:
        """The LiDAR joints (P, J) bool of ``ctx`` hidden from the camera behind another LiDAR person under the pose
        (R, t) (:func:`~freecap_core.matching.visibility.hidden_joints`). Once per frame context and pose: a later pose
        of the same frame within :data:`HIDDEN_REUSE_DEG` / :data:`HIDDEN_REUSE_M` of the one it was computed under
        (a frame's refinements move projections by a few px) reuses it."""
        R = np.asarray(R, float)
        t = np.asarray(t, float)
        hc = self._hidden_cache
        if hc is not None and hc[0] is ctx and hc[1] is ctx.X3:
            R0, t0 = hc[2], hc[3]
            dR = float(np.clip((np.trace(R0.T @ R) - 1.0) / 2.0, -1.0, 1.0))
            if dR >= _HIDDEN_REUSE_COS and float(np.sum((R0.T @ t0 - R.T @ t) ** 2)) <= HIDDEN_REUSE_M ** 2:
                return hc[4]
        hid = hidden_joints(ctx.X3, ctx.w3, R, t, ctx.K, uv=uv)
        self._hidden_cache = (ctx, ctx.X3, R, t, hid)
        return hid

    def carry_fit(self, ctx: FrameContext, pose, gate: float, *, fits: int = 1, min_people: int = 1):
        """``pose`` refitted ``fits`` times on the people it matches in ``ctx``: each time every LiDAR person is
        assigned under ``gate`` (no hysteresis) and the pose fitted by LM on all the matched pairs' joints
        (:meth:`ProposalSearch.fit_pairs`) -> (R, t), or None when fewer than ``min_people`` match or a fit fails. It
        carries a pose found on another frame (a sliced search's answer, a held pose, a pose moved by a motion
        model) to this one."""
        rec = ctx.rec
        for _ in range(fits):
            a = self.assign(ctx, pose, gate)
            if len(a.rows) < max(1, min_people):
                return None
            pose = self.search.fit_pairs(ctx.X3, ctx.w3, rec.x2, rec.w2, rec.size, a.rows, a.cols, ctx.K, pose)
            if pose is None:
                return None
        return pose

    def scale_sys(self, ctx: FrameContext, pose) -> np.ndarray:
        """The scale evidence's systematic variance (P,) per LiDAR person of ``ctx`` (image_scale.systematic_variance),
        once per frame context (a refit's new K or offset gives the frame a new one): a focal length that is estimated
        adds its relative uncertainty (inf before it is fitted: the evidence is off), the filter's camera-centre
        covariance its part along each person's ray."""
        sc = self._scale_sys
        if sc is not None and sc[0] is ctx:
            return sc[1]
        rel = self.calib.focal_rel_sigma() if self.calib.estimate_focal(ctx.frame) else 0.0
        cov = self.filter.honest_cov() if self.filter.ready else None
        cov = None if cov is None else cov[3:6, 3:6]
        v = systematic_variance(ctx.X3, np.asarray(pose[0], float), np.asarray(pose[1], float), focal_rel_sigma=rel,
                                centre_cov=cov)
        self._scale_sys = (ctx, v)
        return v

    def frame_pair_weights(self, w3, rec):
        """The pair weights (W (P, D, J), sw (P, D), ok (P, D)) of LiDAR weights ``w3`` and ``rec``'s camera people
        (``costs.pair_weights`` with :data:`TRACK_MIN_JOINTS`): they depend on the frame only, so they are computed
        once for the mirror check, the (up to 4) assignments and the focal-doubt test of a frame (a mirrored detection
        changes ``rec.w2``: :meth:`mirror_swapped` drops them)."""
        pw = self._pw_cache
        if pw is None or pw[0] is not w3 or pw[1] is not rec:
            pw = self._pw_cache = (w3, rec, *pair_weights(w3, rec.w2, TRACK_MIN_JOINTS))
        return pw[2:]

    def expected(self, ctx: FrameContext, pose) -> int:
        """How many usable camera people could be matched: min(usable detections, LiDAR people in view)."""
        R, t = pose
        K = ctx.K
        c = ctx.X3[:, -3] @ R.T + t  # mid-hip in the camera
        with np.errstate(divide="ignore", invalid="ignore"):
            u = K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2]
            v = K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]
        w, h = 2 * K[0, 2], 2 * K[1, 2]
        inview = int(np.sum((c[:, 2] > 0.5) & (u > 0) & (u < w) & (v > 0) & (v < h)))
        usable = int(((ctx.rec.w2 > 0).sum(1) >= MIN_JOINTS).sum())
        return min(inview, usable)

    # ------------------------------------------------------------------ refinement
    def refine(self, ctx: FrameContext, pose, gate: float, init_filter: bool = False,
               keep_pool: bool = False) -> Refined | None:
        """Assign under ``pose``, refine the pose by LM on the inlier joints of every matched person, update
        the pose filter and the static pool -> :class:`~freecap_core.matching.types.Refined`, or None when
        nothing fits. ``init_filter``: restart the filter on this frame (an acquisition, a searched pose);
        ``keep_pool``: the static pool survives that restart."""
        cfg = self.config
        frame, K, rec, X3, w3, lids = ctx.frame, ctx.K, ctx.rec, ctx.X3, ctx.w3, ctx.lids
        inlier_frac = cfg.inlier_frac
        new = pose
        self.mirror_swapped(ctx, new, gate)
        rows, cols, costs, dist = self.assign(ctx, new, gate, hysteresis=True)
        n_dets = int(((rec.w2 > 0).sum(1) >= TRACK_MIN_JOINTS).sum())
        if len(rows) == 0 or (len(rows) < self.prev_matched and (
                len(rows) < n_dets or float(costs.max()) >= TWO_PASS_FIT * gate)):
            # fewer people fit than in the last frame, and not because fewer were detected: the prediction
            # may be off (a hand-held camera shakes). Assign with the loose gate, correct the pose, then
            # assign tightly again.
            r1, c1, _, d1 = self.assign(ctx, new, max(gate, cfg.search_gate), hysteresis=True)
            m1 = (w3[r1] > 0) & (rec.w2[c1] > 0) & (d1 < 2 * inlier_frac)
            if m1.sum() >= MIN_POINTS:
                corr = refine_lm(np.ascontiguousarray(X3[r1][m1]), np.ascontiguousarray(rec.x2[c1][m1]), K, *new,
                                 iterations=3)
                if corr is not None:
                    new = corr
                    rows, cols, costs, dist = self.assign(ctx, new, gate, hysteresis=True)
        if len(rows) == 0:
            self.prev_matched = 0
            return None
        m = (w3[rows] > 0) & (rec.w2[cols] > 0) & (dist < inlier_frac)
        if m.sum() < MIN_POINTS:
            return None
        X = np.ascontiguousarray(X3[rows][m])
        x = np.ascontiguousarray(rec.x2[cols][m])
        # from the filter's prediction 2 iterations converge to ~2 um of camera centre. Undamped Gauss-Newton
        # takes half the time of OpenCV's LM for the same result (it falls back to the LM when a step fails); a
        # fresh start (acquisition, a search's pose) gets 4 damped LM iterations
        if init_filter:
            new = refine_lm(*subsample(X, x, MAX_LM_POINTS), K, *new, iterations=4, clean=True)
        else:
            new = refine_gn(*subsample(X, x, MAX_LM_POINTS), K, *new, iterations=TRACK_LM_ITERATIONS, clean=True)
        if new is None:
            return None
        usable = n_dets
        free = np.ones(len(rec.x2), bool)
        free[cols] = False
        # people left unmatched under the prediction may fit the refined pose -- if one of them was near
        # the gate at all (the refinement moves projections by a few px, not by a person's size)
        if len(rows) < min(usable, len(X3)) and (self.last_gate_cost[:, free] < 2.0 * gate).any():
            r2, c2, k2, d2 = self.assign(ctx, new, gate, hysteresis=True)
            if len(r2) > len(rows):
                rows, cols, costs, dist = r2, c2, k2, d2
                m = (w3[rows] > 0) & (rec.w2[cols] > 0) & (dist < inlier_frac)
                X = np.ascontiguousarray(X3[rows][m])
                x = np.ascontiguousarray(rec.x2[cols][m])
                new = refine_gn(X, x, K, *new, iterations=2, clean=True) or new
        self.prev_matched = len(rows)
        e = _point_errors(project_pinhole(X, *new, K), x)
        # each pair's matched person (row of rows / cols) and PCM joint, in the order of X
        pair_row, pair_jnt = np.nonzero(m)
        sz = rec.size[cols][pair_row]
        inl = e / sz < inlier_frac
        n_inl = int(inl.sum())
        if n_inl < MIN_POINTS:
            return None
        ei = e[inl]
        Xi, xi = X[inl], x[inl]
        # residual variance per coordinate, inflated for errors correlated over joints and frames
        frame_var = max(float(np.mean(ei ** 2)) / 2.0, 0.25)  # px^2 per coordinate
        sigma2 = cfg.filter.meas_inflation * frame_var
        extrap = 1.0
        if cfg.filter.extrapolation_tau_s > 0:
            extrap = self.calib.extrapolation_inflation(frame.t, cfg.filter.extrapolation_tau_s)
            sigma2 *= extrap
        if n_inl > MAX_LM_POINTS:  # the Jacobian below uses a subsample: scale to all points
            sigma2 *= MAX_LM_POINTS / float(n_inl)
        Xs = subsample(Xi, Xi, MAX_LM_POINTS)[0]
        J = pose_jacobian(Xs, *new, K)
        JtJ = J.T @ J + _JTJ_FLOOR
        try:
            S = sigma2 * np.linalg.inv(JtJ)
        except np.linalg.LinAlgError:
            return None
        z = np.concatenate([opencv_matrix_to_rvec(new[0]), new[1]])
        if init_filter or not self.filter.ready:
            self.filter.init(frame.t, z, S, new[0])
            if not keep_pool:
                self.pool.clear()
            zf = z
        else:
            prediction = self.prediction if self.prediction is not None else self.filter.predict(frame.t)
            z[:3] = same_branch(z[:3], prediction[0][:3])
            # the frame's own verdict on the prediction: its inlier pairs' median error under the predicted pose
            # against that under the measured one (a jerk moves every joint; a few bad joints move the median little)
            pr = self.filter.pose(prediction[0])
            ep = _point_errors(project_pinhole(Xi, *pr, K), xi)
            supported = bool(fast_median(ep) > JERK_SUPPORT * max(fast_median(ei), 1.0))
            person = pair_row[inl]  # the matched person of each inlier pair
            if supported:
                # a jerk is the camera's motion: every person must show it. One body's detection can be wrong as a
                # whole (two people merged into one, a mixed skeleton) and its own fit then explains it far better
                # than the prediction too; with fewer than two people showing it, only a run of rejected frames
                # that agree (the filter's window restart) moves the pose
                supported = jerk_shown_by_people(person, ep, ei)
            zf = self.filter.update(frame.t, z, S, prediction, new[0], supported=supported,
                                    one_body=len(np.unique(person)) < JERK_MIN_PEOPLE)
        if cfg.static_pool.window_s > 0:
            # the frame's pairs join the static pool (weighted by 1 / the frame's residual variance, extrapolated
            # LiDAR joints inflating it, as the filter weights the frame's pose); a
            # static camera reports the pool's robust fit over every pooled pair, and its filter is held there
            # (a bad frame is never followed); a camera without K gets its focal length from the same fit
            est_f = self.calib.estimate_focal(frame)
            pair_lids = lids[rows][pair_row[inl]]  # each inlier pair's person (the pool's honest focal sigma)
            pair_joint = pair_jnt[inl]  # ... and its PCM joint (the pool re-interpolates extrapolated joints)
            lidar_range = self.calib.lidar.t_range
            t_l = frame.t + self.calib.offset
            if lidar_range is not None:
                # pooled frames whose joints were extrapolated when pushed get them interpolated once a later sweep
                # has arrived (extrapolated limbs overshoot: the camera sat farther back, StaticPool.reinterpolate)
                self.pool.reinterpolate(lidar_range[1], self._bracketed_joints)
            # not for a camera without K: its pooled pose comes with the pool's own focal length, which trades with
            # depth and which the calibration may not have taken, so new pairs move that pose by tens of cm the focal
            # length in use does not follow (train wide seed 18, a hand-held camera held static: 85 cm; Known limits)
            extrapolated = ((t_l, 1.0 / frame_var) if not est_f and lidar_range is not None and t_l > lidar_range[1]
                            else None)
            zs = self.pool.push(frame.t, z, JtJ / sigma2, new[0], new[1],
                                pairs=(Xi, xi, 1.0 / (extrap * frame_var), pair_lids, pair_joint), K=K,
                                fit_focal=est_f, extrapolated=extrapolated)
            if zs is not None:
                zs[:3] = same_branch(zs[:3], zf[:3])
                zf = zs
                if self.pool.cov is not None:
                    self.filter.hold(frame.t, zs, self.pool.cov)
                if est_f and self.pool.focal is not None:
                    self.calib.take_pooled_focal(*self.pool.focal, honest_info=self.pool.focal_info_honest)
        pose_f = (opencv_rvec_to_matrix(zf[:3]), zf[3:].copy())
        self.pool_pose = pose_f if self.pool.static else None
        err = fast_median(ei)
        if cfg.tracking.keep_gate > 1.0 and self.pairs.pairs and len(rows) < min(len(X3), len(rec.x2)):
            if len(np.unique(pair_row[inl])) < JERK_MIN_PEOPLE:
                # a fit on one body is no evidence of the pose (the filter never lets it move the pose alone), nor of
                # the other people's pairs: they are kept by their cost under the pose reported (the filter's or the
                # static pool's). On real MultiPerson cam01 the woman near the lens, fitted alone, put the pose 7-74
                # deg off while the filter reported it within 2.2 deg; the man's committed pair cost 0.3-0.7 under
                # that fit, 0.16-0.29 under the reported pose, and was dropped on 11 frames
                self.assign(ctx, pose_f, gate)
            rows, cols, costs = self._keep_committed(ctx, rows, cols, costs, gate * cfg.tracking.keep_gate)
        rec.pose = pose_f
        rec.match = dict(zip(rec.tids[cols].tolist(), lids[rows].tolist()))
        c = self.last_gate_cost
        if cfg.tracking.scale_evidence and c is not None and c.shape == (len(lids), len(rec.x2)):
            # the frame's scale samples of every pair near enough to be matched join the pairs' evidence
            self.scale.observe(frame.t, lids, rec.tids, X3, w3, rec.x2, rec.w2, rec.size, pose_f, K, c,
                               max(gate, cfg.search_gate), self.scale_sys(ctx, pose_f), key=(ctx, rec.x2))
        margins = match_margins(c, rows, cols) if c is not None and c.shape == (len(lids), len(rec.x2)) else None
        self.counts["ghosted"] += len(self.ghost_cols)
        return Refined(rows, cols, costs, pose_f, err, n_inl, margins)

    def _bracketed_joints(self, t_l: float):
        """The LiDAR buffer's joints at ``t_l`` (s, LiDAR clock) where two held sweeps bracket it, else empty (a time
        older than the buffer, or across a gap, would give held or stale joints, not interpolated ones: the pooled
        frame then keeps its extrapolated joints and their weight)."""
        lidar = self.calib.lidar
        if lidar.brackets(t_l):
            return lidar.at(t_l)
        return np.zeros(0, np.int64), np.zeros((0, 0, 3)), np.zeros((0, 0))

    def mirror_swapped(self, ctx: FrameContext, pose, gate: float) -> int:
        """The left-right swap as an explicit hypothesis: a detection whose mirror image (left and right joints
        exchanged, a detector fault) fits some LiDAR person under ``pose`` below ``gate`` and at under
        :data:`SWAP_RATIO` x the cost of the best fit as detected is mirrored in the frame's record (so the fit, the
        refits and the evidence use it) -> the number mirrored."""
        rec, X3, w3 = ctx.rec, ctx.X3, ctx.w3
        if len(X3) == 0 or len(rec.x2) == 0:
            return 0
        u, v = project_pinhole_uv(X3, np.asarray(pose[0], float)[None], np.asarray(pose[1], float)[None], ctx.K)
        x2m, w2m = rec.x2[:, PCM_MIRROR], rec.w2[:, PCM_MIRROR]
        W, sw, okp = self.frame_pair_weights(w3, rec)
        Wm, swm, _ = pair_weights(w3, w2m, TRACK_MIN_JOINTS)
        dist = joint_distances(u[0], v[0], rec.x2, rec.size)
        # kept for the assignment under the same pose that follows (unless a detection is mirrored below)
        self._dist_cache = (pose, rec, w3, rec.x2, dist, (u[0], v[0]))
        cost = np.where(okp, (dist * W).sum(-1) / sw, 1.0).min(0)
        cost_m = np.where(okp, (joint_distances(u[0], v[0], x2m, rec.size) * Wm).sum(-1) / swm, 1.0).min(0)
        flip = (cost_m < gate) & (cost_m < SWAP_RATIO * cost)
        if flip.any():
            rec.x2 = np.where(flip[:, None, None], x2m, rec.x2)
            rec.w2 = np.where(flip[:, None], w2m, rec.w2)
            self._pw_cache = None
            self.counts["mirrored"] += int(flip.sum())
        return int(flip.sum())

    def _keep_committed(self, ctx: FrameContext, rows, cols, costs, wide):
        """Add the committed (LiDAR track, 2D track) pairs left unmatched by the tight gate whose cost in the
        frame's last assignment is below ``wide`` -> (rows, cols, costs). Reported matches only: the pose was
        fitted without them (a wider gate in the fit let hand-held cameras' poses drift onto wrong people)."""
        rec, lids = ctx.rec, ctx.lids
        c = self.last_gate_cost
        if c is None or c.shape != (len(lids), len(rec.x2)):
            return rows, cols, costs
        free_d = np.ones(len(rec.x2), bool)
        free_d[cols] = False
        free_l = np.ones(len(lids), bool)
        free_l[rows] = False
        pairs, hits = self.pairs.pairs, self.pairs.hits
        want = np.array([pairs.get(tid, -1) for tid in rec.tids.tolist()], np.int64)
        hit = free_d & (want >= 0)
        if not hit.any():
            return rows, cols, costs
        add_r, add_c = [], []
        min_hits = self.config.tracking.keep_min_hits
        # a Python loop over the few unmatched committed detections: cheaper (~40 us per call at 20 people, loaded
        # machine) than the equivalent dozen small numpy operations (~60-75 us)
        for d in np.flatnonzero(hit).tolist():
            i = np.flatnonzero(lids == want[d])
            # the committed LiDAR person must be this detection's best fit, and the pair an established one
            if len(i) and free_l[i[0]] and c[i[0], d] < wide and c[i[0], d] <= c[:, d].min() and \
                    hits.get((int(want[d]), int(rec.tids[d])), 0.0) >= min_hits:
                add_r.append(int(i[0]))
                add_c.append(d)
                free_l[i[0]] = False
        if not add_r:
            return rows, cols, costs
        ar, ac = np.array(add_r, np.int64), np.array(add_c, np.int64)
        return np.concatenate([rows, ar]), np.concatenate([cols, ac]), np.concatenate([costs, c[ar, ac]])

    # ------------------------------------------------------------------ a degraded frame
    def degraded_search(self, ctx: FrameContext, pred, usable, res: Refined | None) -> Refined | None:
        """The tracked fit degraded for a few frames, searched and taken in one call (unsliced:
        :meth:`degraded_search_steps` run to its end, then :meth:`take_degraded` on the same frame)."""
        job = SearchJob(self.degraded_search_steps(ctx, pred, usable), ctx, self.tracked_frames)
        job.advance(0)
        return self.take_degraded(ctx, job, res)

    def degraded_search_steps(self, ctx: FrameContext, pred, usable):
        """The degraded frame's full proposal search (the prediction ``pred`` as one proposal; proposals from each
        camera person's ``search.proposals_per_person`` most similar LiDAR people) as a step generator of counted
        OptMatch work (:meth:`ProposalSearch.opt_match_steps`) -> its Proposal on ``ctx``'s frame, or None. The
        body-pose cost is computed here, at once (its work is the caller's to count: a body-pose similarity of the
        frame's people)."""
        cfg = self.config
        K, rec, X3, w3 = ctx.K, ctx.rec, ctx.X3, ctx.w3
        bp = self.search.body_pose_cost(X3, w3, rec.x2, rec.w2, K, ctx.frame.image_size, usable)
        return self.search.opt_match_steps(X3, w3, rec.x2, rec.w2, rec.size, K, bp_cost=bp, gate=cfg.gate,
                                           extra=[pred], per_person=cfg.search.proposals_per_person)

    def take_degraded(self, ctx: FrameContext, job: SearchJob, res: Refined | None) -> Refined | None:
        """A degraded search's answer (``job``, ended, found on ``job.ctx``'s frame) taken on ``ctx``'s frame: its pose
        from all its pairs on the searched frame, carried to this one when that is a later frame (one LM fit on the
        people it matches here under the search gate: :meth:`SearchJob.pose_on`), refined; its fit replaces ``res``
        when it matches at least as many people. A camera the pool holds static keeps its pool: the searched pose is
        one frame of evidence against the pooled pose, which it keeps reporting until the pool's hysteresis says the
        camera moved (two people crossing: the mirrored camera fits one of them for a frame or two)."""
        cfg = self.config
        pose1 = job.pose_on(self, ctx, gate=cfg.search_gate, fits=1)
        if pose1 is None:
            return res
        ctx0, rows, cols = job.ctx, job.answer.rows, job.answer.cols
        rec0 = ctx0.rec
        for a, b in zip(rows, cols):
            self.pairs.pairs[int(rec0.tids[b])] = int(ctx0.lids[a])
        if self.filter.ready and len(rows) < JERK_MIN_PEOPLE:
            # fewer people than a jerk needs (one detection can be wrong as a whole: two people merged):
            # the searched pose is one measurement for the filter, which gates it against its prediction
            # like any other; rejected, it is an outlier frame (counted) and the pose coasts
            rejected = self.filter.rejected
            res2 = self.refine(ctx, pose1, cfg.gate, keep_pool=True)
            if self.filter.rejected > rejected:
                res2 = None
        else:
            # a static camera keeps its pool: the searched pose is one frame of evidence against the pooled one
            res2 = self.refine(ctx, pose1, cfg.gate, init_filter=True, keep_pool=self.pool.static)
        if res2 is not None and (res is None or len(res2.rows) >= len(res.rows)):
            res = res2
        return res

    # ------------------------------------------------------------------ motion through a loss
    def fit_motion(self) -> MotionState | None:
        """A straight-line fit of the filter's (rvec, camera centre) over the tracked frames of the last
        :data:`MOTION_WINDOW_S` -> (state (12,): pose at the last frame and its velocity per s, that frame's
        time s), or None with fewer than 10 frames over 0.8 s."""
        h = list(self.state_hist)
        if len(h) < 10:
            return None
        t_last = h[-1][0]
        h = [e for e in h if e[0] >= t_last - MOTION_WINDOW_S]
        ts = np.array([e[0] for e in h])
        if len(h) < 10 or ts[-1] - ts[0] < 0.8:
            return None
        Z = np.array([e[1] for e in h])
        ref = Z[-1, :3]
        Z[:, :3] = np.array([same_branch(r, ref) for r in Z[:, :3]])  # one rvec chart
        A = np.stack([np.ones_like(ts), ts - t_last], 1)
        coef = np.linalg.lstsq(A, Z, rcond=None)[0]
        return MotionState(np.concatenate([coef[0], coef[1]]), t_last)
