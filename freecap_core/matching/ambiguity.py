"""Is the tracked pose the only one the people in view allow? Ambiguity by construction, and the pose's covariance.

One or two people admit more than one camera pose (a mirrored or rotated solution that re-projects both
about as well), and without K the focal length may not be pinned by the data. :func:`runner_up_margin`
(:func:`rival_solutions`) builds the competing solutions the way OptMatch does (one SQPnP proposal per
(LiDAR person, camera person) pair, the cheapest refined on all their matched pairs) and scores each *distinct*
one (more than :data:`DISTINCT_DEG` or :data:`DISTINCT_M` from the tracked pose) against the tracked pose, in
the gated assignment totals that compare poses in OptMatch: margin = (rival - tracked) / gate.
:class:`AmbiguityCheck` keeps the rivals within :data:`MARGIN_GATES` (half a person: the rival explains the
frame nearly as well), carries them with the camera's motion, re-scores them on later frames and says
``ambiguous`` while one keeps up; also while the pose covariance is wider than the benchmark's notion of a right pose (2 sigma > 5 deg or 1 m), or while the
focal length of a camera without K is known to worse than :data:`FOCAL_REL_SIGMA`.

Shapes as in :mod:`~freecap_core.matching.optmatch`.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import angle_between_deg
from ..timesync import run_steps
from .costs import assign
from .optmatch import REFINE_TOP, PairScorer, proposal_pairs, proposal_poses_steps, refine_steps

DISTINCT_DEG = 5.0  # a competing pose this far in rotation (deg) ...
DISTINCT_M = 1.0  # ... or centre (m) from the tracked one is a different solution
MARGIN_GATES = 0.3  # ambiguous while the best distinct solution costs less than this many gates more
CHECK_EVERY = 5  # tracked frames between checks
CHECK_MAX_PEOPLE = 3  # checks run while at most this many people are matched (more: see docs/matching.md)
RIVAL_CHECKS = 3  # checks a rival must survive (15 tracked frames) before the camera counts as ambiguous
MAX_RIVALS = 3
COV_ROT_DEG = 5.0  # 2 sigma of the rotation wider than this: the data do not single the pose out
COV_CENTRE_M = 1.0  # 2 sigma of the centre wider than this (m)
FOCAL_REL_SIGMA = 0.05  # a focal length known to worse than 5 % (1 sigma) is ambiguous


def pose_total(X3, w3, x2, w2, size, K, pose, *, gate: float) -> float:
    """The gated assignment total of one pose on one frame (OptMatch's comparison of poses)."""
    return PairScorer(X3, w3, x2, w2, size, K).total(pose, gate)


def rival_solutions(X3, w3, x2, w2, size, K, pose, *, gate: float, inlier_frac: float,
                    scorer: PairScorer | None = None) -> list[tuple[float, tuple]]:
    """The solutions distinct from ``pose`` (more than :data:`DISTINCT_DEG` or :data:`DISTINCT_M` away) that the
    frame's proposals lead to (OptMatch's parts: one SQPnP proposal per pair, the :data:`REFINE_TOP` cheapest
    refined on their matched pairs) -> [(margin, (R, t))], margin = (their total - the total of ``pose``) / gate,
    cheapest first. ``scorer``: the frame's :class:`~freecap_core.matching.optmatch.PairScorer` when the caller has
    one (no body-pose term)."""
    P, D = len(X3), len(x2)
    if P == 0 or D == 0:
        return []
    R0, t0 = np.asarray(pose[0], float), np.asarray(pose[1], float)
    pairs, common = proposal_pairs(w3, w2)
    poses = run_steps(proposal_poses_steps(X3, x2, K, pairs, common, extra=[(R0, t0)]))
    if poses is None or len(poses[0]) == 1:
        return []
    # the tracked pose first, then the proposals (the order of the totals below)
    Rs, ts = np.roll(poses[0], 1, axis=0), np.roll(poses[1], 1, axis=0)
    scorer = scorer or PairScorer(X3, w3, x2, w2, size, K)
    res = [assign(c, gate) for c in scorer.costs(Rs, ts)]
    totals = np.array([r[2] for r in res])
    out = []
    for n in np.argsort(totals[1:], kind="stable")[:REFINE_TOP] + 1:
        rows, cols, total = res[n]
        its = run_steps(refine_steps(scorer, w3, w2, rows, cols, (Rs[n], ts[n]), total, gate=gate,
                                     inlier_frac=inlier_frac))
        R, t, total = (its[-1][2][0], its[-1][2][1], its[-1][3]) if its else (Rs[n], ts[n], total)
        if distinct((R, t), (R0, t0)) and all(distinct((R, t), q) for _, q in out):
            out.append(((float(total) - float(totals[0])) / gate, (R, t)))
    return sorted(out, key=lambda v: v[0])


def distinct(a, b) -> bool:
    """Are poses ``a`` and ``b`` (R, t) different solutions (> DISTINCT_DEG apart in rotation or DISTINCT_M in centre)?"""
    Ra, ta = np.asarray(a[0], float), np.asarray(a[1], float)
    Rb, tb = np.asarray(b[0], float), np.asarray(b[1], float)
    return bool(angle_between_deg(Ra, Rb) > DISTINCT_DEG or np.linalg.norm(Ra.T @ ta - Rb.T @ tb) > DISTINCT_M)


def runner_up_margin(X3, w3, x2, w2, size, K, pose, *, gate: float, inlier_frac: float) -> float:
    """(Total of the best solution distinct from ``pose`` - the total of ``pose``) / gate on one frame (inf: no
    distinct solution, e.g. no pair has enough joints)."""
    r = rival_solutions(X3, w3, x2, w2, size, K, pose, gate=gate, inlier_frac=inlier_frac)
    return r[0][0] if r else math.inf


class AmbiguityCheck:
    """One camera's rival solutions: poses distinct from the tracked one that explained a checked frame about as
    well (margin < :data:`MARGIN_GATES`). Each rival is carried with the tracked pose's motion (the camera-frame
    motion since it was found) and re-scored on every later check; it survives while it keeps explaining the
    frames as well, and the camera is ambiguous while a rival has survived :data:`RIVAL_CHECKS` checks (about
    0.5 s). A mirror that fits one frame only (the common case with two people) dies at the next check; a
    second solution that the people in view keep allowing does not."""

    def __init__(self, gate: float, inlier_frac: float):
        self.gate, self.inlier_frac = gate, inlier_frac
        self.rivals: list[list] = []  # [pose (R, t) at the last check, checks survived]
        self.since = CHECK_EVERY
        self._last_pose = None
        self.young = 0  # checks since the track (re)started

    def reset(self) -> None:
        self.rivals.clear()
        self.since = CHECK_EVERY
        self._last_pose = None
        self.young = 0  # checks since the track (re)started

    def update(self, ctx, pose, n_matched: int) -> None:
        """A tracked frame with ``n_matched`` people matched under ``pose``: every :data:`CHECK_EVERY` frames while
        at most :data:`CHECK_MAX_PEOPLE` are matched (more: rivals are dropped; a distinct pose explaining them
        all was never seen in the training scenes, and the search would cost a full OptMatch)."""
        if n_matched > CHECK_MAX_PEOPLE:
            self.rivals.clear()
            self._last_pose = None
            return
        self.since += 1
        if self.since < CHECK_EVERY:
            return
        self.since = 0
        self.young += 1
        rec = ctx.rec
        args = (ctx.X3, ctx.w3, rec.x2, rec.w2, rec.size, ctx.K)
        scorer = PairScorer(*args)  # the frame's pair weights, once for the tracked pose and every rival
        R1, t1 = np.asarray(pose[0], float), np.asarray(pose[1], float)
        base = scorer.total((R1, t1), self.gate)
        kept = []
        if self._last_pose is not None:
            R0, t0 = self._last_pose
            dR = R1 @ R0.T  # the camera-frame motion since the last check: x1 = dR x0 + dt
            dt = t1 - dR @ t0
            for (Rr, tr), age in self.rivals:
                Rn, tn = dR @ Rr, dR @ tr + dt
                if distinct((Rn, tn), (R1, t1)) and (scorer.total((Rn, tn), self.gate) - base) / self.gate \
                        < MARGIN_GATES:
                    kept.append([(Rn, tn), age + 1])
        for margin, q in rival_solutions(*args, (R1, t1), gate=self.gate, inlier_frac=self.inlier_frac,
                                           scorer=scorer):
            if margin < MARGIN_GATES and all(distinct(q, k[0]) for k in kept) and len(kept) < MAX_RIVALS:
                kept.append([q, 0])
        self.rivals = kept
        self._last_pose = (R1, t1)

    @property
    def competing(self) -> bool:
        """A rival solution has kept explaining the checked frames about as well as the tracked pose (or, while the
        track is younger than :data:`RIVAL_CHECKS` checks, any rival: nothing has told them apart yet)."""
        return any(age >= RIVAL_CHECKS or self.young <= RIVAL_CHECKS for _, age in self.rivals)


def pose_widely_uncertain(cov) -> bool:
    """Is the (6, 6) covariance of (rotation vector rad, centre m) wider than a right pose (2 sigma > 5 deg / 1 m)?"""
    if cov is None:
        return False
    sr = math.sqrt(max(float(np.linalg.eigvalsh(cov[:3, :3])[-1]), 0.0))
    sc = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:, 3:])[-1]), 0.0))
    return 2 * math.degrees(sr) > COV_ROT_DEG or 2 * sc > COV_CENTRE_M
