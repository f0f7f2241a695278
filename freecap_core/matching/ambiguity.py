"""Is the tracked pose the only one the people in view allow? Ambiguity by construction, and the pose's covariance.

One or two people admit more than one camera pose (a mirrored or rotated solution that re-projects both
about as well), and without K the focal length may not be pinned by the data. :func:`runner_up_margin`
(:func:`rival_solutions`) builds the competing solutions the way OptMatch does (one SQPnP proposal per
(LiDAR person, camera person) pair, the cheapest refined on all their matched pairs) and scores each *distinct*
one (more than :data:`DISTINCT_DEG` or :data:`DISTINCT_M` from the tracked pose) against the tracked pose, in
the gated assignment totals that compare poses in OptMatch: margin = (rival - tracked) / gate.
:class:`AmbiguityCheck` keeps the rivals within :data:`MARGIN_GATES` (half a person: the rival explains the
frame nearly as well), carries them with the camera's motion, re-scores them on later frames and says
``ambiguous`` while one keeps up; also while the pose covariance is wider than the benchmark's notion of a right pose
(2 sigma > 5 deg or 1 m), or while the focal length of a camera without K is known to worse than
:data:`FOCAL_REL_SIGMA`.

The flip hypotheses (:func:`flip_hypotheses`, :class:`FlipEvidence`) are tested at every check whatever the number
of people: the camera turned 180 deg about the people's vertical through their centroid (it sees them from the
other side: with two people their image positions swap and every body looks left-right mirrored, an exact
ambiguity under orthographic projection) and the depth flip of the tracked pose through the people's best-fit plane
(the planar PnP ambiguity), each re-assigned with every detection taken as detected or left-right swapped, and
refitted. Each is scored against the tracked pose by a robust (Cauchy) re-projection cost in the fit's own noise
units, person by person; a paired test over the people of the last :data:`EVIDENCE_CHECKS` checks says when the data
tell the two apart at 99 %: until then the camera is ``ambiguous``; when the flip is the better explanation, the
matcher takes it.

Shapes as in :mod:`~freecap_core.matching.optmatch`.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
from scipy.optimize import linear_sum_assignment

from ..bodypose import PCM_MIRROR
from ..geometry import angle_between_deg, project_pinhole_uv
from ..timesync import frames_for_camera_time, run_steps
from .costs import MIN_JOINTS, assign, fast_median
from .optmatch import (
    FIT_STEP_UNITS,
    N_ITER,
    REFINE_TOP,
    SCORE_CHUNK,
    PairScorer,
    advance_units,
    fit_pairs,
    proposal_pairs,
    proposal_poses_steps,
    refine_steps,
    score_step_units,
)
from .types import Pose

DISTINCT_DEG = 5.0  # a competing pose this far in rotation (deg) ...
DISTINCT_M = 1.0  # ... or centre (m) from the tracked one is a different solution
MARGIN_GATES = 0.3  # ambiguous while the best distinct solution costs less than this many gates more
CHECK_EVERY = 5  # tracked frames between checks
FLIP_PHASE = 2  # at the CHECK_EVERY cadence, the flips are checked on the 2nd frame after each rival check
# the flip checks' spacing in camera time: CHECK_EVERY frames of a 30 fps camera (the rate the cadence and the paired
# test's independence of checks were set at); a slower camera checks its flips every
# max(1, round(CHECK_EVERY / CHECK_REFERENCE_FPS / its frame interval)) frames -- a 5 fps phone every frame, a 10 fps one every 2nd -- so its evidence grows by the same
# checks per second of camera time, instead of 6x fewer (flip_check_frames)
CHECK_REFERENCE_FPS = 30.0
CHECK_MAX_PEOPLE = 3  # proposal-rival checks run while at most this many are matched (the flips: always)
# a rival search is spread over this many calls: those from its check to the next, less the flip check's and one
# to spare (a check's call whose budget its commit took), so that it ends before the next check
RIVAL_CALLS = CHECK_EVERY - 2
RIVAL_CHECKS = 3  # checks a rival must survive (15 tracked frames) before the camera counts as ambiguous
MAX_RIVALS = 3
COV_ROT_DEG = 5.0  # 2 sigma of the rotation wider than this: the data do not single the pose out
COV_CENTRE_M = 1.0  # 2 sigma of the centre wider than this (m)
FOCAL_REL_SIGMA = 0.05  # a focal length known to worse than 5 % (1 sigma) is ambiguous
FLIP_Z = 2.576  # two poses are told apart when the paired log-likelihood test says so at 99 % (two-sided normal)
EVIDENCE_CHECKS = 6  # the flip evidence of the last 6 checks (30 tracked frames at 30 fps, ~1 s of camera time down
# to 6 fps, 6 frames below) adds up; older checks are forgotten
CAUCHY_C = 2.385  # the robust cost's scale, in sigmas (Cauchy, 95 % efficient under Gaussian noise; the static pool's)
MAD_TO_SIGMA = 1.1774  # median |e| of a 2D Gaussian error = 1.1774 sigma (per coordinate)
FOLLOW_DEG = 45.0  # a tracked pose this far (deg) from the last checked one and its flips: the evidence starts over
FLIP_REFITS = 2  # assign -> LM fit rounds of a flip hypothesis (a flip starts a few degrees off: 2 converge)


def flip_check_frames(interval_s: float | None) -> int:
    """Frames between two flip checks of a camera whose frame interval is ``interval_s`` s (None: not known yet):
    the camera time of :data:`CHECK_EVERY` frames at :data:`CHECK_REFERENCE_FPS`, in frames, between 1 and
    :data:`CHECK_EVERY` (a camera faster than 30 fps keeps the frame cadence; ``timesync.frames_for_camera_time``)."""
    return frames_for_camera_time(CHECK_EVERY, interval_s, CHECK_REFERENCE_FPS)


def pose_total(X3, w3, x2, w2, size, K, pose, *, gate: float) -> float:
    """The gated assignment total of one pose on one frame (OptMatch's comparison of poses)."""
    return PairScorer(X3, w3, x2, w2, size, K).total(pose, gate)


def rival_solutions(X3, w3, x2, w2, size, K, pose, *, gate: float, inlier_frac: float,
                    scorer: PairScorer | None = None) -> list[tuple[float, tuple]]:
    """The solutions distinct from ``pose`` (more than :data:`DISTINCT_DEG` or :data:`DISTINCT_M` away) that the
    frame's proposals lead to (OptMatch's parts: one SQPnP proposal per pair, the :data:`REFINE_TOP` cheapest
    refined on their matched pairs) -> [(margin, (R, t))], margin = (their total - the total of ``pose``) / gate,
    cheapest first. ``scorer``: the frame's :class:`~freecap_core.matching.optmatch.PairScorer` when the caller has
    one (no body-pose term). The same search as counted steps: :func:`rival_solutions_steps`."""
    return run_steps(rival_solutions_steps(X3, w3, x2, w2, size, K, pose, gate=gate, inlier_frac=inlier_frac,
                                           scorer=scorer))


def rival_solutions_steps(X3, w3, x2, w2, size, K, pose, *, gate: float, inlier_frac: float,
                          scorer: PairScorer | None = None):
    """:func:`rival_solutions` as a step generator: a step per SQPnP proposal (1 unit), one per :data:`SCORE_CHUNK`
    poses scored (:func:`~freecap_core.matching.optmatch.score_step_units`), one per refinement fit
    (:data:`~freecap_core.matching.optmatch.FIT_STEP_UNITS`), each yielding its work in units of one SQPnP solve
    (OptMatch's), so that a caller slices it over calls by counted work; at most :func:`rival_search_units` in all.
    Returns the same list as :func:`rival_solutions` (the same numbers: the costs are computed per pose)."""
    P, D = len(X3), len(x2)
    if P == 0 or D == 0:
        return []
    R0, t0 = np.asarray(pose[0], float), np.asarray(pose[1], float)
    pairs, common = proposal_pairs(w3, w2)
    poses = yield from proposal_poses_steps(X3, x2, K, pairs, common, extra=[(R0, t0)])
    if poses is None or len(poses[0]) == 1:
        return []
    # the tracked pose first, then the proposals (the order of the totals below)
    Rs, ts = np.roll(poses[0], 1, axis=0), np.roll(poses[1], 1, axis=0)
    scorer = scorer or PairScorer(X3, w3, x2, w2, size, K)
    res = []
    for k in range(0, len(Rs), SCORE_CHUNK):
        res.extend(assign(c, gate) for c in scorer.costs(Rs[k:k + SCORE_CHUNK], ts[k:k + SCORE_CHUNK]))
        yield score_step_units(min(SCORE_CHUNK, len(Rs) - k), P, D)
    totals = np.array([r[2] for r in res])
    out = []
    for n in np.argsort(totals[1:], kind="stable")[:REFINE_TOP] + 1:
        rows, cols, total = res[n]
        its = yield from refine_steps(scorer, w3, w2, rows, cols, (Rs[n], ts[n]), total, gate=gate,
                                      inlier_frac=inlier_frac)
        R, t, total = (its[-1][2][0], its[-1][2][1], its[-1][3]) if its else (Rs[n], ts[n], total)
        if distinct((R, t), (R0, t0)) and all(distinct((R, t), q) for _, q in out):
            out.append(((float(total) - float(totals[0])) / gate, (R, t)))
    return sorted(out, key=lambda v: v[0])


def rival_search_units(w3, w2) -> int:
    """An upper bound of the counted work (SQPnP-solve units) of :func:`rival_solutions_steps` on a frame with LiDAR
    weights ``w3`` (P, 15) and camera weights ``w2`` (D, 15): every pair's proposal, every pose scored (the proposals
    and the tracked pose) and every refinement fit."""
    P, D = len(w3), len(w2)
    if P == 0 or D == 0:
        return 0
    n = len(proposal_pairs(w3, w2)[0])  # the pairs that make a proposal
    scored = sum(score_step_units(min(SCORE_CHUNK, n + 1 - k), P, D) for k in range(0, n + 1, SCORE_CHUNK))
    return n + scored + REFINE_TOP * N_ITER * FIT_STEP_UNITS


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
    second solution that the people in view keep allowing does not. :attr:`flips` (:class:`FlipEvidence`) holds the
    flip hypotheses' evidence, checked at the same rate on another frame.

    The search for new rivals (:func:`rival_solutions_steps`) is a resumable job on the checked frame's people,
    sliced by counted work (never the clock): :meth:`update` advances it by at most the units it is given and at
    most its share, ceil(:func:`rival_search_units` / :data:`RIVAL_CALLS`) units a call (plus its last step), on
    the calls from its check to the next one but the flip check's, so that it ends before the next check unless the
    calls' budgets are smaller (a guard search beside it); then the next check waits for it, in the same call.
    Its rivals join those carried when it ends (both are poses of the checked frame). ``spent``: the units it did
    in the last call."""

    def __init__(self, gate: float, inlier_frac: float):
        self.gate, self.inlier_frac = gate, inlier_frac
        self.rivals: list[list] = []  # [pose (R, t) at the last check, checks survived]
        self.since = CHECK_EVERY
        self._last_pose = None
        self.young = 0  # checks since the track (re)started
        self.flips = FlipEvidence(inlier_frac)
        self.flip_since = 0  # frames since the last flip check (a camera slower than 30 fps: flip_check_frames)
        #: the track's flip cadence, frames (flip_check_frames at its first update with a known frame interval), held
        #: for the track's life: a camera near the rate where the two cadences meet, or with a jittery or shed-thinned
        #: interval, does not switch between them (a switch could run two checks a frame apart)
        self.flip_every: int | None = None
        self.pending = None  # the rival search in progress: [its step generator, units per call]
        self.spent = 0  # units of counted rival-search work done by the last call of update()

    @property
    def searching(self) -> bool:
        """Whether a rival search is in progress (its answer joins :attr:`rivals` when it ends)."""
        return self.pending is not None

    def reset(self, keep_flips: bool = False) -> None:
        """A new track. ``keep_flips``: the flip evidence is about the pose, and a re-lock resumes the pose held before
        the loss -- the evidence is kept (the next check starts it over when the pose is elsewhere after all)."""
        self.rivals.clear()
        self.since = CHECK_EVERY
        self._last_pose = None
        self.young = 0  # checks since the track (re)started
        self.flip_since = 0
        self.flip_every = None
        self.pending = None
        if not keep_flips:
            self.flips.reset()

    def flip_taken(self, name: str) -> None:
        """The matcher took the flip ``name`` (:attr:`FlipEvidence.take`): the rivals were about the old pose."""
        self.flips.taken(name)
        self.rivals.clear()
        self._last_pose = None
        self.pending = None

    def update(self, ctx, pose, n_matched: int, units: int | None = None, interval_s: float | None = None) -> None:
        """A tracked frame with ``n_matched`` people matched under ``pose``: every :data:`CHECK_EVERY` frames the flip
        hypotheses (whatever the number of people; :attr:`flips`, whose ``take`` the matcher reads after this
        call) -- every :func:`flip_check_frames` frames for a camera slower than 30 fps (``interval_s``: its frame
        interval, s; None: not known, the frame cadence) -- and the proposals' rivals while at most
        :data:`CHECK_MAX_PEOPLE` are matched (more: rivals are dropped; the search would cost a full OptMatch).
        ``units``: the counted work the rival search may do in this call (None: unsliced, a check's search ends in its
        own call; 0: none this call)."""
        self.flips.take = None
        self.spent = 0
        many = n_matched > CHECK_MAX_PEOPLE
        if many:
            self.rivals.clear()
            self._last_pose = None
            self.pending = None
        self.since += 1
        rec = ctx.rec
        args = (ctx.X3, ctx.w3, rec.x2, rec.w2, rec.size, ctx.K)
        if self.flip_every is None and interval_s is not None and interval_s > 0:
            self.flip_every = flip_check_frames(interval_s)
        every = self.flip_every or CHECK_EVERY
        self.flip_since += 1
        if every == CHECK_EVERY:
            flip_frame = self.since == FLIP_PHASE  # the flip check's own frame: no rival search work beside it
        else:
            # a slow camera: by camera time; its frames are farther apart, the rival search advances beside it
            flip_frame = self.flip_since >= every
        if flip_frame or not self.flips.scored:
            # on its own frame (the two checks' work is not added in one call), or at once on a new track
            self.flips.check(*args, pose)
            self.flip_since = 0
        if self.pending is not None and (units is None or not flip_frame or every < CHECK_EVERY):
            self._advance(units)
        if self.since < CHECK_EVERY or self.pending is not None:
            return  # a check waits for the search of the last one
        self.since = 0
        if many:
            return
        self.young += 1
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
        self.rivals = kept
        self._last_pose = (R1, t1)
        gen = rival_solutions_steps(*args, (R1, t1), gate=self.gate, inlier_frac=self.inlier_frac, scorer=scorer)
        self.pending = [gen, -(-rival_search_units(ctx.w3, rec.w2) // RIVAL_CALLS)]
        self._advance(units)

    def _advance(self, units: int | None) -> None:
        """The rival search's next slice in this call: at most its share per call less what the call already did
        (the end of the last search), and at most ``units`` less that (None: to its end); when it ends, its rivals
        within :data:`MARGIN_GATES` join those carried (at most :data:`MAX_RIVALS`)."""
        gen, share = self.pending
        budget = 0
        if units is not None:
            budget = min(share, units) - self.spent
            if budget <= 0:
                return
        done, found, n = advance_units(gen, budget)
        self.spent += n
        if not done:
            return
        self.pending = None
        kept = self.rivals
        for margin, q in found:
            if margin < MARGIN_GATES and all(distinct(q, k[0]) for k in kept) and len(kept) < MAX_RIVALS:
                kept.append([q, 0])

    @property
    def competing(self) -> bool:
        """A rival solution has kept explaining the checked frames about as well as the tracked pose (or, while the
        track is younger than :data:`RIVAL_CHECKS` checks, any rival: nothing has told them apart yet), or a flip
        hypothesis is not told apart from the tracked pose (:attr:`FlipEvidence.undecided`)."""
        return self.flips.undecided or any(age >= RIVAL_CHECKS or self.young <= RIVAL_CHECKS for _, age in self.rivals)


def pose_widely_uncertain(cov) -> bool:
    """Is the (6, 6) covariance of (rotation vector rad, centre m) wider than a right pose (2 sigma > 5 deg / 1 m)?"""
    if cov is None:
        return False
    sr = math.sqrt(max(float(np.linalg.eigvalsh(cov[:3, :3])[-1]), 0.0))
    sc = math.sqrt(max(float(np.linalg.eigvalsh(cov[3:, 3:])[-1]), 0.0))
    return 2 * math.degrees(sr) > COV_ROT_DEG or 2 * sc > COV_CENTRE_M


# --------------------------------------------------------------------------- the flip hypotheses
def flip_hypotheses(pose, X3, w3) -> list[tuple[str, Pose]]:
    """The tracked pose's structural rivals for the people ``X3`` (P, 15, 3) m, ``w3`` (P, 15) (those it matched)
    -> [(name, Pose)]:

    * ``turned``: the camera turned 180 deg about the people's vertical (the mean mid-hip -> mid-shoulder direction)
      through their centroid Xc: R' = R Q, t' = t + R (Xc - Q Xc), Q = 2 u u^T - I. It sees the people from the
      other side; under orthographic projection it sees their image mirrored about their centroid (two people swap
      places, every body looks left-right swapped);
    * ``depth_flip``: the tracked pose reflected in depth through the people's best-fit plane (normal n, the scatter's
      smallest axis): R' = diag(1, 1, -1) R S, S = I - 2 n n^T, the centroid kept where it is in the camera (the
      planar PnP ambiguity: the same orthographic image of points on the plane).

    Empty when the people give no vertical or fewer than 3 joints."""
    R, t = np.asarray(pose[0], float), np.asarray(pose[1], float)
    seen = w3 > 0
    if seen.sum() < 3:
        return []
    pts = X3[seen]
    Xc = pts.mean(0)
    both = (w3[:, 12] > 0) & (w3[:, 13] > 0)
    up = (X3[both, 13] - X3[both, 12]).sum(0)
    out = []
    if np.linalg.norm(up) > 1e-6:
        u = up / np.linalg.norm(up)
        Q = 2.0 * np.outer(u, u) - np.eye(3)
        out.append(("turned", Pose(R @ Q, t + R @ (Xc - Q @ Xc))))
    n = np.linalg.eigh(np.cov((pts - Xc).T))[1][:, 0]
    Rd = np.diag([1.0, 1.0, -1.0]) @ R @ (np.eye(3) - 2.0 * np.outer(n, n))
    out.append(("depth_flip", Pose(Rd, R @ Xc + t - Rd @ Xc)))
    return out


class FlipFrame:
    """One frame's camera people as the flip scoring needs them, built once per check: X3 (P, 15, 3) m, w3 (P, 15);
    x2 (D, 15, 2) px, w2 (D, 15), size (D,) px; K (3, 3). ``xx`` (2, D, 15, 2) the keypoints as detected and left-right
    swapped, ``W`` (2, P, D, 15) the pair weights of both, ``enough`` (2, P, D) pairs with >= MIN_JOINTS joints,
    ``unmatched_w`` (D,) the weight of a camera person's joints (w2 x the LiDAR people's best w3)."""

    def __init__(self, X3, w3, x2, w2, size, K):
        self.X3, self.w3, self.x2, self.w2, self.size, self.K = X3, w3, x2, w2, size, K
        self.xx = np.stack([x2, x2[:, PCM_MIRROR]])
        self.xu, self.xv = self.xx[..., 0].copy(), self.xx[..., 1].copy()  # (2, D, 15) px each, contiguous
        ww = np.stack([w2, w2[:, PCM_MIRROR]])
        self.W = w3[None, :, None, :] * ww[:, None]
        self.enough = ((w3[None, :, None, :] > 0) & (ww[:, None] > 0)).sum(-1) >= MIN_JOINTS
        wbest = w3.max(0) if len(w3) else np.zeros(w2.shape[1])
        self.unmatched_w = (w2 * wbest[None]).sum(-1)
        self._errors: list = []  # [(R, t, joint errors)] of the poses scored on this frame (compared by identity)

    def joint_errors(self, R: np.ndarray, t: np.ndarray) -> np.ndarray:
        """min(|projection - keypoint|, size) px (2, P, D, 15) of every LiDAR joint under (R, t) against every camera
        person as detected and swapped (NaN behind the camera: a size). Once per pose: a check scores the same pose
        at two noise sigmas (the tracked pose before and in its refit, a fit re-scored in the better pose's units),
        and the errors do not depend on the sigma."""
        for Rk, tk, ek in self._errors:
            if Rk is R and tk is t:
                return ek
        u, v = project_pinhole_uv(self.X3, R[None], t[None], self.K)
        # sqrt(du^2 + dv^2) in place (the same operations in the same order, fewer temporaries)
        du = u[0][None, :, None, :] - self.xu[:, None]  # (2, P, D, J)
        dv = v[0][None, :, None, :] - self.xv[:, None]
        du *= du
        dv *= dv
        du += dv
        e = np.sqrt(du, out=du)
        e = np.fmin(e, self.size[None, None, :, None], out=e)  # behind the camera (NaN) or beyond a size: a size
        e.flags.writeable = False  # shared by the fits of this pose
        self._errors.append((R, t, e))
        return e


class RobustFit:
    """One pose's robust explanation of a frame (:class:`FlipFrame`): every camera person assigned to a LiDAR person
    (taken as detected or left-right swapped, whichever fits) or left unmatched, under the Cauchy cost in units of
    sigma px:

        E = sum over matched joints of w3 w2 rho(min(|e|, s_d) / sigma),  rho(r) = c^2 log(1 + (r / c)^2)

    (c = :data:`CAUCHY_C`; s_d the person's size px: a joint is never charged more than a person's size); a camera
    person left unmatched costs rho(s_d / sigma) for each of its joints (weight w2 x the LiDAR people's best w3).
    For small errors rho(r) ~ r^2: E / 2 is a negative log-likelihood, and E differences between poses scored with
    the same sigma compare them in the fit's own noise units.

    Attributes: ``E``; ``det_cost`` (D,) each camera person's share of E; ``rows``, ``cols`` (M,) the matched
    (LiDAR, camera) people; ``swapped`` (M,) bool; ``median_px``: the median joint error of the matched people (inf
    when none)."""

    def __init__(self, fr: FlipFrame, pose, sigma: float):
        R, t = np.asarray(pose[0], float), np.asarray(pose[1], float)
        P, D = len(fr.X3), len(fr.x2)
        e = fr.joint_errors(R, t)
        r = e / sigma
        c = np.where(fr.enough, (fr.W * _rho_inplace(r)).sum(-1), np.inf)  # (2, P, D)
        swapped_all = c[1] < c[0]
        cost = np.where(swapped_all, c[1], c[0])
        big = 1e18
        M = np.full((P + D, D), big)
        M[:P] = np.where(np.isfinite(cost), cost, big)
        M[P + np.arange(D), np.arange(D)] = fr.unmatched_w * rho(fr.size / sigma)
        r, k = linear_sum_assignment(M)
        keep = r < P
        self.E = float(M[r, k].sum())
        self.det_cost = np.zeros(D)
        self.det_cost[k] = M[r, k]
        self.rows, self.cols = r[keep].astype(np.int64), k[keep].astype(np.int64)
        self.swapped = swapped_all[self.rows, self.cols]
        if len(self.rows):
            o = self.swapped.astype(np.int64)
            em, wm = e[o, self.rows, self.cols], fr.W[o, self.rows, self.cols]
            self.median_px = fast_median(em[wm > 0]) if (wm > 0).any() else math.inf
        else:
            self.median_px = math.inf


def rho(r):
    """The Cauchy cost c^2 log(1 + (r / c)^2) of normalised errors r (any shape); ~ r^2 for small r."""
    return CAUCHY_C ** 2 * np.log1p((r / CAUCHY_C) ** 2)


def _rho_inplace(r: np.ndarray) -> np.ndarray:
    """:func:`rho` of a float array ``r`` computed in its own memory (the same operations in the same order) -> r."""
    r /= CAUCHY_C
    r *= r
    np.log1p(r, out=r)
    r *= CAUCHY_C ** 2
    return r


def noise_sigma(fit: RobustFit) -> float:
    """The per-coordinate noise sigma px of a fit from its median joint error (at least 1 px)."""
    return max(fit.median_px / MAD_TO_SIGMA, 1.0) if math.isfinite(fit.median_px) else math.inf


def refit_flip(fr: FlipFrame, pose, sigma: float, *, inlier_frac: float) -> tuple[Pose, RobustFit]:
    """A pose (a flip hypothesis, or the tracked pose) refitted on the frame ``fr``: :data:`FLIP_REFITS` rounds of
    robust assignment (detections as detected or swapped) and an LM fit on the matched pairs, kept while the robust
    cost falls -> (pose, its fit)."""
    fit = RobustFit(fr, pose, sigma)
    for _ in range(FLIP_REFITS):
        if len(fit.rows) == 0:
            break
        xs = np.array(fr.x2)
        ws = np.array(fr.w2)
        sw = fit.cols[fit.swapped]
        xs[sw] = fr.x2[sw][:, PCM_MIRROR]
        ws[sw] = fr.w2[sw][:, PCM_MIRROR]
        p = fit_pairs(fr.X3, fr.w3, xs, ws, fr.size, fit.rows, fit.cols, fr.K, pose, inlier_frac=inlier_frac)
        if p is None:
            break
        f2 = RobustFit(fr, p, sigma)
        if not f2.E < fit.E:
            break
        pose, fit = Pose(*p), f2
    return Pose(*pose), fit


class FlipEvidence:
    """The evidence of one camera's track for its flip hypotheses (:func:`flip_hypotheses`) against the tracked pose.

    At every check each flip and the tracked pose are refitted (:func:`refit_flip`) and scored by :class:`RobustFit`
    with one sigma, the better-explaining pose's (the fit's own noise). Both explain the same camera people, so the
    comparison is paired: each camera person u gives a log-likelihood difference

        d_u = (E_flip,u - E_tracked,u) / 2          (> 0: the tracked pose explains u better)

    and the evidence is the paired (Vuong) test statistic over the last :data:`EVIDENCE_CHECKS` checks' people

        Z = sum_u d_u / sqrt(sum_u d_u^2)

    A person is the unit, not a joint: a person's joint errors are correlated (its skeleton's offset), and the sum's
    own spread is measured, not assumed. |Z| <= sqrt(n) for n units: one person in one frame never decides; it takes
    at least 7 person-frames agreeing (:data:`FLIP_Z` = 2.576, 99 % two-sided). Per hypothesis:

    * every Z > FLIP_Z: the data single the tracked pose out;
    * some |Z| <= FLIP_Z: the two are not told apart yet -- ``ambiguous``;
    * some Z < -FLIP_Z: the flip is the better explanation -- :attr:`take` holds it, the matcher takes it, and that
      hypothesis's evidence is negated (the old pose is now its flip).

    ``counts``: checks run, flips taken (``taken``) or followed (another part moved the pose onto a flip), checks that
    ended undecided (``ambiguous``)."""

    def __init__(self, inlier_frac: float):
        self.inlier_frac = float(inlier_frac)
        self.evidence: dict[str, deque] = {}  # per hypothesis: the last checks' d_u arrays
        self._z: dict[str, float] = {}  # z(name) since the evidence last changed (every frame asks: ``undecided``)
        self.take: tuple[str, Pose, RobustFit] | None = None
        self.last: dict[str, float] = {}  # the latest check's sum of d_u per hypothesis
        self.counts = {"checks": 0, "taken": 0, "followed": 0, "ambiguous": 0}
        self._checked = None  # (the pose at the last check, its flip hypotheses {name: Pose})
        self.scored = False  # the flips of the pose tracked now were scored at least once

    def reset(self) -> None:
        self.evidence.clear()
        self._z.clear()
        self.take = None
        self.last = {}
        self._checked = None
        self.scored = False

    def z(self, name: str) -> float:
        """The paired test statistic Z of hypothesis ``name`` (0 without evidence)."""
        z = self._z.get(name)
        if z is not None:
            return z
        q = self.evidence.get(name)
        if not q:
            return 0.0
        d = np.concatenate(list(q))
        den = math.sqrt(float(d @ d))
        z = self._z[name] = float(d.sum()) / den if den > 0 else 0.0
        return z

    @property
    def undecided(self) -> bool:
        """No check has scored the flips of this track yet, or a flip hypothesis's |Z| <= FLIP_Z: the data do not tell
        it from the tracked pose."""
        return not self.scored or any(abs(self.z(name)) <= FLIP_Z for name in self.evidence)

    def check(self, X3, w3, x2, w2, size, K, pose) -> None:
        """One check on a frame (shapes as in :mod:`~freecap_core.matching.optmatch`) under the tracked ``pose``: add
        each hypothesis's per-person log-likelihood differences; :attr:`take` is set when a flip's Z < -FLIP_Z."""
        self.take = None
        if len(X3) == 0 or len(x2) == 0:
            return
        self._follow(pose)
        self.counts["checks"] += 1
        fr = FlipFrame(X3, w3, x2, w2, size, K)
        s0 = noise_sigma(RobustFit(fr, pose, 1.0))
        if not math.isfinite(s0):
            return
        # the tracked pose gets the same robust refit on this frame as its flips (it is the filter's smoothed pose:
        # compared as it stands, a flip fitted to the frame alone would win on noise)
        tp, tracked = refit_flip(fr, pose, s0, inlier_frac=self.inlier_frac)
        if len(tracked.rows) == 0:
            return
        best = None
        self.last = {}
        hyps = {}
        for name, hyp in flip_hypotheses(pose, X3[tracked.rows], w3[tracked.rows]):
            hyps[name] = hyp
            hp, hf = refit_flip(fr, hyp, s0, inlier_frac=self.inlier_frac)
            if not distinct(hp, tp):
                continue  # the flip refitted back onto the tracked pose: no rival
            # in the better-explaining pose's noise units (both were scored in the tracked pose's: re-scored only when
            # the flip explains the frame with less noise)
            sigma = min(s0, noise_sigma(hf))
            c0 = tracked.det_cost
            if sigma < s0:
                c0 = RobustFit(fr, tp, sigma).det_cost
                hf = RobustFit(fr, hp, sigma)
            d = (hf.det_cost - c0) / 2.0
            self.last[name] = float(d.sum())
            self.evidence.setdefault(name, deque(maxlen=EVIDENCE_CHECKS)).append(d)
            self._z.pop(name, None)
            z = self.z(name)
            if z < -FLIP_Z and (best is None or z < best[0]):
                best = (z, name, hp, hf)
        self._checked = (Pose(np.asarray(pose[0], float), np.asarray(pose[1], float)), hyps)
        self.scored = True
        if best is not None:
            _, name, hp, hf = best
            self.take = (name, hp, hf)
        elif self.undecided:
            self.counts["ambiguous"] += 1

    def _follow(self, pose) -> None:
        """Keep the evidence about the pose now tracked: a pose that moved onto one of the last check's flips (a
        search, the guard, a restart elsewhere in the matcher) negates that flip's evidence; one that is near neither
        the last checked pose nor a flip of it (> :data:`FOLLOW_DEG`) starts the evidence over."""
        if self._checked is None:
            return
        last, hyps = self._checked
        R = np.asarray(pose[0], float)
        near = {name: angle_between_deg(R, h.R) for name, h in hyps.items()}
        d_last = angle_between_deg(R, last.R)
        name = min(near, key=near.get) if near else None
        if name is not None and near[name] < d_last and near[name] <= FOLLOW_DEG:
            self.taken(name, count=False)
        elif d_last > FOLLOW_DEG:
            self.evidence.clear()
            self._z.clear()
            self.scored = False

    def taken(self, name: str, count: bool = True) -> None:
        """The matcher took the flip ``name``: the old pose is the new pose's flip, with the evidence negated. A flip
        without evidence leaves the new pose with none: it is unscored (``undecided``) until a check scores it."""
        self._z.clear()
        q = self.evidence.get(name)
        if q is not None:
            self.evidence[name] = deque((-v for v in q), maxlen=EVIDENCE_CHECKS)
        else:
            self.scored = False
        for other in list(self.evidence):
            if other != name:
                self.evidence.pop(other)  # about a pose no longer tracked
        self.take = None
        self._checked = None
        self.counts["taken" if count else "followed"] += 1
