"""A camera whose clock is beyond the matcher's offset search says so (status ``clock_out_of_range``)."""

from __future__ import annotations

import dataclasses

import numpy as np
from fixtures.matching_scenes import make_scene, run

from freecap_core.frames import LidarPersons
from freecap_core.matching import CameraMatcher
from freecap_core.matching.clock_range import ClockRangeCheck


def test_arrival_residual_out_of_range_and_in_range():
    chk = ClockRangeCheck(0.3)
    assert chk.verdict(offset_s=0.0, offset_calibrated=False, offset_info=0.0).basis == "none"
    for i in range(20):  # camera stamps 5 s ahead of the LiDAR, LiDAR at 10 Hz: residual -5 s +- one period
        t = 100.0 + i / 30
        chk.observe(t + 5.0, np.floor(t * 10) / 10)
    v = chk.verdict(offset_s=0.0, offset_calibrated=False, offset_info=0.0)
    assert not v.in_range and v.basis == "arrival" and abs(v.residual_s + 5.0) < 0.1 and v.sigma_s < 0.1
    chk.reset()
    for i in range(20):  # the camera's 2D model 0.4 s slower than the LiDAR pipeline: a delay, not a clock error
        t = 100.0 + i / 30
        chk.observe(t, np.floor((t + 0.4) * 10) / 10)
    assert chk.verdict(offset_s=0.0, offset_calibrated=False, offset_info=0.0).in_range
    # a refit's offset replaces the arrival residual; on the search's bound it is out of range
    v = chk.verdict(offset_s=0.298, offset_calibrated=True, offset_info=1e4)
    assert not v.in_range and v.basis == "offset_at_bound" and v.residual_s == 0.298 and abs(v.sigma_s - 0.01) < 1e-9
    assert chk.verdict(offset_s=0.2, offset_calibrated=True, offset_info=1e4).in_range
    # an arrival residual out of range outweighs a refit's offset inside it (a match at the wrong instant)
    chk.reset()
    for i in range(20):
        chk.observe(100.0 + i / 30 - 3.0, np.floor((100.0 + i / 30) * 10) / 10)  # camera 3 s behind
    v = chk.verdict(offset_s=0.0, offset_calibrated=True, offset_info=1e4)
    assert not v.in_range and v.basis == "arrival" and abs(v.residual_s - 3.0) < 0.1


def test_matcher_reports_a_clock_beyond_its_search_instead_of_searching_forever():
    # 5 people, camera clock 5 s behind (+5) / 3 s ahead (-3) of the LiDAR's: never matched, and every frame
    # from the 10th on says why, with the residual within one LiDAR period (0.1 s) of the truth
    sc = make_scene(0, P=5, seconds=2.0)
    for offset in (5.0, -3.0):
        m, ests = CameraMatcher("cam0"), []
        for f in sc.iter_frames():  # in true time order; the camera stamps t_lidar - offset
            if isinstance(f, LidarPersons):
                m.add_lidar(f)
            else:
                ests.append(m.process(dataclasses.replace(f, t=f.t - offset)))
        assert not any(e.has_pose for e in ests)
        late = ests[12:]
        assert all(e.status == "clock_out_of_range" and not e.clock_in_range for e in late), {e.status for e in late}
        assert all(abs(e.clock_residual_s - offset) < 0.1 and e.clock_residual_sigma_s < 0.1 for e in late)


def test_matched_camera_reports_its_offset_in_range():
    sc = make_scene(1, P=5, seconds=2.5, offset=0.18)
    ests = run(CameraMatcher("cam0"), sc)
    assert ests[-1].status == "ok" and ests[-1].clock_in_range
    assert abs(ests[-1].clock_residual_s - 0.18) < 1 / 30  # the refit's offset (test_matcher: within a frame)
    assert not any(e.status == "clock_out_of_range" for e in ests)
