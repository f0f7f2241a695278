"""The camera-view timing policy (ViewSelector) with mock views: no fuser, no bus, no clock."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from freecap_core.view_timing import ViewSelector, sample_quantiles


def view(camera_id: str, t_lidar: float, seq: int = 0):
    """A stand-in of CameraView: what the policy reads is ``estimate.t_lidar``."""
    return SimpleNamespace(camera_id=camera_id, seq=seq, estimate=SimpleNamespace(t_lidar=t_lidar))


def times(views):
    return [(v.camera_id, v.estimate.t_lidar) for v in views]


def test_views_at_take_the_last_before_and_the_first_after_per_camera_in_first_seen_order():
    sel = ViewSelector(history=6, max_wait_s=0.12)
    for t in (0.90, 0.93, 0.96, 0.99, 1.02, 1.05):
        sel.add("cam1", view("cam1", t))
    for t in (0.95, 1.00, 1.10):
        sel.add("cam0", view("cam0", t))
    assert sel.cameras() == ["cam1", "cam0"]
    # t_lidar == t counts as "before" (<=), the first strictly later one as "after"
    assert times(sel.views_at(1.0)) == [("cam1", 0.99), ("cam1", 1.02), ("cam0", 1.00), ("cam0", 1.10)]
    assert times(sel.views_at(2.0)) == [("cam1", 1.05), ("cam0", 1.10)]  # nothing after: only before
    assert times(sel.views_at(0.5)) == [("cam1", 0.90), ("cam0", 0.95)]  # nothing before: only after
    assert times(sel.views_at(1.0, cameras={"cam0"})) == [("cam0", 1.00), ("cam0", 1.10)]


def test_before_and_after_are_the_nearest_in_lidar_time_whatever_the_arrival_order():
    """A camera's clock offset can be re-estimated backwards: the views bracketing t are the nearest on each side by
    their LiDAR time, not the last / first to arrive (before 2026-12-22 this gave 0.99 and 1.04, the stale view)."""
    sel = ViewSelector(history=6, max_wait_s=0.12)
    for t in (0.97, 1.04, 0.99, 1.01):  # the third view's offset moved 50 ms back
        sel.add("cam0", view("cam0", t))
    assert times(sel.views_at(1.0)) == [("cam0", 0.99), ("cam0", 1.01)]
    # of two views of the same LiDAR time (an instant re-estimated), the later arrival
    sel.add("cam0", view("cam0", 0.99, seq=7))
    assert [v.seq for v in sel.views_at(1.0)][0] == 7
    sel.add("cam0", view("cam0", math.nan))  # no LiDAR time: never chosen
    assert times(sel.views_at(1.0)) == [("cam0", 0.99), ("cam0", 1.01)]


def test_a_view_stamped_far_beyond_the_frame_does_not_hide_the_cameras_view_just_after_it():
    """A phone's first frame, stamped on the host clock (1.8e9 s) before the camera ingestor knew the LiDAR's time
    base, stays in the history. It is after every LiDAR time and out of ``max_dt_s``; taken as the first "after" view
    in arrival order it hid the phone's view 48 ms after the frame, whose own before view is 77 ms off: the frame got
    no view of the phone (the joining phones' ``given_not_taken`` with phase +43..+50 ms,
    docs/experiments/phone-take-2026-12-22.md)."""
    sel = ViewSelector(history=64, max_wait_s=0.06, max_dt_s=0.05)
    sel.add("phone-1", view("phone-1", 1.797e9, seq=0))  # on the host clock
    for seq, t in enumerate((0.798, 0.923, 1.048), start=1):  # 8 fps, on the LiDAR's time base
        sel.add("phone-1", view("phone-1", t, seq=seq))
    assert [v.seq for v in sel.views_at(1.0)] == [3]  # main: []
    assert [v.seq for v in sel.views_at(0.9)] == [2]  # +23 ms: after
    assert [v.seq for v in sel.views_at(0.8)] == [1]  # -2 ms: before; +123 ms after it is out of max_dt


def test_max_dt_drops_views_too_far_from_the_lidar_frame():
    sel = ViewSelector(history=6, max_wait_s=0.06, max_dt_s=0.05)
    for t in (0.90, 1.04):
        sel.add("cam0", view("cam0", t))
    assert times(sel.views_at(1.0)) == [("cam0", 1.04)]  # 0.90 is 100 ms before: left out
    assert sel.views_at(1.2) == []


def test_history_is_bounded_per_camera():
    sel = ViewSelector(history=3, max_wait_s=0.12)
    for k in range(10):
        sel.add("cam0", view("cam0", 0.1 * k, seq=k))
    assert times(sel.views_at(0.05)) == [("cam0", pytest.approx(0.7))]  # views 0..6 forgotten
    assert sel.newest("cam0").seq == 9 and sel.newest("cam9") is None
    with pytest.raises(ValueError):
        ViewSelector(history=0, max_wait_s=0.1)


def test_a_frame_waits_until_every_camera_passed_it_or_the_wait_is_over():
    sel = ViewSelector(history=6, max_wait_s=0.12)
    assert list(sel.pop_ready(now=0.0)) == []
    sel.wait("A", t=1.0, since=1.0)
    assert list(sel.pop_ready(now=1.0)) == ["A"]  # no camera yet: LiDAR only, at once
    sel.add("cam0", view("cam0", 0.99))
    sel.add("cam1", view("cam1", 1.01))
    sel.wait("B", t=1.0, since=1.0)
    sel.wait("C", t=1.1, since=1.1)
    assert list(sel.pop_ready(now=1.01)) == [] and sel.pending == 2  # cam0 is at 0.99
    sel.add("cam0", view("cam0", 1.02))
    assert list(sel.pop_ready(now=1.02)) == ["B"]  # C waits: neither camera is at 1.1
    assert list(sel.pop_ready(now=1.02, cameras=["cam0"])) == []
    assert list(sel.pop_ready(now=1.1 + 0.12)) == []  # not past the deadline yet (strictly later)
    assert list(sel.pop_ready(now=1.23)) == ["C"]
    sel.wait("D", t=5.0, since=5.0)
    sel.wait("E", t=5.1, since=5.1)
    assert list(sel.pop_ready(now=5.0, cameras=())) == ["D", "E"]  # no camera to wait for
    sel.wait("F", t=6.0, since=6.0)
    assert list(sel.pop_ready(now=-math.inf, final=True)) == ["F"]


def test_frames_are_released_in_queue_order_and_a_bounded_queue_pops_the_oldest():
    sel = ViewSelector(history=6, max_wait_s=0.06)
    sel.add("cam0", view("cam0", 1.5))
    sel.wait("late", t=2.0, since=100.0)  # wall clock of arrival
    sel.wait("early", t=1.0, since=100.01)
    assert list(sel.pop_ready(now=100.02)) == []  # "early" was passed, but "late" is first in the queue
    assert sel.pop_oldest() == "late"
    assert list(sel.pop_ready(now=100.02)) == ["early"]


def test_the_tolerance_counts_a_camera_just_short_of_the_frame_as_passed():
    sel = ViewSelector(history=6, max_wait_s=0.06, tolerance_s=1e-3)
    sel.add("cam0", view("cam0", 0.9995))
    assert sel.has_passed("cam0", 1.0) and not sel.has_passed("cam0", 1.002)
    sel.drop_camera("cam0")
    assert not sel.has_passed("cam0", 0.0) and sel.cameras() == []


def test_deadline_is_the_oldest_waiting_frames():
    NS = SimpleNamespace
    sel = ViewSelector(history=4, max_wait_s=0.06)
    assert sel.deadline() is None
    sel.wait("a", t=1.0, since=10.0)
    sel.wait("b", t=1.1, since=10.1)
    assert sel.deadline() == 10.0 + 0.06
    sel.add("cam0", NS(estimate=NS(t_lidar=1.05)))
    assert list(sel.pop_ready(now=10.01)) == ["a"]  # cam0 passed 1.0, not 1.1
    assert sel.deadline() == 10.1 + 0.06


def test_ready_says_whether_the_oldest_frame_would_go_and_releases_nothing():
    # a caller behind its inbox asks before it releases (the live fuser takes its queued camera items first)
    sel = ViewSelector(history=6, max_wait_s=0.12)
    assert not sel.ready(5.0)  # no frame waits
    sel.add("cam0", view("cam0", 0.98))
    sel.wait("F", t=1.0, since=1.0)
    assert not sel.ready(1.05)  # cam0 has not passed 1.0, its wait runs to 1.12
    assert sel.ready(1.13) and sel.pending == 1  # its wait is over: it would go, and is still there
    sel.add("cam0", view("cam0", 1.01))
    assert sel.ready(1.05)  # cam0 passed it
    assert list(sel.pop_ready(1.05)) == ["F"] and not sel.ready(1.05)


def _late_camera(sel, lag_s, *, n=5, since_after_t=0.005):
    """LiDAR frames at 1.0, 1.1, ... arriving ``since_after_t`` after their instant, and a camera whose view of
    each instant (10 ms after it) arrives ``lag_s`` after that instant's LiDAR frame; all released."""
    for k in range(n):
        t = 1.0 + 0.1 * k
        sel.wait(("lidar", k), t=t, since=t + since_after_t)
        sel.add("phone-1", view("phone-1", t + 0.01, seq=k), source_arrived=t + 0.01 + since_after_t + lag_s)
    return list(sel.pop_ready(now=math.inf))


def test_a_late_camera_is_waited_for_its_measured_lag_on_top_of_the_wait():
    """A phone's keypoint frames reach the fuser 0.4 s after the LiDAR frame of their instant: without the lag
    every LiDAR frame is released 60 ms after it came, before its phone views could be there; with it the
    frame waits 0.4 + 0.06 s for the phone, and is released as soon as the phone's view past it is there."""
    sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    assert len(_late_camera(sel, 0.4)) == 5
    assert sel.lag("phone-1") == pytest.approx(0.4)
    sel.wait("A", t=2.0, since=2.005)
    assert sel.deadline() == pytest.approx(2.005 + 0.4 + 0.06)
    assert list(sel.pop_ready(now=2.005 + 0.3)) == []  # before the fix: released at 2.065, phone-less
    sel.add("phone-1", view("phone-1", 2.01), source_arrived=2.415)
    assert list(sel.pop_ready(now=2.415)) == ["A"]
    # the same camera, lags not measured (max_lag_s 0): the frame's wait is max_wait_s alone
    old = ViewSelector(history=8, max_wait_s=0.06)
    _late_camera(old, 0.4)
    old.wait("A", t=2.0, since=2.005)
    assert old.lag("phone-1") == 0.0 and old.deadline() == pytest.approx(2.065)
    assert list(old.pop_ready(now=2.07)) == ["A"]


def test_a_camera_late_by_its_path_is_waited_for_its_typical_delay_one_on_time_keeps_its_floor():
    """A phone whose keypoint frames come 0.18-0.42 s after their LiDAR frames (its path spreads: JPEG, Wi-Fi, the
    host's pose model; 0.24-0.51 s in the Chromium test at load 9): its floor, 0.20 s, is beyond the wait, so its lag
    is the median, 0.30 s, and the views of at least half of the LiDAR frames (by construction: every one at or below
    the median; here 26 of 32) come within lag + wait. With the floor (before) the wait ended at 0.20 + 0.06 s and 11
    of 32 came in time: two frames in three waited, and then went without the phone. A camera on time by design whose
    frames a loaded machine delays 40 ms in 3 of 5 (the bench's synthetic cameras at load 15: median 34-40 ms, floor
    0-3) keeps its floor, lag 0, and its latency budget: with the median every frame would wait 40 ms more for it."""
    spread = [0.18 + 0.24 * ((7 * k) % 13) / 12 for k in range(32)]  # 0.18 ... 0.42, in no order
    loaded = [0.04 if k % 5 < 3 else -0.01 for k in range(32)]
    got = {}
    for name, kw in (("now", {}), ("floor", {"late_lag_quantile": 0.1})):
        for cam, lags in (("phone-1", spread), ("cam0", loaded)):
            sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5, **kw)
            sel.wait("lidar", t=1.0, since=1.005)  # the arrival baseline: 5 ms
            for lag in lags:
                sel.add(cam, view(cam, 1.01), source_arrived=1.015 + lag)
            got[name, cam] = (sel.lag(cam), sum(lag <= sel.lag(cam) + 0.06 for lag in lags) / len(lags))
    assert got["now", "phone-1"][0] == pytest.approx(0.30) and got["now", "phone-1"][1] >= 0.75, got
    assert got["floor", "phone-1"][0] == pytest.approx(0.20) and got["floor", "phone-1"][1] <= 0.4, got
    assert got["now", "cam0"][0] == 0.0 == got["floor", "cam0"][0], got
    with pytest.raises(ValueError):
        ViewSelector(history=4, max_wait_s=0.06, lag_quantile=0.6, late_lag_quantile=0.5)


def test_sample_quantiles_are_numpys_linear_ones():
    rng = np.random.default_rng(3)
    for n in (1, 2, 5, 16, 32):
        x = rng.exponential(size=n)
        assert sample_quantiles(x, 0.1, 0.5, 1.0) == pytest.approx(tuple(np.quantile(x, [0.1, 0.5, 1.0])))


def test_the_lag_is_the_floor_of_the_latest_lags_clipped_to_its_bounds():
    """With a low quantile (the floor: what the camera's path always takes) a camera on time by design that is held
    up now and then keeps lag 0 and its ``max_wait_s`` budget."""
    sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=0.5, lag_history=4, lag_quantile=0.1,
                       late_lag_quantile=0.1)  # the floor throughout (a path-late camera's median: the test above)
    _late_camera(sel, 0.2, n=10)
    assert sel.lag("phone-1") == pytest.approx(0.2)
    _late_camera(sel, 0.9, n=2)  # two frames held up: the floor stays
    assert sel.lag("phone-1") == pytest.approx(0.2)
    _late_camera(sel, 0.9, n=2)  # every frame of the last 4 that late: clipped at max_lag_s
    assert sel.lag("phone-1") == pytest.approx(0.5)
    on_time = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    for k in range(32):  # a synthetic camera on a loaded machine: on time, every fourth frame 0.2 s late
        _late_camera(on_time, 0.2 if k % 4 == 3 else -0.01, n=1)
    assert on_time.lag("phone-1") == 0.0
    _late_camera(sel, -0.3, n=4)  # views that come before their LiDAR frame: no lag
    assert sel.lag("phone-1") == 0.0
    sel.drop_camera("phone-1")
    assert sel.lag("phone-1") == 0.0
    with pytest.raises(ValueError):
        ViewSelector(history=4, max_wait_s=0.06, max_lag_s=-1.0)
    with pytest.raises(ValueError):
        ViewSelector(history=4, max_wait_s=0.06, max_lag_s=1.0, lag_quantile=1.5)


def test_the_lidar_baseline_is_its_earliest_arrival_so_a_late_lidar_frame_does_not_hide_a_lag():
    """A LiDAR frame that itself comes late (a hiccup on its path) leaves the baseline at the earliest arrival:
    the camera's lag is measured against LiDAR frames on time."""
    sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    sel.wait("on time", t=1.0, since=1.005)
    sel.wait("late", t=1.1, since=1.4)
    sel.add("cam0", view("cam0", 1.1), source_arrived=1.405)
    assert sel.lag("cam0") == pytest.approx(0.3)
    sel.add("cam1", view("cam1", 1.1), source_arrived=1.0)  # before any LiDAR frame of its instant: no lag
    assert sel.lag("cam1") == 0.0
    fresh = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    fresh.add("cam0", view("cam0", 1.1), source_arrived=9.0)  # no LiDAR frame yet: no baseline, no sample
    assert fresh.lag("cam0") == 0.0


def test_a_settling_camera_is_waited_for_its_lag_alone_and_one_on_time_not_at_all():
    sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    _late_camera(sel, 0.4)
    sel.add("cam0", view("cam0", 1.45), source_arrived=1.44)  # on time (before its LiDAR frame): lag 0
    sel.wait("A", t=2.0, since=2.005)
    assert sel.deadline([], lag_only=["phone-1"]) == pytest.approx(2.405)  # lag, no matching allowance
    assert sel.deadline([], lag_only=["cam0"]) == pytest.approx(2.005 + 0.06)  # waits for no one: as without
    assert list(sel.pop_ready(now=2.006, cameras=[], lag_only=["cam0"])) == ["A"]  # released at once
    sel.wait("B", t=2.1, since=2.105)
    assert list(sel.pop_ready(now=2.4, cameras=[], lag_only=["phone-1", "cam0"])) == []
    assert list(sel.pop_ready(now=2.51, cameras=[], lag_only=["phone-1", "cam0"])) == ["B"]
    sel.wait("C", t=2.2, since=2.205)
    assert sel.deadline(["cam0"], lag_only=["phone-1"]) == pytest.approx(2.205 + 0.4)  # the longer of the two
    assert list(sel.pop_ready(now=2.3, cameras=["cam0"], lag_only=["phone-1"])) == []  # cam0's over, the phone's not


def test_each_camera_holds_a_frame_for_its_own_wait_only():
    """A settling camera with a small lag (its clock offset still refined: a few ms) is waited for that lag, not
    for the matching allowance of a settled camera beside it; the frame goes once the settled camera passed."""
    sel = ViewSelector(history=8, max_wait_s=0.06, max_lag_s=1.5)
    sel.wait("baseline", t=1.0, since=1.005)
    sel.add("cam1", view("cam1", 1.0), source_arrived=1.01)  # 5 ms later than the LiDAR frame of its instant
    assert sel.lag("cam1") == pytest.approx(0.005)
    list(sel.pop_ready(now=2.0, final=True))
    sel.wait("A", t=2.0, since=2.005)
    sel.add("cam0", view("cam0", 2.01))  # the settled camera passes A at once
    assert sel.deadline(["cam0"], lag_only=["cam1"]) == pytest.approx(2.005 + 0.005)  # cam1's own wait
    assert list(sel.pop_ready(now=2.008, cameras=["cam0"], lag_only=["cam1"])) == []  # cam1 still within it
    assert list(sel.pop_ready(now=2.011, cameras=["cam0"], lag_only=["cam1"])) == ["A"]  # not held to 2.065
    sel.wait("B", t=2.1, since=2.105)  # neither has passed B: released when both waits are over, the longer
    assert list(sel.pop_ready(now=2.15, cameras=["cam0"], lag_only=["cam1"])) == []
    assert list(sel.pop_ready(now=2.166, cameras=["cam0"], lag_only=["cam1"])) == ["B"]
