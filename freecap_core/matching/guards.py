"""The few-people guard of a tracked camera: a pose locked onto a wrong solution is replaced.

A hand-held camera seeing 2-10 people can lock onto a wrong pose (35-165 deg off) that fits 1-2 of the
usable detections, and LM and the filter's velocity keep it there for 1-2 s. :class:`FewPeopleGuard`
watches the tracked frames and, on a frame where at most half of the usable detections fit, tries the
last pose that explained most of them and then a full proposal search; a candidate replaces the
tracked pose only when it clearly explains more people.
"""

from __future__ import annotations

import numpy as np

from ..geometry import angle_between_deg
from .acquisition import similarity_steps
from .config import MatchingConfig
from .costs import centre_distance
from .tracking import PoseTracker, SearchJob
from .types import FrameContext, HeldPose, Refined

# the tracked frame's own work in the call that advances a guard search, in OptMatch's units (one SQPnP solve): its
# refinement (~15) and a refit slice of refit_steps_per_frame = 10 LM steps (~40); the search gets the rest of the budget
TRACKED_FRAME_STEPS = 60
MIN_USABLE = 3  # the guard needs at least this many usable detections (with 2, one wrong match is half)
MIN_GAIN = 2  # a candidate far from the good pose must match this many more people than the tracked pose
MAX_COST = 0.8  # ... with a mean cost below this x gate
GOOD_S = 3.0  # the last good pose is tried for at most this long (s)
NEAR_SPEED = 2.0  # "near the good pose" allows this speed (m/s) x its age on top of ``guards.near_m``
SAME_DEG = 2.0  # a candidate within this angle (deg) of the tracked pose is the tracked solution itself


def sliced_search_budget(steps_per_frame: int) -> int:
    """Units of counted search work a sliced search may do per call (0: unsliced): ``search.steps_per_frame`` less the
    tracked frame's own work in the same call (:data:`TRACKED_FRAME_STEPS`, at most half the budget).

    >>> sliced_search_budget(128), sliced_search_budget(8), sliced_search_budget(0)
    (68, 4, 0)
    """
    steps = int(steps_per_frame)
    return steps - min(TRACKED_FRAME_STEPS, steps // 2) if steps > 0 else 0


def explains_few(matched: int, usable: int) -> bool:
    """Whether a tracked pose that matches ``matched`` of a frame's ``usable`` detections (at least
    :data:`MIN_USABLE` usable) explains at most half of them: the frame on which :class:`FewPeopleGuard` looks for
    another pose, and on which the matcher does not report ``ok`` (a pose slid onto neighbours in a crowd matches few
    of the people in view, at a normal re-projection error, while the filter's covariance still says it is sure).

    >>> explains_few(5, 11), explains_few(6, 11), explains_few(1, 2)
    (True, False, False)
    """
    return usable >= MIN_USABLE and 2 * matched <= usable


class FewPeopleGuard:
    """The guard's state: when it last fired, the last good pose, and its counts (``fired``, ``switched``,
    ``good``, ``search``, ``same``)."""

    def __init__(self, config: MatchingConfig, tracker: PoseTracker):
        self.config = config
        self.tracker = tracker
        self.t_fired = -np.inf  # camera time of the last guard search
        self.good_pose: HeldPose | None = None  # the last tracked pose that explained most usable detections
        self.counts = {"fired": 0, "switched": 0}
        self.armed = True  # the guard may fire at once (the last frame was good)
        self.pending: SearchJob | None = None  # a sliced search in progress
        self.spent = 0  # units of counted search work done by the last call of check() (optmatch.FIT_STEP_UNITS)

    def _near_centre(self, pose, good: HeldPose, t: float) -> bool:
        """Is the camera centre of ``pose`` within ``guards.near_m`` + :data:`NEAR_SPEED` x the good pose's age
        (m) of the good pose's centre?"""
        return centre_distance(pose, good.pose) <= self.config.guards.near_m + NEAR_SPEED * max(0.0, t - good.t)

    def reset(self) -> None:
        """Tracking was given up: a search in progress is about a pose that no longer exists."""
        self.pending = None

    def check(self, ctx: FrameContext, res: Refined | None, n_usable: int, pred, usable) -> Refined | None:
        """The guard on a tracked frame -> ``res``, or the fit of a pose that explains clearly more people.

        On a frame where at most half of at least :data:`MIN_USABLE` usable detections are matched (or nobody
        is, while people are in view), the guard tries (1) the last pose that explained most detections (at
        most :data:`GOOD_S` old), refined on the people it matches under the loose gate ``guards.gate``, and if
        that does not explain the frame, (2) a full proposal search with the loose gate (the prediction
        ``pred``, this frame's pose and that good pose as extra proposals). A candidate is counted under the
        tight gate without hysteresis; it replaces the tracked pose when it matches a strict majority of the
        usable detections, at least one person more than the tracked pose -- :data:`MIN_GAIN` more when it is
        over ``guards.near_deg`` from the good pose -- with a mean cost below :data:`MAX_COST` x gate. It runs
        on the first bad frame after a good one, then at most once per ``guards.interval_s`` while the frames
        stay bad.

        The search (2) is sliced like the acquisition's: ``search.steps_per_frame`` units of counted OptMatch work
        per call (the body-pose similarity counted against the first), the tracked fit standing on the frames in
        between. A search that ends on a later frame gives the pose of the frame it searched: it is refitted
        twice on the current frame's people under the loose gate (as the good pose is) before it is judged there.
        A good frame drops a search in progress (the tracked pose explains the people again).
        """
        cfg = self.config
        gcfg = cfg.guards
        frame = ctx.frame
        self.spent = 0
        m = 0 if res is None else len(res.rows)
        if res is not None and 2 * m > n_usable:
            if 4 * m >= 3 * n_usable and m >= 2:
                self.good_pose = HeldPose(res.pose, frame.t)
            self.armed = True
            self.pending = None
            return res
        if self.pending is not None:
            return self._advance(ctx, res, n_usable)
        if not explains_few(m, n_usable) or not len(ctx.lids) or \
                (not self.armed and frame.t - self.t_fired < gcfg.interval_s):
            return res
        self.armed = False
        self.t_fired = frame.t
        counts = self.counts
        counts["fired"] += 1
        tracker, search = self.tracker, self.tracker.search
        K, rec, X3, w3 = ctx.K, ctx.rec, ctx.X3, ctx.w3
        good = self._good(frame.t)
        if good is not None:
            pose = self._refit_loose(ctx, good.pose)
            if pose is not None and self._judge(ctx, pose, res, n_usable, good) is not None:
                counts["good"] = counts.get("good", 0) + 1
                return self._take(ctx, res, pose, n_usable, good)
        counts["search"] = counts.get("search", 0) + 1
        extra = [pred] + ([res.pose] if res is not None else []) + ([good.pose] if good is not None else [])
        bp = search.body_pose_cost(X3, w3, rec.x2, rec.w2, K, frame.image_size, usable)
        self.pending = SearchJob(search.opt_match_steps(X3, w3, rec.x2, rec.w2, rec.size, K, bp_cost=bp,
                                                        gate=gcfg.gate, extra=extra), ctx, tracker.tracked_frames)
        steps = self._budget()
        if steps <= 0:
            return self._advance(ctx, res, n_usable, 0)
        spent = self.spent = similarity_steps(len(ctx.lids), len(rec.tids))
        return self._advance(ctx, res, n_usable, steps - spent) if spent < steps else res

    def _budget(self) -> int:
        """Units of counted search work per call (0: unsliced): :func:`sliced_search_budget`."""
        return sliced_search_budget(self.config.search.steps_per_frame)

    def searching(self) -> bool:
        """Whether a sliced guard search is in progress."""
        return self.pending is not None

    # ------------------------------------------------------------------ parts
    def _good(self, t: float) -> HeldPose | None:
        """The last good pose when at most :data:`GOOD_S` old at camera time ``t``."""
        return self.good_pose if self.good_pose is not None and t - self.good_pose.t <= GOOD_S else None

    def _refit_loose(self, ctx: FrameContext, pose):
        """``pose`` refitted twice on the people it matches in ``ctx`` under the loose gate -> (R, t) or None."""
        return self.tracker.carry_fit(ctx, pose, self.config.guards.gate, fits=2)

    def _judge(self, ctx: FrameContext, pose, res: Refined | None, n_usable: int, good: HeldPose | None):
        """-> (rows, cols, costs) of ``pose`` on ``ctx`` under the tight gate (no hysteresis: a fair count) when it
        passes (``check``'s rule), else None."""
        gcfg = self.config.guards
        gate = self.config.gate
        m = 0 if res is None else len(res.rows)
        base = max(m + 1, n_usable // 2 + 1)
        # a camera without K: the depth of its centre follows its focal length estimate, so "near" is by angle only
        centre_near = gcfg.near_m > 0 and not self.tracker.calib.estimate_focal(ctx.frame)
        r1, c1, k1, _ = self.tracker.assign(ctx, pose, gate)
        need = base if good is not None and angle_between_deg(pose[0], good.pose[0]) <= gcfg.near_deg \
            and (not centre_near or self._near_centre(pose, good, ctx.frame.t)) \
            else max(base, m + MIN_GAIN)
        if len(r1) < need or float(np.mean(k1)) >= MAX_COST * gate:
            return None
        return r1, c1, k1

    def _advance(self, ctx: FrameContext, res: Refined | None, n_usable: int, steps: int | None = None):
        """The pending search's next ``steps`` steps (default ``search.steps_per_frame``; 0: all); once it is done, its
        pose judged on ``ctx``'s frame -> ``res`` or the candidate's fit."""
        job = self.pending
        if job.stale(self.tracker):  # the tracking it was searched for has been restarted
            self.pending = None
            return res
        self.spent += job.advance(self._budget() if steps is None else steps)
        if not job.done:
            return res
        self.pending = None
        m = 0 if res is None else len(res.rows)
        om = job.answer
        if om is None or len(om.rows) < max(m + 1, n_usable // 2 + 1) - 1:
            return res
        # its pose on the searched frame, carried to this one (refitted twice under the loose gate, as the good pose)
        pose1 = job.pose_on(self.tracker, ctx, gate=self.config.guards.gate, fits=2)
        good = self._good(ctx.frame.t)
        if pose1 is None or self._judge(ctx, pose1, res, n_usable, good) is None:
            return res
        return self._take(ctx, res, pose1, n_usable, good)

    def _take(self, ctx: FrameContext, res: Refined | None, cand, n_usable: int, good: HeldPose | None):
        """A candidate that passed :meth:`_judge` -> ``res`` when it is the tracked solution itself, else its fit
        (the filter restarted on it)."""
        tracker, rec, lids = self.tracker, ctx.rec, ctx.lids
        m = 0 if res is None else len(res.rows)
        r1, c1, _ = self._judge(ctx, cand, res, n_usable, good)
        if res is not None and (angle_between_deg(cand[0], res.pose[0]) < SAME_DEG or (
                len(r1) < m + MIN_GAIN and m >= 3 and
                set(zip(res.rows.tolist(), res.cols.tolist())) <= set(zip(r1.tolist(), c1.tolist())))):
            # the tracked solution itself, a person missing, not a wrong pose (the candidate keeps the >= 3
            # tracked matches and adds one): keep its filter and static pool; one extra match is no better evidence
            self.counts["same"] = self.counts.get("same", 0) + 1
            return res
        for a, b in zip(r1, c1):
            tracker.pairs.pairs[int(rec.tids[b])] = int(lids[a])
        res2 = tracker.refine(ctx, cand, self.config.gate, init_filter=True)
        if res2 is None:
            return res
        self.counts["switched"] += 1
        return res2
