"""The camera-view timing policy (ViewSelector) with mock views: no fuser, no bus, no clock."""

from __future__ import annotations

import math
from types import SimpleNamespace

import pytest

from freecap_core.view_timing import ViewSelector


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


def test_before_and_after_follow_arrival_order_not_time_order():
    """A camera's clock offset can be re-estimated backwards: its views are taken in arrival order."""
    sel = ViewSelector(history=6, max_wait_s=0.12)
    for t in (0.97, 1.04, 0.99, 1.01):  # the third view's offset moved 50 ms back
        sel.add("cam0", view("cam0", t))
    assert times(sel.views_at(1.0)) == [("cam0", 0.99), ("cam0", 1.04)]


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


def test_a_wait_runs_out_only_once_the_views_that_came_within_it_are_added():
    # a caller behind its inbox: at now = 1.30 the frame's wait (since 1.0 + 0.12) is long over, but a view
    # that arrived at 1.05 is still queued: the frame waits for it, and is released once the oldest queued
    # view arrived after the deadline
    sel = ViewSelector(history=6, max_wait_s=0.12)
    sel.add("cam0", view("cam0", 0.98))
    sel.add("cam1", view("cam1", 0.97))
    sel.wait("F", t=1.0, since=1.0)
    assert list(sel.pop_ready(1.30, queued_since=1.05)) == []
    sel.add("cam0", view("cam0", 1.01))  # the queued view, taken
    assert list(sel.pop_ready(1.31, queued_since=1.11)) == []  # the next queued one came in time too
    assert list(sel.pop_ready(1.32, queued_since=1.13)) == ["F"]  # only later ones queued: the wait is over
    assert times(sel.views_at(1.0)) == [("cam0", 0.98), ("cam0", 1.01), ("cam1", 0.97)]
    sel.wait("G", t=1.1, since=1.1)
    assert list(sel.pop_ready(1.30)) == ["G"]  # nothing queued: the wait runs on the clock alone
