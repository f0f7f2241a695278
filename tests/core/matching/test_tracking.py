"""Tracking: committed pairs kept past the gate, a static camera's degraded search, the motion fit."""

from __future__ import annotations

import numpy as np
import pytest
from fixtures.matching_scenes import (
    CameraKeypoints,
    LidarPersons,
    benchmark_scene,
    make_scene,
    run,
    score,
    stream_camera,
    turn_tracked_pose,
)

from freecap_core.errors import ShapeError
from freecap_core.matching import CameraMatcher, MatchingConfig, SearchConfig, TrackingConfig


def test_keep_gate_reports_established_pairs_just_above_the_gate():
    # 5 people at ~12 m, static camera; after 1.5 s, 30% of detections get their four leg keypoints (knees,
    # ankles) pushed sideways by 0.8 x the person's keypoint-box diagonal: a cost of ~0.2 (4 of the 15 PCM
    # joints at min(d / size, 1) ~ 0.8), above the 0.15 gate, below keep_gate x gate = 0.225. Measured
    # (scene seeds 1-3): keep_gate 1.5 kept 78-95% of these detections on the right person, keep_gate 1 (off)
    # 3-5%, no wrong match either way; tolerances leave ~0.1 of margin.
    rng = np.random.default_rng(3)
    sc = make_scene(1, P=5, seconds=3.0)
    hit = []
    for i, f in enumerate(sc.camera):
        bad = np.zeros(len(f.keypoints), bool)
        if f.t > 1.5:
            bad = rng.random(len(f.keypoints)) < 0.3
            kp = np.array(f.keypoints)
            box = np.linalg.norm(kp.max(1) - kp.min(1), axis=-1)
            kp[bad, 13:17, 0] += 0.8 * box[bad, None]
            sc.camera[i] = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, f.scores, K=f.K)
        hit.append(bad)
    out = {}
    for kg in (1.0, 1.5):
        ests = run(CameraMatcher("cam0", MatchingConfig(tracking=TrackingConfig(keep_gate=kg))), sc)
        kept = tot = wrong = 0
        for e, pid, bad in zip(ests, sc.det_person, hit):
            got = {d: lid for lid, d in e.matches}
            wrong += sum(pid[d] != lid for d, lid in got.items())
            tot += int(bad.sum())
            kept += sum(got.get(d) == pid[d] for d in np.flatnonzero(bad))
        out[kg] = (kept / max(tot, 1), wrong)
    assert tot > 50
    assert out[1.5][0] >= 0.65 and out[1.5][1] == 0
    assert out[1.0][0] <= 0.15  # without it the tight gate drops them
    with pytest.raises(ShapeError):
        TrackingConfig(keep_gate=0.5)


def test_committed_pairs_are_kept_by_their_cost_under_the_reported_pose_not_the_frames_own_fit():
    # Two people, static camera (held by the static pool from ~1 s). On every 4th frame after 1.5 s the detector
    # shows person 0 40 % too large about its centre (cost ~0.1: still matched by the tight gate) and pushes person
    # 1's four leg keypoints sideways by 0.8 x its box (cost ~0.17-0.2 under the true pose: only the keep gate, 0.3,
    # reports it). The frame's fit on person 0 alone moves the camera towards them; the filter and the pool refuse
    # that one-body measurement and report the right pose (< 1 deg). Person 1's pair under the refused fit cost 0.3
    # or more, under the reported pose 0.2: the keep step judged it under the refused fit and dropped it on 28 of 57
    # such frames (seeds 0-5: 9, 0, 8, 7, 0, 5 of 10, 10, 10, 10, 7, 10 kept); judged under the reported pose 57 of 57
    # (real MultiPerson cam01: the woman near the lens fitted alone 7-74 deg off, the man dropped on 11 frames)
    kept = total = wrong = 0
    worst = 0.0
    for seed in range(6):
        sc = make_scene(seed, P=2, seconds=3.0)
        hit = []
        for i, f in enumerate(sc.camera):
            pid = sc.det_person[i]
            on = f.t > 1.5 and i % 4 == 0 and set(pid.tolist()) == {0, 1}
            if on:
                kp = np.array(f.keypoints)
                a, b = int(np.flatnonzero(pid == 0)[0]), int(np.flatnonzero(pid == 1)[0])
                kp[a] = kp[a].mean(0) + 1.4 * (kp[a] - kp[a].mean(0))
                kp[b, 13:17, 0] += 0.8 * np.linalg.norm(kp[b].max(0) - kp[b].min(0))
                sc.camera[i] = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, f.scores, K=f.K)
            hit.append(on)
        for e, pid, on, R in zip(run(CameraMatcher("cam0", MatchingConfig()), sc), sc.det_person, hit, sc.R):
            if not on:
                continue
            got = {d: lid for lid, d in e.matches}
            wrong += sum(pid[d] != lid for d, lid in got.items())
            total += 1
            kept += got.get(int(np.flatnonzero(pid == 1)[0])) == 1
            worst = max(worst, _rot_err_deg(e, R))
    assert total >= 50
    assert kept >= 0.95 * total and wrong == 0
    assert worst < 1.0


def test_a_static_camera_does_not_flip_to_a_mirrored_pose_that_fits_one_of_two_people():
    # people2 seed 5, the static camera: at 1.1 s the two people cross and neither matches for two frames; the
    # degrade search then found the mirrored camera (176 deg off, 14.6 m away) fitting one person with the other's
    # LiDAR track, and kept it for 0.6 s. A camera the pool holds static now takes a far pose from that search
    # only when it explains more than half of the people in view; otherwise it coasts on its pooled pose.
    sc = benchmark_scene("people2", 5)[0]
    ct = sc.ground_truth.cameras["static0"]
    centres = ct.center_world()
    count = {"wrong": 0, "far": 0}

    def check(f, est):
        if f.t >= 1.0:
            pid = ct.detection_persons(f.seq)
            count["wrong"] += sum(1 for lid, d in est.matches if pid[d] != lid)
            if est.has_pose:
                c = -est.R_cam_from_world.T @ est.t_cam_from_world
                count["far"] += bool(np.linalg.norm(c - centres[f.seq]) > 2.0)

    # (The rule's before / after needed the offset prior and the extrapolation weighting off, both now part of the
    # method: docs/experiments/matching-2026-12.md. With the extrapolation weighting off this seed still takes a
    # degrade-search pose 11 deg / 1.9 m off that explains both people: a known limit, docs/matching.md.)
    # (Blocking searches, the path the case was found on: with the sliced acquisition this seed acquires on other
    # frames, and at 1.69 s a degrade search takes for two frames a pose 2-3 m off that explains both people, reported
    # "ambiguous", matches right.)
    stream_camera(sc, "static0", MatchingConfig(refit_steps_per_frame=0, search=SearchConfig(steps_per_frame=0)), 2.0,
                  check)
    assert (count["wrong"], count["far"]) == (0, 0)


def test_fit_motion_recovers_a_constant_velocity_and_ignores_a_short_history():
    # the filter states of tracked frames (rvec, camera centre): a camera turning 6 deg/s about z while its
    # centre moves 1 m/s along x, 30 fps for 1.5 s, with 5 mm / 0.05 deg noise
    rng = np.random.default_rng(3)
    m = CameraMatcher("c", MatchingConfig())
    w = np.array([0.0, 0.0, np.radians(6.0)])
    v = np.array([1.0, 0.0, 0.0])
    r0, c0 = np.array([0.1, 0.2, 0.3]), np.array([5.0, 2.0, 1.5])
    for k in range(46):
        t = k / 30.0
        z = np.concatenate([r0 + w * t + rng.normal(0, np.radians(0.05), 3), c0 + v * t + rng.normal(0, 0.005, 3)])
        m.tracker.state_hist.append((t, z))
    x, t_last = m.tracker.fit_motion()
    assert t_last == 45 / 30.0
    assert np.allclose(x[6:9], w, atol=np.radians(0.2)) and np.allclose(x[9:12], v, atol=0.02)
    assert np.allclose(x[3:6], c0 + v * t_last, atol=0.005)
    m.tracker.state_hist.clear()
    for k in range(8):
        m.tracker.state_hist.append((k / 30.0, np.zeros(6)))
    assert m.tracker.fit_motion() is None


def test_a_detection_with_left_and_right_swapped_is_mirrored_and_matched():
    # 15 % of the detections come with left and right exchanged (a detector fault). The swap is a hypothesis of the
    # tracked assignment: such a detection's mirror fits its LiDAR person far better than it fits anyone as detected,
    # so it is mirrored in the frame's record and matched. Seeds 0-2: accuracy 100 % (97.9-99.6 % with the
    # hypothesis off), 49-62 detections mirrored in 3 s.
    for seed in (0, 1, 2):
        sc = make_scene(seed, P=5, seconds=3.0, flip_rate=0.15)
        m = CameraMatcher("cam0")
        s = score(sc, run(m, sc))
        assert s["acc"] >= 0.995 and s["false"] == 0.0
        assert m.tracker.counts["mirrored"] >= 30


def test_match_margins_are_the_gap_to_the_second_best_choice_of_either_person():
    from freecap_core.matching.tracking import match_margins

    cost = np.array([[0.05, 0.30, 1.0],
                     [0.08, 0.10, 1.0],   # LiDAR person 1 fits camera person 0 nearly as well as person 0 does
                     [1.00, 1.00, 0.02]])
    m = match_margins(cost, np.array([0, 1, 2]), np.array([0, 1, 2]))
    # match (0, 0): next best for camera 0 is LiDAR 1 at 0.08 -> 0.03; (1, 1): LiDAR 1's next best is camera 0 at
    # 0.08 -> -0.02 (the second-best assignment is cheaper); (2, 2): nothing else below 1 -> 0.98
    assert np.allclose(m, [0.03, -0.02, 0.98])
    assert match_margins(np.array([[0.1]]), np.array([0]), np.array([0])).tolist() == [0.9]
    assert len(match_margins(cost, np.zeros(0, np.int64), np.zeros(0, np.int64))) == 0


def _smear_two_into_one(sc, k0, frames, towards=0.3):
    """Camera frames k0 .. k0 + frames - 1 of a two-person scene ``sc`` get ONE detection for the two people: the
    first person's keypoints moved ``towards`` of the way to the other's (a detector that merges overlapping people
    into one body); the detection belongs to nobody."""
    for k in range(k0, k0 + frames):
        f = sc.camera[k]
        assert len(f.keypoints) == 2
        kp = np.asarray(f.keypoints)
        a = int(np.argmin(sc.det_person[k]))
        one = kp[a] + towards * (kp[1 - a] - kp[a])
        sc.camera[k] = CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, one[None], f.scores[:1], K=f.K)
        sc.det_person[k] = np.array([-1])


def _rot_err_deg(est, R_true):
    dR = est.R_cam_from_world @ R_true.T
    return float(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))


@pytest.mark.parametrize("seed,frames", [(2, 1), (1, 5)])
def test_a_static_camera_does_not_follow_one_merged_body_of_two_people(seed, frames):
    # A static camera (not yet held static by the pool, 0.9 s in) sees two people; for ``frames`` frames the
    # detector returns one body for both (the real MultiPerson cam03 case). Before: seed 2's one merged frame
    # restarted the filter on its own fit, 28 deg off (the frame's fit explains its one body far better than the
    # prediction: a "jerk" shown by one person), and seed 1's five frames led to a degraded search whose pose on the
    # one body (16 deg off) restarted the filter. Now a jerk must show on two people's own pairs, and a search
    # matching fewer than two people is one measurement the filter gates: the pose stays within 2 deg.
    sc = make_scene(seed, P=2, seconds=2.0)
    k0 = int(np.argmin([abs(f.t - 0.9) for f in sc.camera]))
    _smear_two_into_one(sc, k0, frames)
    ests = run(CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=0)), sc)
    errs = [_rot_err_deg(e, sc.R[k]) for k, e in enumerate(ests) if k >= k0 and e.R_cam_from_world is not None]
    assert len(errs) > 20
    assert max(errs) < 2.0


@pytest.mark.parametrize("seed", [1, 4])
def test_a_moving_camera_coasts_through_a_merged_body_without_running_off(seed):
    # An orbiting camera (0.25 rad/s with a 7 Hz wobble, not static) sees two people; from 1.2 s, for 0.6 s (18
    # frames), the detector returns one body for both (the real MultiPerson cam03 case, here on a moving camera).
    # Before: the one body's measurements, taken in as the coasting covariance grew, taught the constant-velocity state
    # a wrong angular velocity and the pose ran off at it (seeds 0-5: 8.6-18.8 deg, seeds 1 and 4: 15.1 and 16.1).
    # Now one body never updates the velocity and the velocity decays while coasting: seeds 0-5 5.2-10.6 deg (1: 8.1,
    # 4: 10.6), so 12 deg holds with ~1.4 deg of margin; 0.5 s after both people are seen again the pose is back
    # within 3 deg (this scene's tracking error without any merge reaches 2.6 deg near its end, before and after);
    # and no frame says ``ok`` while > 5 deg off.
    sc = make_scene(seed, P=2, seconds=3.0, moving=True)
    k0 = int(np.argmin([abs(f.t - 1.2) for f in sc.camera]))
    _smear_two_into_one(sc, k0, 18)
    ests = run(CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=0)), sc)
    errs = {k: _rot_err_deg(e, sc.R[k]) for k, e in enumerate(ests) if k >= k0 and e.R_cam_from_world is not None}
    assert len(errs) > 45
    assert max(errs.values()) < 12.0
    assert max(v for k, v in errs.items() if k >= k0 + 18 + 15) < 3.0
    assert not [k for k, v in errs.items() if ests[k].status == "ok" and v > 5.0]


def test_no_call_s_counted_search_work_passes_the_budget_while_a_degraded_search_runs():
    # a moving camera, 10 people; at t = 1.5 s the pose filter is turned 30 deg about the camera's vertical axis
    # (centre kept, velocity zeroed) with the guard off, so that after tracking.degrade_frames bad frames the
    # degraded search runs: a full OptMatch (its body-pose similarity, 25 units at 10 x 10 people, 30 proposals,
    # their scoring and 8 refinement fits, then the 35 units of taking its answer: ~115 units) sliced over the next
    # calls (2 here, 69 and 47 units, with the default budget). Each call's counted search work stays
    # within search.steps_per_frame plus one step, the search spans calls, and it recovers the people; counts only,
    # no clock
    from freecap_core.matching import GuardConfig
    from freecap_core.matching.optmatch import FIT_STEP_UNITS, SCORE_CHUNK, score_step_units

    cfg = MatchingConfig(guards=GuardConfig(interval_s=0.0))
    budget = cfg.search.steps_per_frame
    sc = make_scene(0, P=10, seconds=2.5, moving=True)
    m = CameraMatcher("cam0", cfg)
    ests, k_turn, searches0, busy = [], None, None, 0
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if k_turn is None and f.t >= 1.5:
            turn_tracked_pose(m, 30.0)
            k_turn, searches0 = len(ests), m.state.searches
        ests.append(m.process(f))
        units = m.state.search_units_last
        assert units <= budget + max(FIT_STEP_UNITS, score_step_units(SCORE_CHUNK, 10, 10))
        busy += k_turn is not None and units > 0
    assert m.state.searches > searches0  # the degraded search ran ...
    assert busy >= 2  # ... over more than one call
    right = [sum(int(pid[d] == lid) for lid, d in e.matches) for e, pid in zip(ests, sc.det_person)]
    assert min(right[k_turn + 15:]) >= 8, right[k_turn:]  # and found the people again (within 0.5 s)
