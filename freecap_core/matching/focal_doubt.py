"""Matches that hold whatever the focal length, while a camera without K has not pinned it.

A camera that reports no K is tracked under its estimated focal length f. Until the refits pin f (its fused relative
uncertainty is wider than :data:`~freecap_core.matching.ambiguity.FOCAL_REL_SIGMA`, or not known at all: a refit
that is still converging keeps no information), f can be 10-35 % off for seconds (train scenes of the wide
distribution, `docs/experiments/matching-focal-doubt-2026-12-21.md`). A per-frame pose absorbs most of a focal
error -- it moves the camera along its axis so that the people's mean depth projects at the right size -- but not
for people at other depths, whose projections shift and scale against their detections: a neighbour, or a LiDAR
person behind a detected one, can then fit a detection better than its own person does, and the frame's assignment
takes it (`tests/core/matching/test_focal_doubt.py`: 8 people, the focal length 30 % short).

The frame's assignment is one sample of what the data allow; the focal length's uncertainty says which other focal
lengths they allow. :func:`focal_robust_keep` refits the frame's pose at both ends of the interval the focal length
is known in, f exp(+-s), on the frame's matched pairs (LM from the tracked pose), re-assigns every LiDAR person there
(the gated assignment of ``costs.assign``), and keeps a match only when neither end gives its detection to another
LiDAR person nor its LiDAR person to another detection: a match that depends on the focal length being what it
happens to be is withheld (not contradicted: a detection unmatched at an end keeps its match). An end counts only
when the frame's gated assignment total there is at most the total at f (the frame itself allows that focal length:
an end that explains the frame worse is a focal length its own data disfavour, and its contradictions would withhold
right matches -- on 4 train scenes 5 more right matches kept, the same wrong ones withheld). :func:`focal_span`
gives s: 2 sigma of the fused focal information, at most half the step of the first focal search's log grid (the
resolution the acquisition fixed f to; also the span when the refits hold no information); 0 -- nothing withheld --
when the focal length is pinned (1 sigma <= ``FOCAL_REL_SIGMA``).
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import project_pinhole_uv
from .costs import assign, joint_distances, pair_weights
from .optmatch import FIT_STEP_UNITS, fit_pairs, score_step_units

FOCAL_SPAN_SIGMAS = 2.0  # the interval tested is +-2 sigma of the focal length's fused information (log units)


def focal_span(focal_info: float, *, rel_sigma_pinned: float, focal_range: tuple[float, float], grid_steps: int) -> float:
    """Half-width s (log focal units) of the interval a camera's focal length is known in, for
    :func:`focal_robust_keep`; 0 when it is pinned.

    focal_info: the fused information about log f (1 / relative sigma^2; 0 or less: none); rel_sigma_pinned: a
    relative 1 sigma at or under which the focal length counts as pinned; focal_range (lo, hi): the first focal
    search's range as multiples of the image diagonal, searched on ``grid_steps`` log-spaced values. Returns
    min(FOCAL_SPAN_SIGMAS sigma, half a grid step), half a grid step without information.

    >>> round(focal_span(0.0, rel_sigma_pinned=0.05, focal_range=(0.4, 2.5), grid_steps=9), 4)
    0.1145
    >>> round(focal_span(1 / 0.06 ** 2, rel_sigma_pinned=0.05, focal_range=(0.4, 2.5), grid_steps=9), 4)
    0.1145
    >>> focal_span(1 / 0.01 ** 2, rel_sigma_pinned=0.05, focal_range=(0.4, 2.5), grid_steps=9)
    0.0
    """
    half_step = 0.5 * math.log(focal_range[1] / focal_range[0]) / max(grid_steps - 1, 1)
    if focal_info > 0:
        sigma = 1.0 / math.sqrt(focal_info)
        if sigma <= rel_sigma_pinned:
            return 0.0
        return min(FOCAL_SPAN_SIGMAS * sigma, half_step)
    return half_step


def focal_robust_units(P: int, D: int) -> int:
    """Counted work (OptMatch's units of one SQPnP proposal solve) of one :func:`focal_robust_keep` call that tests
    an interval (span > 0, at least one match) with P LiDAR people and D camera people: its two LM fits, one per end
    (:data:`~freecap_core.matching.optmatch.FIT_STEP_UNITS` each, counted whether or not a fit converges), and its
    three gated assignments, at f and at both ends (one pose scored each, :func:`~freecap_core.matching.optmatch.
    score_step_units`).

    >>> focal_robust_units(10, 12)
    12
    """
    return 2 * FIT_STEP_UNITS + 3 * score_step_units(1, P, D)


def focal_robust_keep(X3, w3, x2, w2, size, K, pose, rows, cols, *, span: float, gate: float, inlier_frac: float,
                      min_joints: int, weights=None) -> np.ndarray:
    """Which of a frame's matches hold at both ends of the focal interval -> keep (M,) bool.

    X3 (P, J, 3) LiDAR joints, world metres; w3 (P, J) their weights; x2 (D, J, 2) camera keypoints px; w2 (D, J)
    their weights; size (D,) person sizes px; K (3, 3) the intrinsics in use (fx = fy = f); pose (R (3, 3), t (3,))
    world -> camera, fitted under K; rows, cols (M,) the matched (LiDAR person, camera person) indices; span s (log
    focal units, :func:`focal_span`); gate: the assignment gate (normalised cost); inlier_frac: the LM fit's inlier
    threshold (x person size); min_joints: joints a pair must share to be scored. At f exp(+-s) the pose is refitted
    on the matched pairs and every LiDAR person re-assigned; a match is dropped when an end assigns its detection to
    another LiDAR person or its LiDAR person to another detection. An end whose fit fails, or whose gated assignment
    total (``costs.assign``: the gate charged per unmatched detection) exceeds the total under (K, pose), says nothing.
    With s = 0 or no matches everything is kept. ``weights``: the frame's ``costs.pair_weights(w3, w2, min_joints)``
    (W, sw, ok) when the caller holds them (the tracker builds them once per frame), else computed here.
    """
    rows = np.asarray(rows, np.int64)
    cols = np.asarray(cols, np.int64)
    keep = np.ones(len(rows), bool)
    if span <= 0 or len(rows) == 0:
        return keep
    W, sw, ok = pair_weights(w3, w2, min_joints) if weights is None else weights

    def assigned(Kx, R, t):
        u, v = project_pinhole_uv(X3, np.asarray(R, float)[None], np.asarray(t, float)[None], Kx)
        dist = joint_distances(u[0], v[0], x2, size)                     # (P, D, J)
        return assign(np.where(ok, (dist * W).sum(-1) / sw, 1.0), gate)

    _, _, total = assigned(np.asarray(K, float), *pose)
    for sign in (1.0, -1.0):
        Ks = np.array(K, float)
        Ks[0, 0] *= math.exp(sign * span)
        Ks[1, 1] *= math.exp(sign * span)
        fit = fit_pairs(X3, w3, x2, w2, size, rows, cols, Ks, pose, inlier_frac=inlier_frac)
        if fit is None:
            continue
        r2, c2, total_end = assigned(Ks, *fit)
        if total_end > total:
            continue  # the frame explains worse at this end: a focal length its own data disfavour says nothing
        det_of = dict(zip(r2.tolist(), c2.tolist()))                      # LiDAR person -> detection at this end
        lid_of = dict(zip(c2.tolist(), r2.tolist()))                      # detection -> LiDAR person at this end
        for k, (a, b) in enumerate(zip(rows.tolist(), cols.tolist())):
            if det_of.get(a, b) != b or lid_of.get(b, a) != a:
                keep[k] = False
    return keep
