"""The matcher is deterministic: work is sliced by counted steps, never by the clock, so the same stream gives
bit-identical estimates on an idle and on a loaded machine."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
from fixtures.matching_scenes import make_scene, run

from freecap_core.frames import LidarPersons
from freecap_core.matching import CameraMatcher, MatchingConfig, RefitConfig


def _fields(e):
    return (e.status, e.matches.tolist(), e.match_confidence.tolist(), e.cam_track_ids.tolist(),
            None if e.R_cam_from_world is None else e.R_cam_from_world.tobytes(),
            None if e.t_cam_from_world is None else e.t_cam_from_world.tobytes(),
            e.K.tobytes(), e.clock_offset_s, e.reproj_err_px, e.inliers)


def test_same_stream_twice_under_load_is_bit_identical():
    # a moving camera without K and a clock offset: sliced refits (4 steps per call, early ones too) run over
    # many frames, so any wall-clock decision would show. Second run with a CPU hog beside it.
    sc = make_scene(2, P=4, seconds=2.5, moving=True, offset=-0.08, report_K=False)
    cfg = MatchingConfig(refit_steps_per_frame=4, refit=RefitConfig(early_steps_per_frame=4))
    a = run(CameraMatcher("cam0", cfg), sc)
    hog = subprocess.Popen([sys.executable, "-c", "while True: pass"])
    try:
        m = CameraMatcher("cam0", cfg)
        b = run(m, sc)
    finally:
        hog.kill()
        hog.wait()
    assert m.state.refit_steps > 50  # refits did run, sliced
    assert len(a) == len(b)
    assert sum(e.status in ("ok", "ambiguous") for e in a) > len(a) // 2
    for ea, eb in zip(a, b):
        assert _fields(ea) == _fields(eb)
    assert np.isfinite(m.clock_offset_s)


def test_an_estimate_does_not_wait_for_its_refit_slice_and_deferring_it_changes_nothing():
    # process() = estimate() + finish(): a live caller publishes the estimate before the frame's refit slice. Whether
    # finish() is called right after each estimate (then the estimate calls do no refit step), in pieces of 3 refit
    # steps, never (the next estimate does it, LiDAR frames coming in between), or only on every third frame, the
    # estimates are bit-identical to process()'s.
    sc = make_scene(2, P=4, seconds=2.5, moving=True, offset=-0.08, report_K=False)
    cfg = MatchingConfig(refit_steps_per_frame=4, refit=RefitConfig(early_steps_per_frame=4))
    a = run(CameraMatcher("cam0", cfg), sc)
    for finish_every, chunk in ((1, None), (3, None), (None, None), (1, 3)):
        m = CameraMatcher("cam0", cfg)
        b, steps_in_estimates, pending, lidar_while_pending = [], 0, 0, 0
        for f in sc.iter_frames():
            if isinstance(f, LidarPersons):
                lidar_while_pending += m.pending  # the deferred work keeps the LiDAR history its frame saw
                m.add_lidar(f)
                continue
            before = m.state.refit_steps
            b.append(m.estimate(f))
            steps_in_estimates += m.state.refit_steps - before
            pending += m.pending
            if finish_every is not None and len(b) % finish_every == 0:
                while not m.finish(chunk):  # in pieces of `chunk` refit steps (None: at once)
                    assert m.pending
                assert not m.pending
        if finish_every == 1:
            assert steps_in_estimates == 0  # every refit step ran in finish(), after its estimate
        assert pending > 10 and m.state.refit_steps > 50  # sliced refits did run, deferred
        if finish_every is None:
            assert lidar_while_pending > 10
        assert len(a) == len(b)
        for ea, eb in zip(a, b):
            assert _fields(ea) == _fields(eb)


def test_a_refit_answer_taken_after_later_lidar_frames_is_the_one_process_takes():
    # LiDAR at 20 Hz, the camera at 10 fps: LiDAR frames come between each estimate and the next, so a refit that ends
    # in the deferred work is taken on the LiDAR history its frame saw (a snapshot), not the newer one: the same
    # estimates as process(), where it ends before those LiDAR frames come.
    sc = make_scene(2, P=4, seconds=4.0, lidar_hz=20.0, fps=10.0, moving=True, offset=-0.08, report_K=False)
    a = run(CameraMatcher("cam0", MatchingConfig()), sc)
    m = CameraMatcher("cam0", MatchingConfig())
    b, taken_late, lidar_since = [], 0, False
    for f in sc.iter_frames():
        if isinstance(f, LidarPersons):
            lidar_since |= m.pending
            m.add_lidar(f)
            continue
        e = m.estimate(f)  # the last frame's deferred work first, then this frame's
        taken_late += lidar_since and bool(b) and e.clock_offset_s != b[-1].clock_offset_s
        b.append(e)
        lidar_since = False
    assert taken_late >= 2  # refits ended in deferred work that LiDAR frames had come after
    assert len(a) == len(b)
    for ea, eb in zip(a, b):
        assert _fields(ea) == _fields(eb)
