"""OptMatch (the paper's Alg. 2) and the pose fits around it: pure functions of LiDAR people, camera
people, the intrinsics K and the config, plus :class:`ProposalSearch`, which binds them to one
matcher's config and counts the searches run.

Shapes: X3 (P, 15, 3) m and w3 (P, 15) the LiDAR PCM joints at the frame's LiDAR time; x2 (D, 15, 2)
px, w2 (D, 15) and size (D,) px the camera people; K (3, 3); poses (R world->camera, t m).
"""

from __future__ import annotations

import numpy as np

from ..bodypose import OrthoViewSimilarity, body_pose_similarity
from ..geometry import project_pinhole, project_pinhole_uv
from ..pnp import MIN_POINTS, refine_lm, solve_pnp_robust, solve_sqpnp
from ..timesync import run_steps
from .config import MatchingConfig
from .costs import (
    MAX_LM_POINTS,
    MIN_JOINTS,
    assign,
    gather_pairs,
    joint_distances,
    pair_weights,
    person_sizes,
    subsample,
)
from .types import Pose, Proposal, WindowRecord

N_ITER = 2  # refinements of each of the best proposals (pose from all matched pairs, re-assign): 2 converge
REFINE_TOP = 4  # proposals refined: the right one is among the 4 cheapest in every benchmark scene
BODY_POSE_VIEWS = 64  # virtual views of the orthographic body-pose similarity
SCORE_CHUNK = 16  # proposals scored per step
# The counted work of OptMatch's steps, in units of one SQPnP proposal solve (what a step generator yields; ratios
# of CPU times measured on the benchmark scenes at 3-20 people: an LM refinement fit ~3 solves, a scoring chunk
# ~0.5 + 0.001 x proposals x P x D solves), so that a slice of N units costs about N solves whatever the step mix.
FIT_STEP_UNITS = 3
SCORE_PAIRS_PER_UNIT = 1000


def score_step_units(n: int, P: int, D: int) -> int:
    """Counted work (SQPnP-solve units) of scoring ``n`` proposals of P LiDAR people against D camera people."""
    return 1 + -(-n * P * D // SCORE_PAIRS_PER_UNIT)


def advance_units(gen, units: int):
    """Advance a step generator while less than ``units`` of work are done (0: to completion; each step yields its
    work in units, None counting 1: the last step may pass the budget by its own units) -> (done, its return value or
    None, the units done)."""
    n = 0
    while units <= 0 or n < units:
        try:
            w = next(gen)
        except StopIteration as stop:
            return True, stop.value, n
        n += 1 if w is None else w
    return False, None, n


class PairScorer:
    """The normalised re-projection costs of one frame's (LiDAR person, camera person) pairs under any pose: the
    pair weights are built once per frame and shared by every pose scored on it (OptMatch's proposals, the
    ambiguity check's rivals).

    X3 (P, 15, 3) m, w3 (P, 15); x2 (D, 15, 2) px, w2 (D, 15), size (D,) px; K (3, 3); ``bp``: a (P, D) term
    added to every cost (OptMatch's lambda0 x body-pose cost) or 0."""

    def __init__(self, X3, w3, x2, w2, size, K, bp=0.0):
        self.X3, self.x2, self.size, self.K, self.bp = X3, x2, size, K, bp
        self.W, self.sw, self.okp = pair_weights(w3, w2, MIN_JOINTS)

    def costs(self, Rs, ts) -> np.ndarray:
        """Costs (N, P, D) under N poses Rs (N, 3, 3), ts (N, 3)."""
        u, v = project_pinhole_uv(self.X3, Rs, ts, self.K)
        d = joint_distances(u, v, self.x2, self.size)                    # (N, P, D, J), a new array
        d *= self.W
        return np.where(self.okp[None], d.sum(-1) / self.sw, 1.0) + self.bp

    def cost(self, pose) -> np.ndarray:
        """Costs (P, D) under one pose (R, t)."""
        return self.costs(np.asarray(pose[0], float)[None], np.asarray(pose[1], float)[None])[0]

    def total(self, pose, gate: float) -> float:
        """The gated assignment total of one pose (:func:`~freecap_core.matching.costs.assign`)."""
        return float(assign(self.cost(pose), gate)[2])


def proposal_pairs(w3, w2, *, bp_cost=None, per_person: int = 0, only_lidar=None):
    """The (LiDAR person, camera person) pairs that make an SQPnP proposal -> (pairs (M, 2) int, common (P, D, J)
    bool): pairs with >= MIN_JOINTS joints seen by both; only LiDAR people ``only_lidar`` when given; with
    ``per_person`` > 0 and ``bp_cost`` (P, D), only each camera person's ``per_person`` lowest body-pose costs."""
    P = len(w3)
    common = (w3[:, None, :] > 0) & (w2[None] > 0)                # (P, D, J)
    ok_pairs = np.argwhere(common.sum(-1) >= MIN_JOINTS)
    if only_lidar is not None:
        ok_pairs = ok_pairs[np.isin(ok_pairs[:, 0], only_lidar)]
    if per_person > 0 and bp_cost is not None and P > per_person:
        rank = np.argsort(np.argsort(bp_cost, axis=0, kind="stable"), axis=0, kind="stable")  # (P, D) per column
        ok_pairs = ok_pairs[rank[ok_pairs[:, 0], ok_pairs[:, 1]] < per_person]
    return ok_pairs, common


def proposal_poses_steps(X3, x2, K, pairs, common, extra=()):
    """SQPnP proposal poses of ``pairs`` (:func:`proposal_pairs`) as a step generator (a step per solve, 1 unit) ->
    (Rs (N, 3, 3), ts (N, 3)) with the poses of ``extra`` appended, or None when there is none."""
    Rs, ts = [], []
    Kc = np.ascontiguousarray(K, np.float64)
    for i, j in pairs.tolist():
        mk = common[i, j]
        pose = solve_sqpnp(X3[i][mk], x2[j][mk], Kc, clean=True)
        if pose is not None:
            Rs.append(pose[0])
            ts.append(pose[1])
        yield 1
    for R, t in extra:
        Rs.append(np.asarray(R, float))
        ts.append(np.asarray(t, float))
    if not Rs:
        return None
    return np.stack(Rs), np.stack(ts)


def refine_steps(scorer: PairScorer, w3, w2, rows, cols, pose, total: float, *, gate: float, inlier_frac: float):
    """:data:`N_ITER` refinements of a proposal (LM on all its matched pairs, re-assign) as a step generator (a step
    per LM fit, :data:`FIT_STEP_UNITS` units) -> the iterates [(rows, cols, (R, t), total, costs (M,))]."""
    X3, x2, size, K = scorer.X3, scorer.x2, scorer.size, scorer.K
    R, t = pose
    out = []
    for _ in range(N_ITER):
        if len(rows) == 0:
            break
        p = fit_pairs(X3, w3, x2, w2, size, rows, cols, K, (R, t), inlier_frac=inlier_frac)
        yield FIT_STEP_UNITS
        if p is None:
            break
        R, t = p
        c = scorer.cost((R, t))
        rows, cols, total = assign(c, gate)
        out.append((rows, cols, (R, t), total, c[rows, cols]))
    return out


def opt_match_steps(X3, w3, x2, w2, size, K, *, gate: float, lambda0: float, inlier_frac: float, bp_cost=None,
                    extra=(), only_lidar=None, per_person: int = 0):
    """:func:`opt_match` as a step generator: a step per SQPnP proposal, one per :data:`SCORE_CHUNK` proposals scored,
    one per refinement fit (counted work: a caller slices a search over frames without reading a clock). Each step
    yields its work in units of one SQPnP solve (1, :func:`score_step_units`, :data:`FIT_STEP_UNITS`)."""
    P, D = len(X3), len(x2)
    if P == 0 or D == 0:
        return None
    pairs, common = proposal_pairs(w3, w2, bp_cost=bp_cost, per_person=per_person, only_lidar=only_lidar)
    poses = yield from proposal_poses_steps(X3, x2, K, pairs, common, extra)
    if poses is None:
        return None
    Rs, ts = poses
    scorer = PairScorer(X3, w3, x2, w2, size, K, 0.0 if bp_cost is None else lambda0 * bp_cost)
    chunks = []
    for k in range(0, len(Rs), SCORE_CHUNK):  # a step per chunk of proposals (costs per proposal: the same numbers)
        chunks.append(scorer.costs(Rs[k:k + SCORE_CHUNK], ts[k:k + SCORE_CHUNK]))
        yield score_step_units(len(chunks[-1]), P, D)
    costs = np.concatenate(chunks)
    results = [assign(c, gate) for c in costs]
    totals = np.array([r[2] for r in results])
    best = None
    for n in np.argsort(totals, kind="stable")[:REFINE_TOP]:
        rows, cols, total = results[n]
        pose = (Rs[n], ts[n])
        if best is None or total < best[3]:
            best = (rows, cols, pose, total, costs[n][rows, cols])
        its = yield from refine_steps(scorer, w3, w2, rows, cols, pose, total, gate=gate, inlier_frac=inlier_frac)
        for it in its:
            if it[3] < best[3] - 1e-12:
                best = it
    return Proposal(best[0], best[1], Pose(*best[2]), best[3], best[4])


def opt_match(X3, w3, x2, w2, size, K, *, gate: float, lambda0: float, inlier_frac: float, bp_cost=None, extra=(),
              only_lidar=None, per_person: int = 0) -> Proposal | None:
    """One frame's OptMatch -> :class:`~freecap_core.matching.types.Proposal` or None.

    bp_cost (P, D): body-pose cost (1 - similarity) or None. A proposal pose comes from SQPnP on every
    (LiDAR person, camera person) pair (only LiDAR people ``only_lidar`` when given: the KP ablation) plus
    the poses in ``extra``; ``per_person`` > 0 (with ``bp_cost``): only the pairs of each camera person with its
    ``per_person`` lowest body-pose costs make proposals (bounded work); all LiDAR people are projected under
    every proposal at once (:class:`PairScorer`), each proposal is scored by a gated Hungarian assignment on
    re-projection + lambda0 x body-pose cost, and the :data:`REFINE_TOP` best are refined :data:`N_ITER` times
    (pose from all their matched pairs, re-assign). The same search sliced into counted steps:
    :func:`opt_match_steps`.
    """
    return run_steps(opt_match_steps(X3, w3, x2, w2, size, K, gate=gate, lambda0=lambda0, inlier_frac=inlier_frac,
                                     bp_cost=bp_cost, extra=extra, only_lidar=only_lidar, per_person=per_person))


def fit_pairs(X3, w3, x2, w2, size, rows, cols, K, init, *, inlier_frac: float):
    """LM from ``init`` on matched pairs' joints with a trimmed inlier set -> (R, t) or None."""
    X, x = gather_pairs(X3, w3, x2, w2, rows, cols)
    if len(X) < MIN_POINTS:
        return None
    # inliers under the proposal (a loose threshold: the proposal comes from one person), then one LM
    m = (w3[rows] > 0) & (w2[cols] > 0)
    sz = np.broadcast_to(size[cols][:, None], m.shape)[m]
    err = np.linalg.norm(project_pinhole(X, *init, K) - x, axis=-1) / sz
    inl = err < 2.0 * inlier_frac
    if inl.sum() >= MIN_POINTS and not inl.all():
        X, x = np.ascontiguousarray(X[inl]), np.ascontiguousarray(x[inl])
    return refine_lm(*subsample(X, x, MAX_LM_POINTS), K, *init, iterations=6)


def pose_from_pairs(X3, w3, x2, w2, rows, cols, K, init=None, *, inlier_frac: float, seed: int):
    """Robust pose (RANSAC + LM on inliers) from all matched pairs -> ((R, t) | None, median err px, inliers)."""
    X, x = gather_pairs(X3, w3, x2, w2, rows, cols)
    if len(X) < MIN_POINTS:
        return None, float("nan"), 0
    thr = px_threshold(x2, w2, cols, inlier_frac)
    res = solve_pnp_robust(X, x, K, init=init, threshold_px=thr, rng_seed=seed)
    if not res.ok and init is not None:
        res = solve_pnp_robust(X, x, K, threshold_px=thr, rng_seed=seed)
    if not res.ok:
        return None, float("nan"), 0
    return (res.R_cam_from_world, res.t_cam_from_world), res.median_err_px, res.num_inliers


def px_threshold(x2, w2, cols, inlier_frac: float) -> float:
    """RANSAC inlier threshold (px): ``inlier_frac`` of the matched people's median size, at least 4 px."""
    if len(cols) == 0:
        return 8.0
    return float(max(4.0, inlier_frac * np.median(person_sizes(x2[cols], w2[cols]))))


def window_similarity(records: list[WindowRecord], lids: np.ndarray, tids: np.ndarray) -> np.ndarray:
    """Body-pose similarity (P, D) of the current LiDAR tracks ``lids`` and 2D tracks ``tids`` averaged over
    ``records`` (those with a similarity; 0 for pairs never seen together)."""
    acc = np.zeros((len(lids), len(tids)))
    cnt = np.zeros((len(lids), len(tids)))
    for r in records:
        if r.sim is None:
            continue
        rl = r.sim_lids
        li = np.searchsorted(lids, rl)
        lok = (li < len(lids)) & (lids[np.minimum(li, len(lids) - 1)] == rl) if len(lids) else np.zeros(len(rl), bool)
        order = np.argsort(r.tids)
        st = r.tids[order]
        if len(st) == 0:
            continue
        ti = np.searchsorted(st, tids)
        tok = (ti < len(st)) & (st[np.minimum(ti, len(st) - 1)] == tids) & (tids >= 0)
        if not lok.any() or not tok.any():
            continue
        src_t = order[np.minimum(ti, len(st) - 1)]
        sub = r.sim[np.ix_(np.flatnonzero(lok), src_t[tok])]
        acc[np.ix_(li[lok], np.flatnonzero(tok))] += sub
        cnt[np.ix_(li[lok], np.flatnonzero(tok))] += 1
    return np.where(cnt > 0, acc / np.maximum(cnt, 1), 0.0)


class ProposalSearch:
    """The pose searches of one matcher: OptMatch and the pose fits with its config, and the body-pose
    similarity (its orthographic views are built once). ``searches`` counts the full searches run."""

    def __init__(self, config: MatchingConfig):
        self.config = config
        self.searches = 0
        self._ortho = OrthoViewSimilarity(num_views=BODY_POSE_VIEWS)

    def opt_match(self, X3, w3, x2, w2, size, K, *, bp_cost=None, gate=None, extra=(), only_lidar=None,
                  per_person: int = 0):
        """:func:`opt_match` with this matcher's settings (``gate`` default: the search gate), counted."""
        if len(X3) == 0 or len(x2) == 0:
            return None
        return run_steps(self.opt_match_steps(X3, w3, x2, w2, size, K, bp_cost=bp_cost, gate=gate, extra=extra,
                                              only_lidar=only_lidar, per_person=per_person))

    def opt_match_steps(self, X3, w3, x2, w2, size, K, *, bp_cost=None, gate=None, extra=(), only_lidar=None,
                        per_person: int = 0):
        """:meth:`opt_match` as a step generator (:func:`opt_match_steps`), counted when it starts."""
        cfg = self.config
        if len(X3) == 0 or len(x2) == 0:
            return None
        self.searches += 1
        return (yield from opt_match_steps(X3, w3, x2, w2, size, K, gate=cfg.search_gate if gate is None else gate,
                                           lambda0=cfg.search.lambda0, inlier_frac=cfg.inlier_frac, bp_cost=bp_cost,
                                           extra=extra, only_lidar=only_lidar, per_person=per_person))

    def fit_pairs(self, X3, w3, x2, w2, size, rows, cols, K, init):
        return fit_pairs(X3, w3, x2, w2, size, rows, cols, K, init, inlier_frac=self.config.inlier_frac)

    def pose_from_pairs(self, X3, w3, x2, w2, rows, cols, K, init=None):
        return pose_from_pairs(X3, w3, x2, w2, rows, cols, K, init, inlier_frac=self.config.inlier_frac,
                               seed=self.config.seed)

    def similarity(self, X3, w3, x2, w2, K, image_size) -> np.ndarray:
        """Body-pose similarity (P, D) in [0, 1] of every LiDAR person with every camera person."""
        return body_pose_similarity(X3, w3, x2, w2, estimator=self.config.body_pose, K=K, image_size=image_size,
                                    ortho=self._ortho)

    def body_pose_cost(self, X3, w3, x2, w2, K, image_size, usable) -> np.ndarray:
        """1 - similarity (P, D), 1 for camera people that are not ``usable`` (D,)."""
        return np.where(usable[None], 1.0 - self.similarity(X3, w3, x2, w2, K, image_size), 1.0)
