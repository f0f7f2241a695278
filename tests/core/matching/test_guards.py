"""The few-people guard: a pose locked onto a wrong solution is replaced; 'near' needs the centre too."""

from __future__ import annotations

import pytest
from fixtures.matching_scenes import LidarPersons, benchmark_scene, make_scene, score, stream_camera, turn_tracked_pose

from freecap_core.errors import ShapeError
from freecap_core.matching import CameraMatcher, GuardConfig, MatchingConfig


def test_guard_recovers_a_pose_locked_onto_a_wrong_solution():
    # orbiting camera, 5 people; at t = 2 s the pose filter is turned 30 deg about the camera's vertical axis
    # (centre kept, velocity zeroed): the state of a hand-held camera whose LM locked onto a wrong pose. Under
    # it nobody fits, so the guard fires on that frame, re-fits from the last pose that explained most people
    # and switches back. Measured on scene seeds 0-2 (also with a 10 deg turn): with the guard every frame
    # after the turn has all 5 people right and the guard fired exactly once (never on the normal frames
    # before); without it (guard_interval_s = 0) the first two frames after the turn match nobody correctly
    # (the degraded-tracking search needs degrade_frames bad frames).

    for seed in (0, 1):
        sc = make_scene(seed, P=5, seconds=3.0, moving=True)
        after = {}
        for interval in (0.2, 0.0):
            m = CameraMatcher("cam0", MatchingConfig(guards=GuardConfig(interval_s=interval)))
            ests, k_turn = [], None
            for f in sc.iter_frames():
                if isinstance(f, LidarPersons):
                    m.add_lidar(f)
                    continue
                if k_turn is None and f.t >= 2.0:
                    assert m.guard.counts["fired"] == 0  # steady state: the guard costs no search
                    turn_tracked_pose(m, 30.0)
                    k_turn = len(ests)
                ests.append(m.process(f))
            after[interval] = [sum(int(pid[d] == lid) for lid, d in e.matches)
                               for e, pid in zip(ests[k_turn:k_turn + 8], sc.det_person[k_turn:k_turn + 8])]
            if interval:
                assert m.guard.counts["fired"] == 1 and m.guard.counts["switched"] == 1
                assert score(sc, ests)["false"] == 0.0
        assert all(c >= 4 for c in after[0.2]), after
        assert max(after[0.0][:2]) == 0, after  # the failure the guard removes


def test_guard_config_validation():
    GuardConfig(interval_s=0.0)  # 0 = off
    for bad in ({"interval_s": -1.0}, {"gate": 0.0}, {"gate": 1.5}, {"near_deg": -1.0}, {"near_m": -1.0}):
        with pytest.raises(ShapeError):
            GuardConfig(**bad)


def test_the_guard_does_not_take_a_pose_metres_from_the_good_one_as_near_it():
    # people10 seed 18, the hand-held phone (K known): at 2.08 s two of its five people were missed, one of the
    # rest was not in the LiDAR's list and one detection was a false positive, so the tracked pose matched 2 of
    # 4 usable people and the guard searched. The search's pose was 3 deg but 2.2 m from the good pose of 0.03 s
    # before, paired 2 people wrongly, and was taken as "near" (angle only) for 1 s. Near now also means within
    # 1 m + 2 m/s x the good pose's age.
    sc = benchmark_scene("people10", 18)[0]
    ct = sc.ground_truth.cameras["phone0"]
    assert ct.reports_K
    # (Its before / after needed the offset prior off, now part of the method: with it, the frame at 2.08 s goes
    # another way even without the centre check; docs/experiments/matching-2026-12.md.)
    count = {"wrong": 0, "right": 0}

    def check(f, est):
        if 2.0 <= float(ct.t_lidar[f.seq]) <= 3.0:
            pid = ct.detection_persons(f.seq)
            for lid, d in est.matches:
                count["right" if pid[d] == lid else "wrong"] += 1

    stream_camera(sc, "phone0", MatchingConfig(refit_steps_per_frame=0), 3.1, check)
    assert count["wrong"] <= 3 and count["right"] > 100


def test_a_guard_search_sliced_over_calls_still_replaces_the_wrong_pose():
    # the turned-filter case above with the last good pose forgotten, so that the guard must search, the degraded
    # search held off (tracking.degrade_frames = 50: it would replace the pose after 3 bad frames), and
    # search.steps_per_frame = 8: the search (5 x 5 SQPnP proposals, their scoring and refinements, ~35 steps) spans
    # several calls, the tracked fit standing in between; the pose it finds on the frame it searched is refitted on
    # the current frame and replaces the wrong one there. Checked on scene seeds 0 and 1: the search is in progress after 5
    # calls, the guard switches once, 6 frames after the turn, and from then on all 5 people are matched right in
    # every frame (>= 4 asserted; unsliced, the switch is on the turned frame itself).
    from freecap_core.matching import SearchConfig, TrackingConfig

    sc = make_scene(0, P=5, seconds=3.0, moving=True)
    m = CameraMatcher("cam0", MatchingConfig(search=SearchConfig(steps_per_frame=8),
                                             tracking=TrackingConfig(degrade_frames=50)))
    ests, k_turn, calls_searching = [], None, 0
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if k_turn is None and f.t >= 2.0:
            turn_tracked_pose(m, 30.0)
            m.guard.good_pose = None
            k_turn = len(ests)
        switched = m.guard.counts["switched"]
        ests.append(m.process(f))
        calls_searching += m.guard.searching()
        if k_turn is not None and m.guard.counts["switched"] > switched:
            k_switch = len(ests)
    assert m.guard.counts["search"] >= 1 and m.guard.counts["switched"] == 1
    right = [sum(int(pid[d] == lid) for lid, d in e.matches)
             for e, pid in zip(ests[k_switch:k_switch + 8], sc.det_person[k_switch:k_switch + 8])]
    assert calls_searching >= 2  # sliced: the search was in progress after more than one call
    assert all(c >= 4 for c in right), right
