"""The paper's ablations of the full method, per frame, without tracking, clock or focal estimation.

"P" body-pose similarity per frame; "P&T" body pose averaged over the window; "KP" key-point proposals
from one (random) LiDAR person; "KPs" every injective assignment (small scenes only); "P&K" OptMatch on
body pose + key points per frame. Used by ``freecap bench matching`` to reproduce the paper's Table 3.
"""

from __future__ import annotations

import itertools
from typing import NamedTuple

import numpy as np

from ..bodypose import NUM_PCM
from ..geometry import project_pinhole
from ..pnp import solve_sqpnp
from .costs import MIN_JOINTS, assign, gather_pairs, reprojection_costs
from .optmatch import ProposalSearch, window_similarity
from .types import FrameContext, Proposal

EXHAUSTIVE_LIMIT = 20000  # assignments the KPs ablation tries at most


class AblationAnswer(NamedTuple):
    """One frame's answer: status ("ok" / "no_solution"), matched rows / cols, their costs, pose, err px,
    inliers."""

    status: str
    rows: np.ndarray | None = None
    cols: np.ndarray | None = None
    costs: np.ndarray | None = None
    pose: tuple | None = None
    err: float = float("nan")
    inliers: int = 0


def exhaustive(X3, w3, x2, w2, size, K, gate: float, limit: int = EXHAUSTIVE_LIMIT) -> Proposal | None:
    """KPs: every injective assignment of camera people to LiDAR people, PnP on all of them -> the best."""
    P = len(X3)
    usable = np.flatnonzero((w2 > 0).sum(1) >= MIN_JOINTS)
    if P == 0 or len(usable) == 0:
        return None
    n = min(P, len(usable))
    best = None
    for count, perm in enumerate(itertools.permutations(range(P), n)):
        if count >= limit:
            break
        rows = np.array(perm, np.int64)
        cols = usable[:n]
        X, x = gather_pairs(X3, w3, x2, w2, rows, cols)
        pose = solve_sqpnp(X, x, K)
        if pose is None:
            continue
        proj = project_pinhole(X3.reshape(-1, 3), pose[0], pose[1], K)[None].reshape(1, P, NUM_PCM, 2)
        c = reprojection_costs(proj, w3, x2, w2, size, MIN_JOINTS)[0]
        r, k, total = assign(c, gate)
        if best is None or total < best[3]:
            best = Proposal(r, k, pose, total, c[r, k])
    return best


def per_frame(method: str, ctx: FrameContext, search: ProposalSearch, window, rng) -> AblationAnswer:
    """One frame of an ablation ``method`` (not "P&T&K"); ``window``: the matcher's records (this frame's
    last), ``rng``: the KP ablation's choice of LiDAR person."""
    cfg = search.config
    frame, K, rec, X3, w3, lids = ctx.frame, ctx.K, ctx.rec, ctx.X3, ctx.w3, ctx.lids
    x2, w2, size, tids = rec.x2, rec.w2, rec.size, rec.tids
    usable = (w2 > 0).sum(1) >= MIN_JOINTS
    if len(lids) == 0 or not usable.any():
        return AblationAnswer("no_solution")
    if method in ("P", "P&T"):
        sim = search.similarity(X3, w3, x2, w2, K, frame.image_size)
        if method == "P&T":
            rec.sim, rec.sim_lids = sim, lids
            sim = window_similarity(list(window)[-cfg.search.window:], lids, tids)
        cost = np.where(usable[None], 1.0 - sim, 1.0)
        rows, cols, _ = assign(cost, 0.5)
        pose, err, inl = search.pose_from_pairs(X3, w3, x2, w2, rows, cols, K)
        return AblationAnswer("ok" if pose else "no_solution", rows, cols, cost[rows, cols] * cfg.search_gate / 0.5,
                              pose, err, inl)
    if method == "KPs":
        search.searches += 1
        res = exhaustive(X3, w3, x2, w2, size, K, cfg.search_gate)
    else:
        bp = None
        if method == "P&K":
            bp = search.body_pose_cost(X3, w3, x2, w2, K, frame.image_size, usable)
        only = [int(rng.integers(len(lids)))] if method == "KP" else None
        res = search.opt_match(X3, w3, x2, w2, size, K, bp_cost=bp, gate=cfg.search_gate, only_lidar=only)
    if res is None:
        return AblationAnswer("no_solution")
    rows, cols, pose, total, costs = res
    pose2, err, inl = search.pose_from_pairs(X3, w3, x2, w2, rows, cols, K, init=pose)
    return AblationAnswer("ok" if pose2 else "no_solution", rows, cols, costs, pose2, err, inl)
