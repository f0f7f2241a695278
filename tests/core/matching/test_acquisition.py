"""Acquisition: re-locks after a loss, one-pair re-acquisitions, the focal search and retries of a camera without K."""

from __future__ import annotations

import numpy as np
from fixtures.matching_scenes import (
    LidarPersons,
    after_blackout,
    benchmark_scene,
    make_scene,
    no_k_scene_seed1,
    stream_camera,
)
from scipy.spatial.transform import Rotation

from freecap_core.camera import CameraPose
from freecap_core.matching import CameraMatcher, MatchingConfig, SearchConfig
from freecap_core.matching.types import HeldPose, Pose


def test_acquisition_searches_the_focal_length_of_a_camera_without_K():
    # The same camera as above: acquired under the guess sqrt(w^2 + h^2) (1.67x the truth), it committed
    # one wrong pair (a LiDAR person it does not see, projected onto a neighbour) that pulled every refit
    # to +58-60 % (without the search: +60 % at 0.6 s and at 3 s, 32 wrong matches in 0.5-3 s). OptMatch on
    # the acquisition frame under 9 focal lengths over focal_range takes one whose best assignment costs
    # less than 0.8x the guess's: +1.4 % at 0.6 s, -2.6 % at 3 s, no wrong match.
    sc = no_k_scene_seed1()
    ct = sc.ground_truth.cameras["static_noK"]
    m = CameraMatcher("static_noK", MatchingConfig(refit_steps_per_frame=0))
    wrong, early = 0, None
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if f.camera_id != "static_noK":
            continue
        if f.t > 3.0:
            break
        est = m.process(f)
        pid = ct.detection_persons(f.seq)
        if f.t >= 0.5:
            wrong += sum(1 for lid, d in est.matches if pid[d] != lid)
        if early is None and f.t >= 0.6:
            early = m.state.focal_px / ct.K[0, 0] - 1
    assert abs(early) < 0.03 and abs(m.state.focal_px / ct.K[0, 0] - 1) < 0.05
    assert wrong == 0


def test_a_re_acquisition_from_one_person_stays_near_the_pose_held_before_the_loss():
    # blackout seed 17, the orbiting camera: after the 2 s blackout it saw one of the 5 people, and the search
    # once committed another LiDAR person under the mirrored camera (162 deg off, 12 m away) for 1.3 s (34 wrong
    # matches). A one-pair acquisition now has to be within 45 deg and 4 m of the pose held before the loss
    # (and the motion re-lock catches this camera first): no wrong match after the blackout, re-acquired within
    # 1 s. The rule itself: a pose far from the held one is refused, a near one is not.
    sc, opts = benchmark_scene("blackout", 17)
    t0, t1 = opts["blackout"]
    ct = sc.ground_truth.cameras["orbit0"]
    assert ct.clock_offset_s == 0.0  # the camera clock equals the LiDAR's here: stop at 6.5 s
    count, check = after_blackout(ct, t1)
    stream_camera(sc, "orbit0", MatchingConfig(refit_steps_per_frame=0), 6.5, check, blank=(t0, t1))
    assert count["wrong"] == 0 and count["first_ok"] is not None and count["first_ok"] < 1.0
    acq = CameraMatcher("cam0").acquisition
    R = CameraPose.look_at(np.array([0.0, -10.0, 1.5]), np.array([0.0, 0.0, 1.0])).R_cam_from_world
    held = Pose(R, -R @ np.array([0.0, -10.0, 1.5]))
    assert not acq.far_from_lost(held)  # no loss remembered: nothing is far
    acq.remember_loss(HeldPose(held, 1.0), None)
    turned = Rotation.from_euler("z", 60, degrees=True).as_matrix()
    R2 = R @ turned.T  # the camera turned 60 deg about the world's vertical, centre kept
    assert acq.far_from_lost((R2, -R2 @ np.array([0.0, -10.0, 1.5])))
    assert acq.far_from_lost((R, -R @ np.array([5.0, -10.0, 1.5])))  # 5 m away
    assert not acq.far_from_lost((R, -R @ np.array([1.0, -10.0, 1.5])))  # 1 m: near


def test_an_acquisition_under_a_guessed_focal_length_that_explains_under_half_the_people_searches_again():
    # people10 seed 2, the follow camera without K (guessed focal length 43 % long): the search committed at
    # 0.11 s on a pose under which the tight gate matched 1 of the 3 usable people (a wrong pair). Such a
    # commit now drops its evidence and searches again (at most ``acquire_retries`` times). This seed's later
    # commit is still wrong (2 of 3 people, both misassigned): the check is about the mechanism; the gain was
    # measured over 20 benchmark seeds (docs/matching.md).
    sc = benchmark_scene("people10", 2)[0]
    assert not sc.ground_truth.cameras["cam1"].reports_K
    first, retried = {}, {}
    for retries in (0, 2):
        seen = first[retries] = []

        def check(f, est, seen=seen):
            if est.status in ("ok", "ambiguous") and not seen:  # a guessed focal length is ambiguous
                seen.append((f.t, len(est.matches)))

        m = stream_camera(sc, "cam1", MatchingConfig(refit_steps_per_frame=0, search=SearchConfig(
            acquire_retries=retries, proposals_per_person=0, steps_per_frame=0)), 0.5, check)  # the case as found:
        # every pair proposes, blocking searches
        retried[retries] = m.acquisition.retries
    (t0, n0), (t2, n2) = first[0][0], first[2][0]
    assert retried[0] == 0 and n0 == 1  # the commit without retries: one matched person of three
    assert retried[2] >= 1 and t2 > t0 and n2 >= 2  # searched again; its commit explains two or more


def test_a_moving_camera_re_locks_on_its_motion_carried_through_a_blackout():
    # blackout seed 0, the orbiting camera: after the 2 s blackout the pose held before it is 13 deg and 1.8 m
    # off, so the camera used to search afresh (first "ok" 0.12 s after the blackout, 14 people missed). Its
    # straight-line motion over the 1.5 s before the loss, carried on to the frame and refined on the people it
    # matches, explains the first frame after the blackout.
    sc, opts = benchmark_scene("blackout", 0)
    t0, t1 = opts["blackout"]
    ct = sc.ground_truth.cameras["orbit0"]
    assert ct.clock_offset_s == 0.0 and ct.trajectory == "orbit"
    # (Before the motion re-lock this camera searched afresh: first "ok" 0.12 s after the blackout.)
    count, check = after_blackout(ct, t1)
    stream_camera(sc, "orbit0", MatchingConfig(refit_steps_per_frame=0), 5.6, check, blank=(t0, t1))
    assert count["first_ok"] < 0.04 and count["err"] < 0.3 and count["wrong"] == 0


def test_a_call_s_counted_search_work_is_bounded_by_the_budget():
    # search.steps_per_frame bounds the counted work of one process() call (units of one SQPnP solve: OptMatch's
    # steps weighted by their work, a searched frame's body pose and M_init, the commit and its carried pose's
    # fits), never its time: at 12 people a camera without K (the first focal search: 9 OptMatches over every pair,
    # ~1,500 units) and one with K spread their searches over calls, each call within the budget plus its last
    # step (a scoring chunk at most), and the searches end in a commit. Without K the call's count also holds the
    # focal-doubt test of its reported matches (two LM fits, three assignments), done after its searches.
    from freecap_core.matching.focal_doubt import focal_robust_units
    from freecap_core.matching.optmatch import SCORE_CHUNK, score_step_units

    cfg = MatchingConfig()
    budget = cfg.search.steps_per_frame
    for report_K in (False, True):
        sc = make_scene(3, P=12, seconds=1.5, moving=True, report_K=report_K)
        m = CameraMatcher("cam0", cfg)
        units, searching_calls = [], 0
        for f in sc.iter_frames():
            if isinstance(f, LidarPersons):
                m.add_lidar(f)
                continue
            est = m.process(f)
            units.append(m.state.search_units_last)
            searching_calls += est.status == "searching" and units[-1] > 0
        D = 12
        focal_test = 0 if report_K else focal_robust_units(12, D)
        assert max(units) <= budget + score_step_units(SCORE_CHUNK, 12, D) + focal_test
        assert searching_calls >= 3  # sliced: the search spanned calls
        assert m.state.acquisitions >= 1
