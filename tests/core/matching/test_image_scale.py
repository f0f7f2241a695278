"""image_scale: a pair's image-scale evidence, its likelihood ratio, and the matcher that uses it against a LiDAR
person hidden behind a person the LiDAR does not report."""

from __future__ import annotations

import numpy as np

from freecap_core.matching import CameraMatcher, MatchingConfig, TrackingConfig
from freecap_core.matching.image_scale import (
    TAU_LOG,
    VETO_LR,
    ScaleCheck,
    ScaleEvidence,
    likelihood_ratio,
    scale_log_ratios,
)
from tests.fixtures.matching_scenes import hidden_double_scene


def _pcm_pair(rng, scale: float, noise_px: float = 0.0):
    """One person's PCM joints projected (u, v (1, 15)) and a detection (1, 15, 2) that is the projection scaled by
    ``scale`` about its centroid, plus Gaussian noise."""
    p = rng.uniform([400, 200], [600, 600], (15, 2))
    x = p.mean(0) + scale * (p - p.mean(0)) + rng.normal(0, noise_px, p.shape) if noise_px else \
        p.mean(0) + scale * (p - p.mean(0))
    return p[None, :, 0], p[None, :, 1], x[None]


def test_scale_log_ratio_is_the_log_of_the_detections_scale_and_ignores_one_wild_joint():
    rng = np.random.default_rng(0)
    ones = np.ones((1, 15))
    for scale in (0.8, 1.0, 1.25):
        u, v, x = _pcm_pair(rng, scale)
        r, s = scale_log_ratios(u, v, x, ones, ones, np.array([0]), np.array([0]))
        assert abs(r[0] - np.log(scale)) < 1e-9  # every distance scales alike: the median is exact
    u, v, x = _pcm_pair(rng, 1.25, noise_px=2.0)
    x[0, 3] += 300.0  # one keypoint far off (a heavy-tailed detector error): 12 of the 78 distances change
    r, s = scale_log_ratios(u, v, x, ones, ones, np.array([0]), np.array([0]))
    assert abs(r[0] - np.log(1.25)) < 0.03 and 0 < s[0] < 0.1
    w2 = ones.copy()
    w2[0, 4:] = 0.0  # 4 joints in common: too few for a scale
    r, s = scale_log_ratios(u, v, x, ones, w2, np.array([0]), np.array([0]))
    assert np.isnan(r[0]) and np.isnan(s[0])


# a standing person's PCM joints in the image (x, y) px: hips, knees, ankles, shoulders, elbows, wrists, mid-hip,
# mid-shoulder, head
_STANDING = np.array([[480, 500], [520, 500], [475, 600], [525, 600], [470, 700], [530, 700], [465, 320], [535, 320],
                      [450, 400], [550, 400], [445, 470], [555, 470], [500, 500], [500, 320], [500, 260]], float)


def test_a_merged_body_of_two_people_is_not_larger_than_the_person_whose_upper_body_it_has():
    # MoveNet merges two overlapping people into one body: the head, shoulders and arms of the farther person A,
    # the hips and legs of a nearer person B (35 % larger, standing in front of A). The detection is A's (most of its
    # joints lie on A's projection); the head-to-ankle distances join the two bodies and read 35 % too long, so the
    # whole-body sample says "a nearer person" and the veto would give A's detection away.
    ones, row = np.ones((1, 15)), np.array([0])
    a = _STANDING
    b = a[14] + 1.35 * (a - a[14])  # B: the same figure, nearer (larger), head at the same image point
    merged = a.copy()
    merged[:6] = b[:6]  # hips, knees, ankles of B
    u, v = a[None, :, 0], a[None, :, 1]
    size = np.array([np.hypot(*np.ptp(merged, axis=0))])  # the detection's size px (its box's diagonal)
    r_all, _ = scale_log_ratios(u, v, merged[None], ones, ones, row, row)
    assert r_all[0] > 0.15  # the cause: with every joint, the median is B's scale, not A's
    r, s = scale_log_ratios(u, v, merged[None], ones, ones, row, row, size)
    assert abs(r[0]) < 0.02 and np.isfinite(s[0])  # B's joints lie far off A's projection: left out
    # a nearer person the LiDAR misses is larger in every part: the sample still says so
    nearer = a[14] + 1.3 * (a - a[14])
    size = np.array([np.hypot(*np.ptp(nearer, axis=0))])
    r, _ = scale_log_ratios(u, v, nearer[None], ones, ones, row, row, size)
    assert abs(r[0] - np.log(1.3)) < 1e-9  # its joints' offsets grow with their distance from the head: all kept


def test_likelihood_ratio_favours_a_nearer_person_only_for_a_larger_detection_and_pools_over_frames():
    sys2 = 0.03 ** 2
    # the detection is larger than the candidate looks (r > 0: a nearer person) -> evidence for H1; smaller -> none
    assert likelihood_ratio(0.25, 0.05 ** 2, sys2) > 10 and likelihood_ratio(-0.25, 0.05 ** 2, sys2) < 0.1
    assert likelihood_ratio(0.0, 0.05 ** 2, sys2) < 1  # agreeing scales favour the same person
    ev = ScaleEvidence()
    lr = []
    for k in range(5):  # a pair whose detection is 22 % larger than the candidate, frame after frame
        ev.observe(k / 30, [7], [3], np.array([0.2]), np.array([0.06]))
        lr.append(float(ev.judge([7], [3], [sys2])[0][0]))
    assert lr[0] < VETO_LR <= lr[-1] and all(b > a for a, b in zip(lr, lr[1:]))  # one frame does not decide; five do
    # a sample far below the pair's history restarts it (the 2D track now follows another person)
    ev.observe(5 / 30, [7], [3], np.array([0.0]), np.array([0.04]))
    assert float(ev.judge([7], [3], [sys2])[0][0]) < 1.0
    assert TAU_LOG > 0


def test_a_frame_judged_again_after_it_was_observed_counts_once():
    # a second refine of a frame (a refit's, a guard's, a flip's) judges its pairs again after the first refine
    # pooled the frame's samples: the frame's sample must replace the stored one, not join it a second time
    sys2 = 0.03 ** 2
    ev = ScaleEvidence()
    for k in range(3):
        ev.observe(k / 30, [7], [3], np.array([0.1]), np.array([0.06]))
    r_now, s_now = np.array([0.1]), np.array([0.06])
    once = ev.pooled([7], [3])
    again = ev.pooled([7], [3], r_now, s_now, t=2 / 30)
    assert np.allclose(again, once, rtol=1e-12, atol=0)
    assert np.allclose(ev.judge([7], [3], [sys2], r_now, s_now, t=2 / 30), ev.judge([7], [3], [sys2]), rtol=1e-12)
    # a new frame's sample does join the history (four frames' information)
    r_bar, se2 = ev.pooled([7], [3], r_now, s_now, t=3 / 30)
    assert abs(1.0 / se2[0] - 4.0 / 0.06 ** 2) < 1e-6 and abs(r_bar[0] - 0.1) < 1e-12


def test_a_frames_scale_samples_are_taken_afresh_under_a_refits_new_intrinsics():
    # a refit gives the frame a new K (and the LiDAR people at a new offset) on the same record: the samples cached
    # under the old K must not stand for the new one (they were keyed on the record's keypoints alone)
    rng = np.random.default_rng(1)
    X3 = np.zeros((1, 15, 3))
    X3[0, :, :2] = (_STANDING - 500.0) / 250.0          # a 1.8 m figure in the plane z = 10 m, camera at the origin
    X3[0, :, 2] = 10.0
    f = 1250.0
    K1 = np.array([[f, 0, 500.0], [0, f, 400.0], [0, 0, 1.0]])
    K2 = K1.copy()
    K2[0, 0] = K2[1, 1] = 1.2 * f                        # the refit's focal length, 20 % longer
    pose = (np.eye(3), np.zeros(3))
    x2 = (X3[0, :, :2] / 10.0 * f + K1[:2, 2] + rng.normal(0, 0.5, (15, 2)))[None]   # detected under K1
    w, row = np.ones((1, 15)), np.array([0])
    size = np.array([np.hypot(*np.ptp(x2[0], axis=0))])
    check = ScaleCheck()
    r1, _ = check.frame_samples((object(), x2), X3, w, x2, w, size, pose, K1, row, row)
    # a new context, the same keypoints
    r2, _ = check.frame_samples((object(), x2), X3, w, x2, w, size, pose, K2, row, row)
    assert abs(r1[0]) < 0.02 and abs(r2[0] + np.log(1.2)) < 0.02, (r1, r2)
    ctx = object()
    a, _ = check.frame_samples((ctx, x2), X3, w, x2, w, size, pose, K1, row, row)
    b, _ = check.frame_samples((ctx, x2), X3, w, x2, w, size, pose, K2, row, row)      # the same context: cached
    assert a[0] == b[0]


def _hidden_behind_scene(seed: int, seconds: float = 3.0, behind_m: float = 2.5):
    """The LiDAR reports 4 of the 5 people the camera sees (person 0 is lost behind someone, seen from where the
    LiDAR stands) and person 5: person 0's double walking ``behind_m`` behind them on the camera's ray, hidden from
    the camera by them. -> (LiDAR frames, camera frames, true person per detection (list of (D,)))."""
    return hidden_double_scene(seed, [1, 2, 3, 4, 5], [0.02] * 6, seconds=seconds, behind_m=behind_m)


def _run(lidar, cams, config):
    m = CameraMatcher("cam0", config)
    events = sorted([(f.t, 0, i) for i, f in enumerate(lidar)] + [(c.t, 1, i) for i, c in enumerate(cams)])
    ests = []
    for _, kind, i in events:
        if kind == 0:
            m.add_lidar(lidar[i])
        else:
            ests.append(m.process(cams[i]))
    return ests


def test_a_person_the_lidar_misses_is_not_given_to_the_lidar_person_hidden_behind_them():
    # person 0 is seen by the camera and not by the LiDAR; the LiDAR's person 5 walks 2.5 m behind them on the camera
    # ray (~12 m away: 20 % smaller in the image), with their pose: its projection lands on person 0's detection at
    # a re-projection cost under the gate. Measured on seeds 0-2: without the scale evidence person 5 takes the
    # detection on 100 % of the frames after 1 s, at confidence 0.85-0.90 (median); with it on none (vetoed; 1.5 m
    # behind: vetoed or at confidence 0.05, 1 m: kept at 0.1-0.5), and the other four stay matched on 100 %.
    for seed in SEEDS:
        lidar, cams, truth = _hidden_behind_scene(seed)
        out = {}
        for on in (False, True):
            ests = _run(lidar, cams, MatchingConfig(tracking=TrackingConfig(scale_evidence=on)))
            taken = frames = others = others_right = 0
            low = True
            for e, pid in zip(ests, truth):
                if e.t < 1.0:
                    continue
                frames += 1
                got = {int(d): (int(lid), float(c)) for (lid, d), c in zip(e.matches, e.match_confidence)}
                d0 = int(np.flatnonzero(pid == 0)[0])
                if got.get(d0, (-1,))[0] == 5:
                    taken += 1
                    low &= got[d0][1] < 0.5
                for d in np.flatnonzero(pid != 0):
                    others += 1
                    others_right += got.get(int(d), (-1,))[0] == pid[d]
            out[on] = (taken / frames, low, others_right / others)
        assert out[False][0] > 0.5, out  # the false match this is about happens without the evidence
        assert out[True][0] <= 0.05 and out[True][1], out
        assert out[True][2] >= 0.95, out


SEEDS = (0,)
