"""Matches that hold over an unpinned focal length's interval (freecap_core/matching/focal_doubt.py)."""

from __future__ import annotations

import math

import numpy as np

from freecap_core.bodypose import lidar_pcm_joints
from freecap_core.camera import CameraPose
from freecap_core.geometry import project_pinhole_uv
from freecap_core.matching.ambiguity import FOCAL_REL_SIGMA
from freecap_core.matching.costs import assign, joint_distances, pair_weights, person_sizes
from freecap_core.matching.focal_doubt import focal_robust_keep, focal_span
from freecap_core.matching.optmatch import fit_pairs
from tests.fixtures.matching_scenes import people_joints

GATE, INLIER_FRAC, MIN_JOINTS = 0.15, 0.25, 4  # the matcher's defaults (MatchingConfig, tracking.TRACK_MIN_JOINTS)


def _frame_under_wrong_focal(seed: int, people: int, focal_error: float):
    """One frame of ``people`` people 6-14 m from a static camera (true K, 1.5 px noise), tracked under a focal length
    ``focal_error`` off: the pose fitted by LM on the right pairs under the wrong K, every LiDAR person assigned there
    (gated). -> (X3, w3, x2, w2, size, wrong K, fitted pose, rows, cols); detection d is LiDAR person d."""
    rng = np.random.default_rng(seed)
    J, _ = people_joints(rng, people, np.array([0.0]), area=(10.0, 0.0), spread=4.0)
    X3, w3 = lidar_pcm_joints(J[0], np.ones((people, 24)))
    w, h = 1280, 720
    f = 0.9 * math.hypot(w, h)
    K = np.array([[f, 0, w / 2 - 0.5], [0, f, h / 2 - 0.5], [0, 0, 1.0]])
    cam = CameraPose.look_at((0.0, -2.0, 0.0), X3[:, 12].mean(0))
    R, t = cam.R_cam_from_world, cam.t_cam_from_world
    u, v = project_pinhole_uv(X3, R[None], t[None], K)
    x2 = np.stack([u[0], v[0]], -1) + rng.normal(0, 1.5, (people, 15, 2))
    w2 = np.ones((people, 15))
    size = person_sizes(x2, w2)
    Kw = K.copy()
    Kw[0, 0] *= 1 + focal_error
    Kw[1, 1] *= 1 + focal_error
    right = np.arange(people)
    pose = fit_pairs(X3, w3, x2, w2, size, right, right, Kw, (R, t), inlier_frac=INLIER_FRAC)
    W, sw, ok = pair_weights(w3, w2, MIN_JOINTS)
    uu, vv = project_pinhole_uv(X3, pose[0][None], pose[1][None], Kw)
    cost = np.where(ok, (joint_distances(uu[0], vv[0], x2, size) * W).sum(-1) / sw, 1.0)
    rows, cols, _ = assign(cost, GATE)
    return X3, w3, x2, w2, size, Kw, pose, rows, cols


def test_a_match_that_only_a_wrong_focal_length_makes_is_withheld_and_the_right_ones_kept():
    # seed 2, 8 people, the focal length 30 % short: the fitted pose explains 7 detections, one of them given to a
    # neighbour (found over seeds 0-39 at 4-8 people and +-15 / 30 % focal errors: 4 such frames, all at -30 %; in
    # each the interval that reaches the true focal length withheld exactly the wrong match and kept every right one)
    X3, w3, x2, w2, size, Kw, pose, rows, cols = _frame_under_wrong_focal(2, 8, -0.3)
    wrong = rows != cols
    assert wrong.sum() == 1 and (~wrong).sum() == 6
    kw = dict(gate=GATE, inlier_frac=INLIER_FRAC, min_joints=MIN_JOINTS)
    reach = math.log(1 / 0.7)  # the interval f exp(+-s) that contains the true focal length
    keep = focal_robust_keep(X3, w3, x2, w2, size, Kw, pose, rows, cols, span=reach, **kw)
    np.testing.assert_array_equal(keep, ~wrong)  # the ground truth recovered: the right matches, only them
    # a pinned focal length (span 0) withholds nothing, whatever the frame
    assert focal_robust_keep(X3, w3, x2, w2, size, Kw, pose, rows, cols, span=0.0, **kw).all()


def test_a_right_frame_keeps_every_match_over_the_interval():
    # the same scenes under the true focal length: neither the interval of no focal information (+-11 %) nor a wide
    # one (+-30 %: its far ends explain the frame worse, so they say nothing) withholds a right match, over seeds
    # 0-19 at 6 and 8 people (counting every end, +-30 % withheld 2 right matches on seed 2 at 8 people and on seed 17
    # at 6)
    kw = dict(gate=GATE, inlier_frac=INLIER_FRAC, min_joints=MIN_JOINTS)
    no_info = focal_span(0.0, rel_sigma_pinned=FOCAL_REL_SIGMA, focal_range=(0.4, 2.5), grid_steps=9)
    for seed in range(20):
        for people in (6, 8):
            X3, w3, x2, w2, size, K, pose, rows, cols = _frame_under_wrong_focal(seed, people, 0.0)
            assert (rows == cols).all() and len(rows) >= people - 2
            for span in (no_info, math.log(1 / 0.7)):
                assert focal_robust_keep(X3, w3, x2, w2, size, K, pose, rows, cols, span=span, **kw).all()


def test_focal_span_is_zero_once_pinned_and_bounded_by_the_first_search_resolution():
    kw = dict(rel_sigma_pinned=0.05, focal_range=(0.4, 2.5), grid_steps=9)
    half_step = 0.5 * math.log(2.5 / 0.4) / 8
    assert focal_span(1 / 0.04 ** 2, **kw) == 0.0                           # 4 % (1 sigma): pinned
    assert math.isclose(focal_span(0.0, **kw), half_step)                     # no information
    assert math.isclose(focal_span(-1.0, **kw), half_step)
    assert math.isclose(focal_span(1 / 0.051 ** 2, **kw), 2 * 0.051)          # 2 sigma while under the bound
    assert math.isclose(focal_span(1 / 0.2 ** 2, **kw), half_step)
