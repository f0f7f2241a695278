"""Clock offset and focal length refits: time slicing, priors, the focal walk, the offset jump check."""

from __future__ import annotations

import math

import numpy as np
import pytest
from fixtures.matching_scenes import (
    LidarPersons,
    benchmark_scene,
    make_scene,
    no_k_scene_seed1,
    run,
    score,
    stream_camera,
)

from freecap_core.errors import ShapeError
from freecap_core.matching import CameraMatcher, FilterConfig, MatchingConfig, RefitConfig, SearchConfig
from freecap_core.matching.clock_offset_focal import calibrate_steps, calibration_records
from freecap_core.timesync import run_steps


def test_refits_are_time_sliced_and_still_recover_offset_and_focal():
    # the orbiting no-K camera of test_moving_camera_is_tracked (offset -120 ms), 5 s, 10 refit steps per
    # process() call (a refit step is ~0.2-0.6 ms of LM here). The coarse refit at acquisition runs to
    # completion by design (tracking needs its answer): that frame is excluded; so would the early refits
    # within 40 tracked frames of it by default (refit.early_frames), here sliced too. Every later refit must be
    # spread over several frames with <= 10 steps per call, and the offset / focal length still recovered:
    # seeds 3/4/5 gave offset errors 1-4 ms and focal errors 0.1-0.4% sliced, the same as blocking refits
    # (steps 0); bounds: one camera frame (33 ms) and 3% (the targets), and sliced within 10 ms /
    # 1% of blocking.
    sc = make_scene(3, P=8, seconds=5.0, moving=True, offset=-0.12, report_K=False)
    m = CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=10, refit=RefitConfig(early_frames=0)))
    steps, running, acq = [], [], []
    ests = []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        a0 = m.state.acquisitions
        ests.append(m.process(f))
        st = m.state
        steps.append(st.refit_steps_last)
        running.append(st.refit_running)
        acq.append(st.acquisitions != a0)
    steps, running, acq = np.array(steps), np.array(running), np.array(acq)
    assert m.state.refits >= 4  # acquisition + tracked refits at 10, 20, 40 (coarse), ... tracked frames
    assert steps[~acq].max() <= 10 and steps[~acq].sum() > 200
    # refits span frames: the longest run of frames with a refit in progress is well over one frame
    longest = max(len(r) for r in "".join("1" if v else "0" for v in running).split("0"))
    assert longest >= 10
    f_true = sc.K[0, 0]
    assert abs(m.clock_offset_s + 0.12) < 1 / 30
    assert abs(m.state.focal_px - f_true) / f_true < 0.03
    s = score(sc, ests)
    assert s["acc"] >= 0.98 and s["false"] <= 0.005 and s["rot"] < 1.0
    # blocking refits on the same scene: the same answers within 10 ms / 1%
    mb = CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=0))
    run(mb, sc)
    assert abs(mb.clock_offset_s - m.clock_offset_s) < 0.01
    assert abs(mb.state.focal_px - m.state.focal_px) / f_true < 0.01
    # the default: every refit sliced, the acquisition's and the early ones too (no stall): at most 10 steps in
    # any process() call, and the work still done
    md = CameraMatcher("cam0", MatchingConfig())
    late = []
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            md.add_lidar(f)
            continue
        md.process(f)
        late.append(md.state.refit_steps_last)
    assert max(late) <= 10 and sum(late) > 100


def test_blocking_refits_and_cancelled_refits():
    # budget 0: every refit runs in the frame that starts it (nothing left running after any call); a
    # refit in progress is dropped by reset() and when the camera is lost (the blackout of
    # test_lost_and_reacquired, 1.5-3.5 s), and tracking after re-acquisition refits again.
    sc = make_scene(6, P=5, seconds=5.0, blackout=(1.5, 3.5))
    mb = CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=0))
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            mb.add_lidar(f)
        else:
            mb.process(f)
            assert not mb.state.refit_running
    assert mb.state.refits >= 4
    # 2 steps per call: refits run for many frames
    m = CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=2, refit=RefitConfig(early_frames=0)))
    seen_running = lost_running = False
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        e = m.process(f)
        seen_running |= m.state.refit_running
        if e.status == "lost":
            lost_running |= m.state.refit_running
    assert seen_running and not lost_running
    assert m.state.status == "ok" and m.state.acquisitions >= 2
    # reset() while a refit runs: dropped; the matcher then acquires again from scratch
    m = CameraMatcher("cam0", MatchingConfig(refit_steps_per_frame=2, refit=RefitConfig(early_frames=0)))
    was_reset = False
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        m.process(f)
        if m.state.refit_running and not was_reset:
            m.reset()
            was_reset = True
            assert not m.state.refit_running and m.state.refit_steps == 0 and m.state.acquisitions == 0
    assert was_reset and m.state.status == "ok" and m.state.acquisitions >= 1


def test_refit_budget_validation():
    with pytest.raises(ShapeError):
        MatchingConfig(refit_steps_per_frame=-1)
    with pytest.raises(ShapeError):
        MatchingConfig(refit_steps_per_frame=2.5)
    assert MatchingConfig(refit_steps_per_frame=None).refit_steps_per_frame is None


def test_focal_refit_walks_past_its_local_window():
    # The benchmark's no_K scene, seed 1: the static camera (no K, true f = 0.6 x 1280 px, the guess
    # sqrt(w^2 + h^2) 1.67x that) is acquired 60-69 % off. Each later refit searches +-16 % around the
    # estimate, so without walking on (focal_walk_steps=0) the estimate only creeps down: 40 % off at 3 s,
    # 20.7 % at the end of the 8 s. Walking on downhill from a bound of the window (the refits from 80
    # tracked frames on) gives 18 % at 3 s and 0.5 % from 5.5 s on. Bound: 3 % (the focal target).
    # (The matcher's own acquisition focal search now fixes this camera at once, so the walk is checked on the
    # refit itself: the camera's window after 3 s, its refit started 60 % long, with and without the walk.)
    sc = no_k_scene_seed1()
    f_true = sc.ground_truth.cameras["static_noK"].K[0, 0]
    last = []
    m = stream_camera(sc, "static_noK", MatchingConfig(refit_steps_per_frame=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    K = m.intrinsics_for(frame).copy()
    K[0, 0] = K[1, 1] = 1.6 * f_true
    recs = calibration_records(m.window, m.clock_offset_s + 0.05, m.lidar_buffer, RefitConfig().frames)
    lidar = m.lidar_buffer.snapshot()
    f0 = math.hypot(*frame.image_size)
    out = {}
    for walk in (False, True):
        res = run_steps(calibrate_steps(recs, lidar, K, m.clock_offset_s, f0, True, False, False, RefitConfig(),
                                        walk=walk))
        out[walk] = res.focal_px / f_true - 1
    assert out[False] > 0.3  # a local search moves by at most +-16 %
    assert abs(out[True]) < 0.03


def test_focal_prior_holds_a_poorly_observed_focal_length():
    # ten_people_4cams seed 9, "cam1": a camera without K following one person at 5 m, seeing 2-3 people. Its
    # per-window focal objective is nearly flat (even with the true matches and clock: 1-2 % of cost between the
    # truth and +20 %), and at 2.8 s the walking refit followed it from +13.5 % to +106 %. Fusing the refits'
    # focal lengths (each weighted by its window's curvature) keeps it within the earlier windows' evidence.
    # (Acquisition retries off: with them this seed acquires later, on a path where the prior is not tested;
    # the extrapolation weighting too: with it the walk without the prior stops at +40 %; and the sliced search:
    # acquiring a few frames later puts this seed on another path too.)
    from freecap_core.synthetic import build_scene, preset_config

    sc = build_scene(preset_config("ten_people_4cams", 8.0), seed=9, seconds=8.0)
    ct = sc.ground_truth.cameras["cam1"]
    assert not ct.reports_K
    # (Without the prior this camera reached +106 %: see docs/experiments/matching-2026-12.md.)
    m = stream_camera(sc, "cam1", MatchingConfig(refit_steps_per_frame=0, search=SearchConfig(acquire_retries=0, steps_per_frame=0),
                                                 filter=FilterConfig(extrapolation_tau_s=0.0)), 3.2)
    g, info = m.calibration.focal_prior
    assert abs(math.exp(g) - m.state.focal_px) < 1e-6 * m.state.focal_px and 20.0 < info < 1e4
    assert abs(m.state.focal_px / ct.K[0, 0] - 1) < 0.3  # with it: +23.5 %


def test_focal_prior_penalty_and_information():
    # the refit's focal search minimises its window's objective plus the prior; a strong prior at a wrong focal
    # length keeps the answer there, no prior lets it reach the truth; the returned information adds the
    # window's (chi^2 curvature) to the prior's, and a refit moving by more than the prior's reach keeps none
    sc = no_k_scene_seed1()
    ct = sc.ground_truth.cameras["static_noK"]
    last = []
    m = stream_camera(sc, "static_noK", MatchingConfig(refit_steps_per_frame=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    K = m.intrinsics_for(frame)
    f_true = float(ct.K[0, 0])
    recs = calibration_records(m.window, m.clock_offset_s + 0.05, m.lidar_buffer, RefitConfig().frames)
    lidar = m.lidar_buffer.snapshot()
    f0 = math.hypot(*frame.image_size)

    def refit(prior):
        steps = calibrate_steps(recs, lidar, K, m.clock_offset_s, f0, True, False, False, RefitConfig(), focal_prior=prior)
        return run_steps(steps)

    _, f_free, _, info_free, _, per_unit = refit((math.log(f_true * 1.08), 0.0))
    assert abs(f_free / f_true - 1) < 0.05
    # no prior information: the 8 % move is beyond focal_prior_settle, so nothing is kept
    assert info_free[1] == 0.0
    # the information counts joints; the reported uncertainty one unit per (record, person): up to the 15 PCM joints
    # of a person per unit, at least the 6 that PnP needs of a pair
    assert 6.0 <= per_unit <= 15.0
    _, f_held, _, info_held, *_ = refit((math.log(f_true * 1.08), 1e6))
    assert abs(f_held / (f_true * 1.08) - 1) < 0.01
    assert info_held[1] > 1e6


def test_offset_prior_penalty_and_information():
    # the local offset search minimises its window's objective plus the fused offset; a strong prior 25 ms off
    # holds the answer there, a weak one lets the window reach the truth (a static camera with K, true offset
    # +250 ms); the returned information adds the window's chi^2 curvature, and a far move keeps none
    sc = benchmark_scene("offset", 0)[0]
    ct = sc.ground_truth.cameras["static_p250"]
    assert ct.reports_K and ct.clock_offset_s == 0.25
    last = []
    m = stream_camera(sc, "static_p250", MatchingConfig(refit_steps_per_frame=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    K = m.intrinsics_for(frame)
    recs = calibration_records(m.window, m.clock_offset_s + 0.05, m.lidar_buffer, RefitConfig().frames)
    lidar = m.lidar_buffer.snapshot()
    f0 = math.hypot(*frame.image_size)
    joint = m.static_pose if m.is_static else None

    def refit(prior, start):
        steps = calibrate_steps(recs, lidar, K, start, f0, False, True, False, RefitConfig(), joint=joint,
                                offset_prior=prior)
        return run_steps(steps)

    off_free, _, _, _, info_free, _ = refit((0.25, 1e-9), 0.25)
    assert abs(off_free - 0.25) < 0.015  # 10 ms here: the window's noise is correlated over frames
    assert info_free[1] > 1e3  # the window's information: a standard deviation of a few ms (1 / sqrt(info))
    off_held, _, _, _, info_held, _ = refit((0.275, 1e9), 0.275)
    assert abs(off_held - 0.275) < 0.002 and info_held[1] > 1e9
    # a prior whose reach (2 sigma, at least 20 ms) the window's minimum falls outside of (the local search spans
    # +-40 ms around the current offset): no information is kept
    off_far, _, _, _, info_far, _ = refit((0.35, 1e4), 0.25)
    assert abs(off_far - 0.35) > 0.05 and info_far == (off_far, 0.0)


def test_a_coarse_re_search_keeps_a_calibrated_offset_against_a_barely_better_alias():
    # people2 seed 11, the static camera (clock offset 0): the re-search of the whole offset range 40 tracked
    # frames after the acquisition found +267 ms, 0.1 % cheaper than the best offset near the current +15 ms
    # (the true offset's cost is 0.8 % higher than both: two walking people's gait makes near-equal aliases).
    # The far minimum now has to be 10 % cheaper; it is not, and the offset stays near the truth.
    # (Without the check the offset went to +267 ms: see docs/experiments/matching-2026-12.md.)
    sc = benchmark_scene("people2", 11)[0]
    ct = sc.ground_truth.cameras["static0"]
    m = stream_camera(sc, "static0", MatchingConfig(refit_steps_per_frame=0), 2.0)
    assert abs(m.state.clock_offset_s - ct.clock_offset_s) < 0.05


def test_frames_past_the_newest_lidar_sweep_count_less():
    # LiDAR sweeps at 0.0 and 0.1 s: a camera frame between them is interpolated (factor 1); one 50 ms past
    # the newest sweep (camera clock + the estimated offset) has its pose variance doubled at tau = 50 ms
    m = CameraMatcher("cam0", MatchingConfig(filter=FilterConfig(extrapolation_tau_s=0.05)))
    assert m.calibration.extrapolation_inflation(0.2, 0.05) == 1.0  # no LiDAR yet
    J = np.zeros((1, 24, 3)) + np.array([5.0, 0.0, 1.0])
    for k, t in enumerate((0.0, 0.1)):
        m.add_lidar(LidarPersons("lidar0", t, k, np.array([1], np.int64), J, np.ones((1, 24)), J.mean(1)))
    assert m.calibration.extrapolation_inflation(0.05, 0.05) == 1.0
    assert m.calibration.extrapolation_inflation(0.15, 0.05) == pytest.approx(2.0)
    m.calibration.offset = 0.03  # the camera clock runs 30 ms behind the LiDAR's
    assert m.calibration.extrapolation_inflation(0.12, 0.05) == pytest.approx(2.0)
    with pytest.raises(ShapeError):
        FilterConfig(extrapolation_tau_s=-0.01)


def _acquisition_to_calibrated_offset(sc, stride: int, config: MatchingConfig):
    """Every ``stride``-th camera frame of ``sc`` through one matcher -> (camera s from the acquisition to the frame
    whose clock offset is a refit's, that offset s, refit steps done), None if it never is."""
    m = CameraMatcher("cam0", config)
    t_acq = None
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            m.add_lidar(f)
            continue
        if f.seq % stride:
            continue
        m.process(f)
        if t_acq is None and m.state.acquisitions:
            t_acq = f.t
        if m.calibration.o_calibrated:
            return f.t - t_acq, m.clock_offset_s, m.state.refit_steps
    return None


@pytest.mark.parametrize("seed", [0, 1, 2, 3])
def test_a_10_fps_camera_settles_its_clock_offset_in_the_same_camera_seconds_as_a_30_fps_one(seed):
    # the refits are budgeted per second of camera time (refit_reference_fps = 30): the same scene's camera at 30 fps
    # and at 10 fps (every 3rd frame), clock 0.15 s behind; from the acquisition to the first frame under the
    # acquisition refit's offset. Seeds 0-3: 30 fps 0.30-0.47 s, 10 fps 0.3-0.5 s (30 steps a frame); per frame
    # (refit_reference_fps = 0, the old rule: 10 steps a frame at any rate) the 10 fps camera took 0.9-1.3 s.
    sc = make_scene(seed, P=5, seconds=4.0, offset=0.15)
    dt30, off30, _ = _acquisition_to_calibrated_offset(sc, 1, MatchingConfig())
    dt10, off10, steps10 = _acquisition_to_calibrated_offset(sc, 3, MatchingConfig())
    assert abs(off30 - 0.15) < 1 / 30 and abs(off10 - 0.15) < 1 / 30
    assert dt10 <= dt30 + 0.1 + 1e-9  # within one 10 fps frame
    old10, old_off10, old_steps10 = _acquisition_to_calibrated_offset(sc, 3, MatchingConfig(refit_reference_fps=0))
    assert old10 >= dt30 + 0.4  # the mechanism: per frame, a 10 fps camera needs 3x the camera time
    assert old_off10 == off10 and old_steps10 == steps10  # the same refit, only sliced differently
    # deterministic: counted work and the frames' own timestamps
    assert _acquisition_to_calibrated_offset(sc, 3, MatchingConfig()) == (dt10, off10, steps10)


def test_refit_slices_scale_with_the_camera_frame_interval():
    from freecap_core.matching.clock_offset_focal import MAX_SLICE_SCALE, Calibration
    from freecap_core.timesync import LidarBuffer

    def slices(fps, config=None, n=12, steps=10):
        c = Calibration(config or MatchingConfig(), LidarBuffer())
        out = [c.slice_steps(steps)]  # no interval known yet: the per-frame budget
        for k in range(n):
            c.begin_frame(100.0 + k / fps)
        return out + [c.slice_steps(steps)]

    assert slices(30.0) == [10, 10]
    assert slices(10.0) == [10, 30]
    assert slices(25.0) == [10, 12] and slices(60.0) == [10, 5]
    assert slices(1.0) == [10, int(10 * MAX_SLICE_SCALE)]  # one call stays bounded
    assert slices(10.0, MatchingConfig(refit_reference_fps=0)) == [10, 10]  # per frame, the old rule
    assert slices(10.0, steps=0) == [0, 0] and slices(10.0, steps=None) == [None, None]  # blocking stays blocking
    # one long gap (a dropped frame, a pause) does not move the median interval; a clock jump back is no interval
    c = Calibration(MatchingConfig(), LidarBuffer())
    for t in (0.0, 0.1, 0.2, 0.3, 2.3, 2.4, 2.5, 1.0, 1.1, 1.2):
        c.begin_frame(t)
    assert c.frame_interval() == pytest.approx(0.1) and c.slice_steps(10) == 30
    with pytest.raises(ShapeError):
        MatchingConfig(refit_reference_fps=-1.0)


def test_a_coarse_refit_of_a_calibrated_focal_length_recovers_a_far_offset_on_a_subsampled_grid():
    # issue 18 (train wide18: an offset left 112 ms off biased the focal length by 4-13 %): the coarse refit of a
    # camera without K whose focal length is calibrated searches the offset first -- its grid on every
    # COARSE_GRID_STRIDE-th record, the Brent search in the best cell on all of them -- then the focal length at the
    # new offset. Started 110 ms off and 4 % off, it recovers both (-0.8 ms, -0.8 %) in 505 steps instead of 795.
    from freecap_core.matching import clock_offset_focal as cof

    sc = no_k_scene_seed1()
    ct = sc.ground_truth.cameras["orbit_noK"]
    last = []
    m = stream_camera(sc, "orbit_noK", MatchingConfig(refit_steps_per_frame=0), 3.0, lambda f, est: last.append(f))
    frame = last[-1]
    cfg = RefitConfig()
    K = np.array(m.intrinsics_for(frame), float)
    f_true = float(ct.K[0, 0])
    K[0, 0] = K[1, 1] = f_true * 1.04
    recs = calibration_records(m.window, cfg.max_offset_s, m.lidar_buffer, cfg.frames)
    assert len(recs) == cfg.frames
    lidar = m.lidar_buffer.snapshot()
    f0 = math.hypot(*frame.image_size)
    start = float(ct.clock_offset_s) + 0.11
    gen = calibrate_steps(recs, lidar, K, start, f0, True, True, True, cfg, focal_grid=False, offset_known=True)
    steps = 0
    try:
        while True:
            next(gen)
            steps += 1
    except StopIteration as stop:
        off, f, *_ = stop.value
    assert abs(off - ct.clock_offset_s) < 0.015
    assert abs(f / f_true - 1) < 0.02
    # counted work (deterministic): 505 steps; the old order (focal first, the grid on all 15 records) took 795
    assert steps <= 600
    assert len(recs[::cof.COARSE_GRID_STRIDE]) >= 3  # the grid's records


def test_refit_records_stay_within_the_refit_window_s_camera_time():
    # refit.window (90 frames at refit_reference_fps = 3 s) stands for camera time: a 5 fps camera's refit looks back
    # 15 frames; its 90-frame window reached 18 s back, past the matcher's 4 s LiDAR history (every offset uncovered)
    from types import SimpleNamespace

    from freecap_core.timesync import frames_for_camera_time

    window = [SimpleNamespace(t=0.2 * k, match={0: 0}, tids=None, x2=None, w2=None, pose=None) for k in range(90)]
    lidar = SimpleNamespace(t_range=None)
    recs = calibration_records(window, 0.3, lidar, 15, window_s=3.0)
    # the last 3 s hold 16 frames: 15 records (the evidence count) spread over them, none older
    assert len(recs) == 15 and recs[0].t == window[-16].t and recs[-1].t == window[-1].t
    assert calibration_records(window, 0.3, lidar, 15)[0].t == 0.0  # without a span: the whole window
    # the schedule's slots (frames at 30 fps since the acquisition) by camera time, never more frames than the slot
    assert [frames_for_camera_time(s, 0.2, 30.0) for s in (10, 20, 40, 80, 160, 240, 900)] == [2, 3, 7, 13, 27, 40, 150]
    assert [frames_for_camera_time(s, 1 / 30, 30.0) for s in (10, 20, 40, 240, 900)] == [10, 20, 40, 240, 900]
    assert frames_for_camera_time(10, 1 / 60, 30.0) == 10 and frames_for_camera_time(10, 0.2, 0) == 10


def _joining_phone(fps: float, join_s: float):
    # the Chromium phone test's camera offline (docs/experiments/acquire_fast_study.py): scene mixed5 seed 0, static
    # cam0 scaled to 640 x 360 px, at most 5 people a frame, every n-th frame of its 30 fps, no K; the 10 Hz LiDAR
    # reaches the matcher 0.3 s before the camera frame of its instant; the camera clock 0.15 s behind
    from freecap_core.frames import CameraKeypoints, LidarPersons
    from freecap_core.synthetic import build_scene

    sc = build_scene("mixed5", seed=0, seconds=30.0)
    truth = sc.ground_truth.cameras["cam0"]
    s = 640 / truth.width
    lidar, cams = [], []
    for f in sc.iter_frames(points=False):
        if isinstance(f, LidarPersons):
            lidar.append(f)
        elif isinstance(f, CameraKeypoints) and f.camera_id == "cam0":
            cams.append(f)
    stride = int(round(30.0 / fps))
    m = CameraMatcher("cam0", MatchingConfig())
    li, out = 0, []
    for k in range(0, len(cams), stride):
        t_l = float(truth.t_lidar[k])
        if t_l < join_s:
            continue
        pid = truth.detection_persons(k)
        keep = np.argsort(pid < 0, kind="stable")[:5]
        keep = keep[np.isfinite(cams[k].keypoints[keep]).all(axis=2).sum(axis=1) >= 2]
        while li < len(lidar) and lidar[li].t <= t_l + 0.3:
            m.add_lidar(lidar[li])
            li += 1
        fr = CameraKeypoints("cam0", t_l - 0.15, len(out), (640, 360), (cams[k].keypoints[keep] + 0.5) * s - 0.5,
                             cams[k].scores[keep], K=None)
        out.append((m.process(fr), pid[keep]))
        if len(out) == 60:
            break
    return out, float(truth.K[0, 0]) * s


@pytest.mark.parametrize("join_s", [0.0, 7.0])
def test_a_5_fps_camera_without_k_is_ok_within_50_frames_with_its_focal_length_within_its_2_sigma(join_s):
    # issue 20: a joining 5 fps phone without K. Its refits ran at tracked frames 10, 20, 40 (slots of a 30 fps
    # camera: 2, 4, 8 s here) over a 90-frame window (18 s, past the 4 s LiDAR history: from the 4th second on no
    # refit found a covered offset and none kept focal information), so the focal length's sigma stayed > 5 %: never
    # ok in 60 frames at either join. By camera time (slots 2, 3, 7, 13 frames; the window 3 s): first ok at 39 / 33.
    out, f_true = _joining_phone(5.0, join_s)
    again, _ = _joining_phone(5.0, join_s)  # deterministic: counted work, the frames' own stamps
    assert [(e.status, e.matches.tolist()) for e, _ in out] == [(e.status, e.matches.tolist()) for e, _ in again]
    first = next((n for n, (e, _) in enumerate(out, 1) if e.status == "ok"), None)
    # (50: the 10 frames after it still within the 60 run; a join's frame moves by 5-15 with any small change)
    assert first is not None and first <= 50, first
    est = out[first - 1][0]
    rel_err = est.K[0, 0] / f_true - 1.0
    sigma = est.focal_sigma_px / est.K[0, 0]
    # pinned (1 sigma <= 5 %), and the error within the 2 sigma it reports: -3.1 % (sigma 4.7 %) / -5.2 % (3.2 %)
    assert sigma <= 0.05 and abs(rel_err) <= 2.0 * sigma, (rel_err, sigma)
    wrong = sum(int(pid[d] != lid) for e, pid in out[first - 1:first + 9] for lid, d in e.matches)
    right = sum(int(pid[d] == lid) for e, pid in out[first - 1:first + 9] for lid, d in e.matches)
    assert wrong == 0 and right >= 20, (wrong, right)  # its first 10 ok frames: no wrong match
