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
from .config import MatchingConfig
from .costs import centre_distance
from .tracking import PoseTracker
from .types import FrameContext, HeldPose, Refined

MIN_USABLE = 3  # the guard needs at least this many usable detections (with 2, one wrong match is half)
MIN_GAIN = 2  # a candidate far from the good pose must match this many more people than the tracked pose
MAX_COST = 0.8  # ... with a mean cost below this x gate
GOOD_S = 3.0  # the last good pose is tried for at most this long (s)
NEAR_SPEED = 2.0  # "near the good pose" allows this speed (m/s) x its age on top of ``guards.near_m``
SAME_DEG = 2.0  # a candidate within this angle (deg) of the tracked pose is the tracked solution itself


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

    def _near_centre(self, pose, good: HeldPose, t: float) -> bool:
        """Is the camera centre of ``pose`` within ``guards.near_m`` + :data:`NEAR_SPEED` x the good pose's age
        (m) of the good pose's centre?"""
        return centre_distance(pose, good.pose) <= self.config.guards.near_m + NEAR_SPEED * max(0.0, t - good.t)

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
        """
        cfg = self.config
        gcfg = cfg.guards
        tracker, search = self.tracker, self.tracker.search
        frame, K, rec, X3, w3, lids = ctx.frame, ctx.K, ctx.rec, ctx.X3, ctx.w3, ctx.lids
        m = 0 if res is None else len(res.rows)
        if res is not None and 2 * m > n_usable:
            if 4 * m >= 3 * n_usable and m >= 2:
                self.good_pose = HeldPose(res.pose, frame.t)
            self.armed = True
            return res
        if n_usable < MIN_USABLE or not len(lids) or \
                (not self.armed and frame.t - self.t_fired < gcfg.interval_s):
            return res
        self.armed = False
        self.t_fired = frame.t
        counts = self.counts
        counts["fired"] += 1
        # a camera without K: the depth of its centre follows its focal length estimate, so "near" is by angle only
        centre_near = gcfg.near_m > 0 and not tracker.calib.estimate_focal(frame)
        good = self.good_pose if self.good_pose is not None and frame.t - self.good_pose.t <= GOOD_S else None
        base = max(m + 1, n_usable // 2 + 1)
        gate = cfg.gate

        def judge(pose):
            """-> (rows, cols, costs) under the tight gate when ``pose`` passes, else None."""
            r1, c1, k1, _ = tracker.assign(ctx, pose, gate)  # no hysteresis: a fair count
            need = base if good is not None and angle_between_deg(pose[0], good.pose[0]) <= gcfg.near_deg \
                and (not centre_near or self._near_centre(pose, good, frame.t)) \
                else max(base, m + MIN_GAIN)
            if len(r1) < need or float(np.mean(k1)) >= MAX_COST * gate:
                return None
            return r1, c1, k1

        cand = None
        if good is not None:
            pose = good.pose
            for _ in range(2):
                r0, c0, _, _ = tracker.assign(ctx, pose, gcfg.gate)
                pose = search.fit_pairs(X3, w3, rec.x2, rec.w2, rec.size, r0, c0, K, pose) if len(r0) else None
                if pose is None:
                    break
            if pose is not None and judge(pose) is not None:
                cand = pose
                counts["good"] = counts.get("good", 0) + 1
        if cand is None:
            counts["search"] = counts.get("search", 0) + 1
            extra = [pred] + ([res.pose] if res is not None else []) + ([good.pose] if good is not None else [])
            bp = search.body_pose_cost(X3, w3, rec.x2, rec.w2, K, frame.image_size, usable)
            om = search.opt_match(X3, w3, rec.x2, rec.w2, rec.size, K, bp_cost=bp, gate=gcfg.gate, extra=extra)
            if om is None or len(om.rows) < base - 1:
                return res
            pose1, _, _ = search.pose_from_pairs(X3, w3, rec.x2, rec.w2, om.rows, om.cols, K, init=om.pose)
            if pose1 is None or judge(pose1) is None:
                return res
            cand = pose1
        r1, c1, _ = judge(cand)
        if res is not None and (angle_between_deg(cand[0], res.pose[0]) < SAME_DEG or (
                len(r1) < m + MIN_GAIN and m >= 3 and
                set(zip(res.rows.tolist(), res.cols.tolist())) <= set(zip(r1.tolist(), c1.tolist())))):
            # the tracked solution itself, a person missing, not a wrong pose (the candidate keeps the >= 3
            # tracked matches and adds one): keep its filter and static pool; one extra match is no better evidence
            counts["same"] = counts.get("same", 0) + 1
            return res
        for a, b in zip(r1, c1):
            tracker.pairs.pairs[int(rec.tids[b])] = int(lids[a])
        res2 = tracker.refine(ctx, cand, gate, init_filter=True)
        if res2 is None:
            return res
        counts["switched"] += 1
        return res2
