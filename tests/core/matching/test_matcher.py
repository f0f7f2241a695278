"""CameraMatcher end to end: matches, camera pose, clock offset and focal length on synthetic scenes.

Tolerances were checked over seeds 0-4; each test says where its numbers come from.
"""

from __future__ import annotations

import numpy as np
from fixtures.matching_scenes import make_scene, run, score

from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarPersons
from freecap_core.matching import CameraMatcher
from freecap_core.matching.ambiguity import FOCAL_REL_SIGMA
from freecap_core.matching.focal_doubt import focal_robust_units


def test_static_camera_recovers_matches_and_pose():
    # 5 people, 1.5 px noise, 2 cm LiDAR noise at ~12 m: over seeds 0-4 accuracy was 100%,
    # median rotation error 0.22-0.30 deg and centre error 4-6 cm; tolerances leave >2x margin.
    sc = make_scene(0, P=5, seconds=3.0)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005
    assert s["rot"] < 1.0 and s["cen"] < 0.15
    assert all(isinstance(e, CameraEstimate) for e in ests)
    # acquired within the first 10 frames (0.33 s)
    assert next(i for i, e in enumerate(ests) if e.status == "ok") < 10
    assert m.state.status == "ok" and m.state.acquisitions == 1


def test_clock_offset_estimated_within_one_frame():
    # true offset 180 ms; the estimate must be within one camera frame (33 ms). Seeds 0-4 gave
    # errors of 2-3 ms.
    sc = make_scene(1, P=5, seconds=3.5, offset=0.18)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    assert abs(m.clock_offset_s - 0.18) < 1 / 30
    assert abs(ests[-1].t_lidar - ests[-1].t - 0.18) < 1 / 30
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005


def test_focal_length_estimated_without_K():
    # no K reported: start at f = diag = 1469 px, truth 0.9 diag = 1322 px. Target: within 3%;
    # seeds 0-4 gave 0.2-0.5%.
    sc = make_scene(2, P=8, seconds=3.0, report_K=False)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    f_true = sc.K[0, 0]
    assert abs(m.state.focal_px - f_true) / f_true < 0.03
    assert abs(ests[-1].K[0, 0] - f_true) / f_true < 0.03
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005 and s["rot"] < 1.0


def test_moving_camera_is_tracked():
    # orbiting camera (0.25 rad/s, 10 m) with a 7 Hz wobble and nodding aim, offset -120 ms, no K.
    # Seeds 0-4: accuracy 100%, rotation 0.19-0.39 deg, centre 4-8 cm, offset error 2-4 ms,
    # focal error < 0.3%; bounds ~2x.
    sc = make_scene(3, P=8, seconds=3.5, moving=True, offset=-0.12, report_K=False)
    m = CameraMatcher("cam0")
    ests = run(m, sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005
    assert s["rot"] < 1.0 and s["cen"] < 0.2
    assert abs(m.clock_offset_s + 0.12) < 1 / 30


def test_missing_and_extra_people():
    # 10% missed detections, ~0.5 false positives per frame, one person the LiDAR does not track
    # (id 4) and one the camera never sees (id 0). Accuracy over the LiDAR-tracked detections.
    # Seeds 0-4: accuracy 99.6-100%, false matches 0, 0, 0.8, 2.6 and 0%: in seed 3 the hidden person 0
    # projects onto the untracked person 4 for 4 frames, LiDAR person 5 for 2 more (this generator hides
    # person 0 from the detector even where it stands in view, so nothing tells the two apart; the pose
    # filter of 2026-12-14, on (rvec, tvec), gave 1.8%: one frame less of each). Bound: 4%.
    for seed in (3, 4):
        sc = make_scene(seed, P=7, seconds=3.0, miss=0.1, fp=0.5, lidar_drop=(4,), visible=[1, 2, 3, 4, 5, 6])
        ests = run(CameraMatcher("cam0"), sc)
        s = score(sc, ests, lidar_ids=[1, 2, 3, 5, 6])
        assert s["acc"] >= 0.97 and s["false"] <= 0.04
        # never matched to a false-positive detection
        assert not any(pid[d] < 0 for e, pid in zip(ests, sc.det_person) for _, d in e.matches)
    assert s["rot"] < 1.0


def test_camera_seeing_one_person_only():
    # the LiDAR tracks 5 people, the camera sees only person 2: the match must still be found
    # from body pose over time and key points; one person at ~12 m constrains the pose weakly
    # (seeds 0-4: accuracy 100%, rotation 2.5-4.4 deg, centre 0.4-0.9 m), so only the matching is
    # held tight.
    sc = make_scene(1, P=5, seconds=3.0, visible=[2])
    ests = run(CameraMatcher("cam0"), sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.95 and s["false"] <= 0.005
    assert s["rot"] < 6.0


def test_symmetric_poses_and_left_right_flips():
    # everyone stands still in the symmetric rest pose (body pose is useless, the camera could be
    # mirrored front/back from any single person) and the detector swaps left/right of 10% of
    # detections: key points over all people must still give the right matches and pose. Seeds 0-4:
    # accuracy 93-95%, no false match, rotation 0.16-0.45 deg, centre 3-10 cm (before the
    # variance-check shortcut was verified by projection, seed 1 locked onto a mirrored solution).
    for seed in (1, 2):
        sc = make_scene(seed, P=6, seconds=3.0, symmetric=True, flip_rate=0.1)
        ests = run(CameraMatcher("cam0"), sc)
        s = score(sc, ests)
        assert s["false"] <= 0.005
        assert s["acc"] >= 0.85  # flipped detections (10%) may go unmatched: gated, not mismatched
        assert s["rot"] < 1.0 and s["cen"] < 0.2


def test_synchronised_crowd():
    # 10 people doing the same motion in the same direction: body pose alone is ambiguous, key
    # points decide. Seeds 0-4: 100%, rotation 0.16-0.21 deg.
    sc = make_scene(5, P=10, seconds=3.0, sync=True)
    ests = run(CameraMatcher("cam0"), sc)
    s = score(sc, ests)
    assert s["acc"] >= 0.97 and s["false"] <= 0.005


def test_lost_and_reacquired():
    # everyone leaves the view for 2 s (1.5-3.5 s): the camera is reported lost (no pose) and is
    # re-acquired within 1 s after people reappear (seen: ~0.1 s).
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    ests = run(CameraMatcher("cam0"), sc)
    t_true = np.array([e.t for e in ests]) + sc.offset
    st = np.array([e.status for e in ests])
    assert "lost" in st[(t_true > 1.5) & (t_true < 3.5)]
    assert all(e.R_cam_from_world is None for e, s in zip(ests, st) if s in ("lost", "searching"))
    after = np.flatnonzero((t_true >= 3.5) & (st == "ok"))
    assert len(after) and t_true[after[0]] - 3.5 < 1.0
    late = [e for e, tt in zip(ests, t_true) if tt > 4.5]
    assert all(e.status == "ok" for e in late)
    s = score(sc, ests)
    assert s["false"] <= 0.005


def test_bad_input_never_raises():
    m = CameraMatcher("cam0")
    W, H = 640, 480
    K = np.array([[700.0, 0, 320], [0, 700, 240], [0, 0, 1]])
    empty = CameraKeypoints("cam0", 0.0, 0, (W, H), np.zeros((0, 17, 2)), np.zeros((0, 17)), K=K)
    # no LiDAR yet
    e = m.process(empty)
    assert e.status == "no_solution" and e.R_cam_from_world is None and len(e.matches) == 0
    sc = make_scene(0, P=3, seconds=1.0)
    for f in sc.lidar:
        m.add_lidar(f)
    # empty frame, all-NaN keypoints, 3 keypoints only (PnP needs 6)
    nan = CameraKeypoints("cam0", 0.1, 1, (W, H), np.full((2, 17, 2), np.nan), np.zeros((2, 17)), K=K)
    kp = np.full((1, 17, 2), np.nan)
    kp[0, :3] = [[100, 100], [120, 100], [110, 130]]
    sc3 = np.zeros((1, 17))
    sc3[0, :3] = 0.9
    few = CameraKeypoints("cam0", 0.2, 2, (W, H), kp, sc3, K=K)
    for fr in (empty, nan, few):
        e = m.process(fr)
        assert e.R_cam_from_world is None and len(e.matches) == 0
        assert e.status in ("no_solution", "searching")
    # an empty LiDAR frame and a LiDAR frame going back in time are ignored
    m.add_lidar(LidarPersons("lidar0", 0.05, 99, np.zeros(0, np.int64), np.zeros((0, 24, 3)), np.zeros((0, 24)),
                             np.zeros((0, 3))))
    # a camera seeing nobody the LiDAR knows (random far-away skeletons) never gets a pose
    rng = np.random.default_rng(0)
    junk = CameraKeypoints("cam0", 0.3, 3, (W, H), rng.uniform(0, 50, (2, 17, 2)), np.full((2, 17), 0.9), K=K)
    for _ in range(3):
        e = m.process(junk)
    assert e.status in ("no_solution", "searching")


def _finished_refit(result):
    """A refit's step generator that is already done: it returns ``result`` at its first step."""
    return result
    yield  # noqa: B901 -- a generator that returns at once


def test_a_refit_whose_focal_length_explains_fewer_people_is_not_taken():
    # 8 people, no K (seed 2 of test_focal_length_estimated_without_K: the estimate ends 0.2-0.5 % off). Once
    # tracked, a refit answering a focal length 40 % short (a wrong focal length fitted the window's pooled pairs:
    # per-frame poses absorb much of a focal error; seen on a wide train scene's hand-held camera, which then lost
    # half of the 14 people in view and ran 7 m off) is not taken: on the next frame it explains fewer of the people
    # in view than the focal length in use. A refit answering the true focal length is taken.
    from freecap_core.matching.clock_offset_focal import Refit
    from freecap_core.matching.types import RefitResult

    sc = make_scene(2, P=8, seconds=3.0, report_K=False)
    f_true = sc.K[0, 0]
    m = CameraMatcher("cam0")
    frames = iter(sc.iter_frames())

    def next_estimate():
        for f in frames:
            if isinstance(f, LidarPersons):
                m.add_lidar(f)
                continue
            return m.process(f)

    e = next_estimate()
    while not (e.t > 2.0 and e.status in ("ok", "ambiguous") and m.calibration.running is None):
        e = next_estimate()
    f_before = m.state.focal_px
    assert abs(f_before / f_true - 1) < 0.03
    calib = m.calibration
    for focal, taken in ((0.6 * f_before, False), (f_true, True)):
        calib.running = Refit(_finished_refit(RefitResult(calib.offset, focal, True, None, None)), coarse=False,
                              slot=100)
        rejected = calib.rejected
        e = next_estimate()
        assert calib.running is None
        if taken:
            # taken (the static pool's focal length stands where it agrees: the refit then moves the offset only)
            assert calib.rejected == rejected and abs(m.state.focal_px / f_true - 1) < 0.03
        else:
            # the focal length in use stands (the static pool's fit of this frame may move it a little)
            assert calib.rejected == rejected + 1 and abs(m.state.focal_px / f_before - 1) < 0.01
            assert len(e.matches) >= 6 and e.R_cam_from_world is not None


def test_a_pose_that_explains_at_most_half_the_people_in_view_is_not_reported_ok():
    # a static camera with K tracks 6 people; one frame arrives with 7 more people-shaped detections that no LiDAR
    # person explains (its own 6 shifted 400 px sideways, plus one copy): the tracked pose matches at most 6 of its 13
    # usable detections, the frame on which the guard looks for another pose (wide train seed 22's hand-held camera:
    # a pose slid onto the neighbours in a crowd matched 4-7 of 10-16 detections, all wrong, at 21-32 px, with the
    # filter's covariance still narrow, and said `ok`). It says `ambiguous`, its pose stands, and the next plain frame
    # is `ok` again
    sc = make_scene(0, P=6, seconds=2.0)
    m = CameraMatcher("cam0")
    n_cam, doctored, after = 0, None, None
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        n_cam += 1
        if n_cam == 45:  # 1.5 s: tracked, the focal length given
            W = f.image_size[0]
            shifted = f.keypoints.copy()
            shifted[..., 0] = (shifted[..., 0] + 400.0) % W
            kp = np.concatenate([f.keypoints, shifted, shifted[:1] + [0.0, 40.0]])
            sc_ = np.concatenate([f.scores, f.scores, f.scores[:1]])
            doctored = m.process(CameraKeypoints(f.camera_id, f.t, f.seq, f.image_size, kp, sc_, K=f.K))
            continue
        e = m.process(f)
        if n_cam == 44:
            last = e
        if n_cam == 46:
            after = e
            break
    assert last.status == "ok" and len(last.matches) == 6
    assert doctored.status == "ambiguous" and doctored.R_cam_from_world is not None
    assert len(doctored.matches) <= 6 and all(d < 6 for _, d in doctored.matches)  # only its own people
    dR = doctored.R_cam_from_world @ last.R_cam_from_world.T
    assert np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))) < 0.5  # the pose stands
    assert after.status == "ok"


def test_the_focal_doubt_test_is_counted_in_the_calls_search_work():
    # a camera without K: until its focal length is pinned, every tracked frame with matches refits its pose at both
    # ends of the focal interval and re-assigns three times (focal_doubt.py); that work is counted in the call's
    # search units (a tracked call without a search otherwise counts none), the same on a second run of the stream
    sc = make_scene(2, P=8, seconds=2.0, report_K=False)
    per_test = focal_robust_units(1, 1)
    runs = []
    for _ in range(2):
        m = CameraMatcher("cam0")
        units, doubted = [], 0
        for f in sc.iter_frames():
            if isinstance(f, LidarPersons):
                m.add_lidar(f)
                continue
            before = m.state.acquisitions
            e = m.process(f)
            units.append(m.state.search_units_last)
            unpinned = not np.isfinite(e.focal_sigma_px) or e.focal_sigma_px > FOCAL_REL_SIGMA * e.K[0, 0]
            if m.state.acquisitions == before and e.status in ("ok", "ambiguous") and len(e.matches) and unpinned:
                doubted += 1
                assert m.state.search_units_last >= per_test, (f.seq, m.state)
        runs.append(units)
        assert doubted > 0
    assert runs[0] == runs[1]
