"""fuser service in-process over real Zenoh: which camera views go with which LiDAR frame, and when."""

from __future__ import annotations

import contextlib
import dataclasses
import sys
import threading
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarPersons  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig, declare_alive  # noqa: E402
from services.stages.fuser import FuserService  # noqa: E402

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


class RecordingFuser(lk.DoubleFuser):
    """Test double: remembers, per LiDAR frame, the (camera, seq) of the views it was given."""

    def __init__(self):
        self.calls: list = []

    def process(self, lidar, views):
        self.calls.append((lidar.seq, sorted((v.frame.camera_id, v.frame.seq) for v in views), time.time()))
        return super().process(lidar, views)


def _lidar(rng, t, seq):
    j = rng.normal(size=(2, 24, 3))
    return LidarPersons("lidar0", t, seq, np.array([1, 2]), j, np.ones((2, 24)), j.mean(1))


def _camera(rng, cam, t_cam, seq, offset, clock_residual_s=None, sigma_s=0.002):
    """A keypoint frame and its estimate, the clock offset in use ``offset``; the matcher observes
    ``clock_residual_s`` (default: ``offset``, as after a refit; NaN: nothing observed yet), sigma ``sigma_s``."""
    kp = CameraKeypoints(cam, t_cam, seq, (640, 480), rng.uniform(0, 600, (2, 17, 2)), np.full((2, 17), 0.9), K)
    est = CameraEstimate(cam, t_cam, t_cam + offset, seq, np.array([[1, 0]]), np.array([0.9]), np.array([0]),
                         np.eye(3), np.zeros(3), K, (640, 480), offset,
                         clock_residual_s=offset if clock_residual_s is None else clock_residual_s,
                         clock_residual_sigma_s=sigma_s)
    return kp, est


def _put_camera(s, rng, cam, tc, seq, offset, clock_residual_s=None, sigma_s=0.002):
    """Publish one camera frame and its estimate (LiDAR time ``tc + offset``)."""
    for fr in _camera(rng, cam, tc, seq, offset, clock_residual_s, sigma_s):
        s.put(keys.camera_keypoints("default", cam) if isinstance(fr, CameraKeypoints)
              else keys.camera_estimate("default", cam), schema.encode(fr))


def _newest_seq(svc, cam):
    """``seq`` of the camera's newest view at the fuser (estimate paired with its frame), or None."""
    view = svc.views.newest(cam)
    return None if view is None else view.estimate.seq


def _stream_phone(s, svc, rng, frames, due, *, n_lidar, lag, steps):
    """Stream ``steps`` LiDAR periods (0.1 s each): LiDAR frame k (k < n_lidar) at step k, phone-1's keypoint frame j
    at step j + ``lag``, its estimate at step ``due[j]`` (frames: j -> (keypoints, estimate)) -> whether phone-1 was
    ``late`` after each step."""
    late_seen = []
    for k in range(steps):
        if k < n_lidar:
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0 + 0.1 * k, k)))
        if 0 <= k - lag < n_lidar:
            s.put(keys.camera_keypoints("default", "phone-1"), schema.encode(frames[k - lag][0]))
        for j in sorted(j for j, d in due.items() if d == k):
            s.put(keys.camera_estimate("default", "phone-1"), schema.encode(frames[j][1]))
        time.sleep(0.1)
        late_seen.append("phone-1" in svc.late_cameras())
    return late_seen


def _run(svc):
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
    th.start()
    lk.wait_for(lambda: svc.session is not None and len(svc._subs) >= 4, 20, what="fuser up")
    time.sleep(0.3)
    return th


def _start_fuser(settle_s: float):
    """A fuser (0.3 s wait, 50 ms max dt) around a RecordingFuser on a fresh hub, and a session on it."""
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    svc = FuserService(BusConfig(hub=hub), wait_s=0.3, max_dt_s=0.05, settle_s=settle_s, factory=lambda: double,
                       view_factory=lk._View)
    return s, double, svc, _run(svc)


def test_views_nearest_in_lidar_time_and_bounded_wait():
    rng = np.random.default_rng(2)
    s, double, svc, th = _start_fuser(settle_s=0.0)
    try:
        out = lk.Collector(s, keys.fused_joints("default"))
        # no camera yet: LiDAR-only, at once
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 0.5, 5)))
        lk.wait_for(lambda: len(out) == 1, 5, what="LiDAR-only frame")
        assert double.calls[0][:2] == (5, [])
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        # camera clock 0.2 s behind the LiDAR: camera t 0.78, 0.81, 0.84 are LiDAR t 0.98, 1.01, 1.04
        for seq, tc in enumerate((0.72, 0.75, 0.78)):
            _put_camera(s, rng, "cam0", tc, seq, 0.2)
        time.sleep(0.3)
        t_pub = time.time()
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 10)))
        time.sleep(0.1)  # the fuser waits for cam0 to pass LiDAR t=1.0 (its newest is 0.98)
        assert len(out) == 1
        for seq, tc in ((3, 0.81), (4, 0.84)):
            _put_camera(s, rng, "cam0", tc, seq, 0.2)
        lk.wait_for(lambda: len(out) == 2, 5, what="fused frame with the camera")
        seq, views, t_done = double.calls[1]
        assert seq == 10 and views == [("cam0", 2), ("cam0", 3)]  # LiDAR times 0.98 and 1.01 bracket 1.0
        assert out.frames()[1].sensors[0] == ("lidar0", "cam0")
        # a camera that never catches up is waited for at most wait_s (0.3 s), then left out (> max_dt)
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.5, 15)))
        t_pub = time.time()
        lk.wait_for(lambda: len(out) == 3, 5, what="frame fused after the bounded wait")
        seq, views, t_done = double.calls[2]
        assert seq == 15 and views == [] and 0.25 < t_done - t_pub < 1.0  # 1 s: scheduling on loaded cores
        # a camera still searching (no pose) could not contribute: it is not waited for
        kp, est = _camera(rng, "cam0", 1.4, 5, 0.2)
        est = CameraEstimate("cam0", 1.4, 1.6, 5, np.zeros((0, 2), int), np.zeros(0), np.zeros(0, int), None, None,
                             K, (640, 480), 0.2, status="searching")
        s.put(keys.camera_keypoints("default", "cam0"), schema.encode(kp))
        s.put(keys.camera_estimate("default", "cam0"), schema.encode(est))
        lk.wait_for(lambda: _newest_seq(svc, "cam0") == 5, 5, what="the searching estimate")
        t_pub = time.time()
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 2.0, 20)))
        lk.wait_for(lambda: len(out) == 4, 5, what="frame fused without waiting for a searching camera")
        seq, views, t_done = double.calls[3]
        assert seq == 20 and views == [] and t_done - t_pub < 0.25  # well under the 0.3 s wait
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_camera_is_waited_for_only_once_it_has_settled():
    """Right after acquisition a camera's estimates come late (the matcher's blocking refits): for its
    first settle_s of usable estimates the fuser uses its views when they are there but does not wait."""
    rng = np.random.default_rng(3)
    s, double, svc, th = _start_fuser(settle_s=1.0)
    try:
        out = lk.Collector(s, keys.fused_joints("default"))
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        _put_camera(s, rng, "cam0", 0.78, 0, 0.2)  # LiDAR t 0.98: the camera's first usable estimate
        lk.wait_for(lambda: _newest_seq(svc, "cam0") is not None, 5, what="the first estimate")
        # not settled: a LiDAR frame past the camera's newest view is fused at once, with that view
        t_pub = time.time()
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 10)))
        lk.wait_for(lambda: len(out) == 1, 5, what="frame fused without waiting")
        seq, views, t_done = double.calls[0]
        assert seq == 10 and views == [("cam0", 0)] and t_done - t_pub < 0.25  # < the 0.3 s wait
        time.sleep(1.1)  # settled now (and the estimate stays recent: STALE_CAMERA_S is 1 s)
        _put_camera(s, rng, "cam0", 1.78, 1, 0.2)  # LiDAR t 1.98
        lk.wait_for(lambda: _newest_seq(svc, "cam0") == 1, 5, what="a settled camera's estimate")
        t_pub = time.time()
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 2.0, 20)))
        time.sleep(0.1)
        assert len(out) == 1  # waited for: cam0's newest is at 1.98 < 2.0
        _put_camera(s, rng, "cam0", 1.81, 2, 0.2)  # LiDAR t 2.01: passes it
        lk.wait_for(lambda: len(out) == 2, 5, what="frame fused once the settled camera passed it")
        seq, views, _ = double.calls[1]
        assert seq == 20 and views == [("cam0", 1), ("cam0", 2)]
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_wait_that_ends_while_nothing_arrives_ends_on_time(monkeypatch):
    """A live camera that falls silent (its token stays): each LiDAR frame waits ``wait_s`` for it and is
    fused then, woken by its deadline (``Service.next_deadline``), not at the worker's next poll. The poll is
    made 60 s here: a frame fused within the test's 10-s wait was woken by its deadline (no timing asserted)."""
    import services.bus.service as service_mod

    monkeypatch.setattr(service_mod, "TICK_S", 60.0)
    rng = np.random.default_rng(4)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    wait_s = 0.02
    svc = FuserService(BusConfig(hub=hub), wait_s=wait_s, max_dt_s=0.05, settle_s=0.0, factory=lambda: double,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        out = lk.Collector(s, keys.fused_joints("default"))
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        lk.wait_for(lambda: "cam0" in svc.alive_cameras(), 10, what="the camera's token at the fuser")
        published = []
        for k in range(4):
            t = 1.0 + k
            _put_camera(s, rng, "cam0", t - 0.23, 10 * k, 0.2)  # LiDAR t - 0.03: before the frame, never past it
            lk.wait_for(lambda k=k: _newest_seq(svc, "cam0") == 10 * k, 10, what="the camera's view")
            published.append(time.time())
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, k)))
            # nothing else arrives: only the frame's deadline can wake the worker before its 60-s poll
            lk.wait_for(lambda k=k: len(double.calls) == k + 1, 10, what="the frame fused at its deadline")
        lk.wait_for(lambda: len(out) == 4, 10, what="every fused frame published")
        assert [calls[1] for calls in double.calls] == [[("cam0", 10 * k)] for k in range(4)]
        # each frame was held for the camera (a lower bound only: no upper timing asserted)
        assert all(call[2] - p >= wait_s for call, p in zip(double.calls, published, strict=True))
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


class BlockingFuser(RecordingFuser):
    """RecordingFuser that holds the worker inside ``process`` of LiDAR seq ``hold_seq`` until released."""

    def __init__(self, hold_seq: int):
        super().__init__()
        self.hold_seq, self.holding, self.release = hold_seq, threading.Event(), threading.Event()

    def process(self, lidar, views):
        if lidar.seq == self.hold_seq:
            self.holding.set()
            self.release.wait(30)
        return super().process(lidar, views)


@contextlib.contextmanager
def _frame_b_waiting_behind_a_busy_worker(seed: int, wait_s: float):
    """A fuser over Zenoh whose worker is held fusing frame A (LiDAR t 1.0, seq 10) while frame B (t 1.1, seq 11)
    waits for cam0 (clock 0.2 s behind; its views up to LiDAR t 1.02 given). Yields (session, service, fuser double,
    rng); the double is released and everything closed on exit."""
    rng = np.random.default_rng(seed)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = BlockingFuser(hold_seq=10)
    svc = FuserService(BusConfig(hub=hub), wait_s=wait_s, max_dt_s=0.05, settle_s=0.0, factory=lambda: double,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        for seq, tc in enumerate((0.76, 0.78)):  # camera clock 0.2 s behind: LiDAR t 0.96, 0.98
            _put_camera(s, rng, "cam0", tc, seq, 0.2)
        lk.wait_for(lambda: _newest_seq(svc, "cam0") == 1, 5, what="the camera's views")
        for t, seq in ((1.0, 10), (1.1, 11)):  # A and B, both waiting for cam0
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, seq)))
        lk.wait_for(lambda: svc.views.pending == 2, 5, what="A and B waiting for cam0")
        _put_camera(s, rng, "cam0", 0.82, 2, 0.2)  # LiDAR t 1.02: passes A, whose fusion holds the worker
        lk.wait_for(double.holding.is_set, 5, what="the worker busy with A")
        yield s, svc, double, rng
        tok.undeclare()
    finally:
        double.release.set()
        svc.stop()
        th.join(10)
        s.close()


def test_a_wait_that_runs_out_behind_a_busy_worker_still_takes_the_views_that_came_in_time(monkeypatch):
    """Frame B's wait runs out while the worker is busy fusing frame A; the camera view that passes B arrived
    within B's wait but is still queued: B is fused with it (before: released at once, without it)."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 60.0)  # the held worker must not make cam0 look silent
    with _frame_b_waiting_behind_a_busy_worker(seed=5, wait_s=0.6) as (s, svc, double, rng):
        _put_camera(s, rng, "cam0", 0.92, 3, 0.2)  # LiDAR t 1.12: passes B, queued behind A
        lk.wait_for(lambda: sum(svc.inbox.sizes()[lane] for lane in fuser_mod.CAMERA_LANES) == 2, 5,
                    what="the view's two items queued")
        deadline = svc.views.deadline()  # B's
        assert svc.inbox.oldest_arrival(fuser_mod.CAMERA_LANES) < deadline  # it came within B's wait
        lk.wait_for(lambda: time.time() > deadline + 0.05, 5, what="B's wait over")
        double.release.set()
        lk.wait_for(lambda: len(double.calls) == 2, 5, what="B fused")
        assert double.calls[0][:2] == (10, [("cam0", 1), ("cam0", 2)])
        assert double.calls[1][:2] == (11, [("cam0", 3)])  # 1.02 is 80 ms before 1.1 (> max_dt): only 1.12


def test_a_camera_whose_frames_come_late_is_waited_for_its_lag_and_fused():
    """A phone's keypoint frames reach the fuser long after the LiDAR frame of their instant (capture, JPEG,
    Wi-Fi and the host's 2D pose model: here 4 LiDAR periods, 0.4 s, and more on a slow machine). Before, each
    LiDAR frame waited ``wait_s`` (0.1 s) and was fused without the phone, every time: a matched phone was
    fused only when the fuser fell behind. The fuser measures the camera's lag from its frames' arrival against
    the LiDAR frames' and waits that much longer: once it has a sample, the LiDAR frames are fused with the
    phone's views bracketing them. The phone has just joined (in its first ``settle_s``, 2 s, of usable
    estimates), but its lag is beyond ``wait_s``: it is waited for at once."""
    rng = np.random.default_rng(6)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    wait_s = 0.1
    svc = FuserService(BusConfig(hub=hub), wait_s=wait_s, max_dt_s=0.05, factory=lambda: double,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        tok = declare_alive(s, "default", "camera", "phone-1", "1-a")
        lag_frames, n = 4, 20
        for k in range(n):  # the input's own pace: a 10-Hz LiDAR, the phone's view of frame k comes with k + 4
            t = 1.0 + 0.1 * k
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, k)))
            if k >= lag_frames:  # camera clock 0.2 s behind: LiDAR t 10 ms after frame k - 4's
                _put_camera(s, rng, "phone-1", t - 0.1 * lag_frames + 0.01 - 0.2, k - lag_frames, 0.2)
            time.sleep(0.1)
        for k in range(n - lag_frames, n):  # the phone's last views
            _put_camera(s, rng, "phone-1", 1.0 + 0.1 * k + 0.01 - 0.2, k, 0.2)
        lk.wait_for(lambda: len(double.calls) == n, 10, what="every LiDAR frame fused")
        with_phone = [seq for seq, views, _ in double.calls if any(c == "phone-1" for c, _ in views)]
        # from its first view on (which brings the first lag sample), the frames wait for it; the first
        # lag_frames + 1 frames were fused before any sample (a loaded machine may delay a view past its
        # frame's extended wait now and then: most, not all)
        later = range(lag_frames + 1, n)
        assert len([k for k in with_phone if k in later]) >= 0.75 * len(later), (with_phone, double.calls)
        assert svc.views.lag("phone-1") > wait_s  # its measured lag is beyond the old wait
        assert svc.status_extra()["camera_lag_ms"]["phone-1"] == round(1e3 * svc.views.lag("phone-1"), 1)
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_provisional_clock_offset_gives_no_lag():
    """Right after an acquisition the matcher's clock offset is provisional (0 before its first refit): a camera
    whose clock is 1 s behind has its views dated 1 s early, and their arrival against that date would read a
    lag of 1 s (the offset's error: taken as a lag, the camera was waited for as a phone). Only views whose
    offset in use agrees with the one the matcher observes give lag samples; a camera really late, its offset
    settled, reads its lag."""
    rng = np.random.default_rng(7)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = FuserService(BusConfig(hub=hub), wait_s=0.1, max_dt_s=0.05, factory=RecordingFuser,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        toks = [declare_alive(s, "default", "camera", cam, "1-a") for cam in ("cam0", "phone-1")]
        for k in range(8):  # each camera frame on the bus at its LiDAR instant, or 0.3 s after (the phone)
            t = 1.0 + 0.1 * k
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, k)))
            # the offset in use is 0; the matcher observes nothing at first, then the true offset (1 s)
            _put_camera(s, rng, "cam0", t - 1.0, k, 0.0, float("nan") if k < 4 else 1.0)
            if k >= 3:
                _put_camera(s, rng, "phone-1", t - 0.3 - 0.2, k - 3, 0.2)
            time.sleep(0.1)
        lk.wait_for(lambda: _newest_seq(svc, "cam0") == 7 and _newest_seq(svc, "phone-1") == 4, 10,
                    what="every view at the fuser")
        assert svc.views.lag("cam0") == 0.0  # no sample: its views were dated 1 s early (they would read 1 s)
        assert svc.views.lag("phone-1") > 0.1
        for tok in toks:
            tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_wide_clock_observation_that_agrees_with_offset_zero_gives_no_lag():
    """The matcher's first observation of a camera's offset is its arrival residual, wide (``cam3`` of
    ``ten_people_4cams``: 0.144 s, sigma 49 ms, clock 0.158 s off): offset 0 agrees with it within 3 sigma, so the
    views are not provisional, yet they are dated 0.158 s early and their arrival read lags of ~0.16 s (the camera
    then late by its path, the frames of that second held 118-230 ms). A lag sample needs the agreement's bound
    within half the wait (as a declared offset does): none from those views; once the refit has adopted the offset
    (observed = in use, tight) the camera reads its real lag (0 here: on the bus at its instant). A phone whose stamps
    declare their offset (on the LiDAR's base, sigma 4 ms) reads its lag beside a wide observation all the same."""
    rng = np.random.default_rng(8)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = FuserService(BusConfig(hub=hub), wait_s=0.06, max_dt_s=0.05, factory=RecordingFuser,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        toks = [declare_alive(s, "default", "camera", cam, "1-a") for cam in ("cam3", "phone-1")]
        off = 0.158
        lag_before_refit = None
        for k in range(10):  # each camera frame on the bus at its LiDAR instant, its own clock `off` behind
            t = 1.0 + 0.1 * k
            if k == 6:  # (one pace throughout: a pause would move the LiDAR baseline of the lags)
                lag_before_refit = svc.views.lag("cam3")
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, k)))
            if k >= 3:  # a phone synced to the LiDAR's base (declared, sigma 4 ms), 0.3 s late, observed widely
                kp, est = _camera(rng, "phone-1", t - 0.3, k - 3, 0.0, 0.01, sigma_s=0.049)
                s.put(keys.camera_keypoints("default", "phone-1"),
                      schema.encode(dataclasses.replace(kp, t_sigma_s=0.004, t_lidar_base=True)))
                s.put(keys.camera_estimate("default", "phone-1"), schema.encode(est))
            if k < 6:  # offset 0: agrees with the wide observation
                _put_camera(s, rng, "cam3", t - off, k, 0.0, 0.144, sigma_s=0.049)
            else:  # the refit: the offset adopted, reported as the observed one
                _put_camera(s, rng, "cam3", t - off, k, off, off, sigma_s=float("nan"))
            time.sleep(0.1)
        lk.wait_for(lambda: _newest_seq(svc, "cam3") == 9, 10, what="every view at the fuser")
        assert lag_before_refit == 0.0  # no sample from the wide views (they would read ~0.16 s)
        assert svc.views.lag("cam3") < 0.03  # its real lag: a few ms of transport, not the offset's 0.158 s
        assert svc.views.lag("phone-1") > 0.2  # its declared offset stands beside the wide observation: ~0.3 s
        for tok in toks:
            tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_an_ambiguous_flicker_keeps_the_settle_timer_and_a_provisional_offset_is_not_waited_for():
    """``ok`` -> ``ambiguous`` -> ``ok`` is the same pose fit with a doubt flag, no new acquisition: the camera's
    settle timer runs on (its start stays that of the first estimate with a pose); an ``ambiguous`` camera is not
    waited for (it cannot be fused). A camera whose offset in use the matcher's observation contradicts (provisional,
    0 s against 0.18 s observed) is not waited for either; once the offset is adopted it is. A lost pose restarts."""
    rng = np.random.default_rng(11)
    s, double, svc, th = _start_fuser(settle_s=2.0)
    try:
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        lk.wait_for(lambda: "cam0" in svc.alive_cameras(), 10, what="the camera's token at the fuser")
        statuses = ["ok", "ok", "ambiguous", "ok"]
        starts, waited = [], []
        for seq, status in enumerate(statuses):
            kp, est = _camera(rng, "cam0", 1.0 + 0.033 * seq, seq, 0.0)
            est = dataclasses.replace(est, status=status)
            s.put(keys.camera_keypoints("default", "cam0"), schema.encode(kp))
            s.put(keys.camera_estimate("default", "cam0"), schema.encode(est))
            lk.wait_for(lambda seq=seq: _newest_seq(svc, "cam0") == seq, 10, what=f"estimate {seq}")
            starts.append(svc.posed_since.get("cam0"))
            waited.append("cam0" in sum(svc.live_cameras(time.time()), []))
        assert None not in starts and len(set(starts)) == 1  # one timer through the flicker
        assert waited == [True, True, False, True]
        # the clock offset in use (0) contradicted by the observed one (0.18 s +- 2 ms): provisional, not waited for
        for seq, (offset, observed) in enumerate(((0.0, 0.18), (0.18, 0.18)), start=len(statuses)):
            _put_camera(s, rng, "cam0", 1.0 + 0.033 * seq, seq, offset, observed)
            lk.wait_for(lambda seq=seq: _newest_seq(svc, "cam0") == seq, 10, what=f"estimate {seq}")
            waited.append("cam0" in sum(svc.live_cameras(time.time()), []))
        assert waited[-2:] == [False, True]
        assert svc.posed_since.get("cam0") == starts[0]  # a provisional offset is the same pose fit too
        kp, est = _camera(rng, "cam0", 1.3, 9, 0.18)
        lost = dataclasses.replace(est, status="lost", R_cam_from_world=None, t_cam_from_world=None)
        s.put(keys.camera_estimate("default", "cam0"), schema.encode(lost))
        lk.wait_for(lambda: "cam0" not in svc.posed_since, 10, what="the lost pose")
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_camera_matched_later_than_the_wait_is_not_waited_for_until_its_estimates_come_in_time(tmp_path):
    """A fuser process (wait 100 ms): cam0's estimates come 250 ms after their keypoint frames (a matcher behind), so
    cam0 is listed late and said in `degraded`, and a LiDAR frame it has not passed goes without waiting for it (the
    release's mark says `late`); once its estimates come with their frames again it is waited for again."""
    from services.bus.hoptrace import HOP_TRACE_ENV, load_marks
    from services.bus.service import decode_status

    rng = np.random.default_rng(4)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    statuses: list = []
    sub = s.declare_subscriber(keys.status("default", "fuser"),
                               lambda smp: statuses.append(decode_status(smp.payload.to_bytes())))
    fused = lk.Collector(s, keys.fused_joints("default"))
    hops = tmp_path / "hops"
    hops.mkdir()
    p = lk.Proc(["fuser", "--hub", hub, "--settle-s", "0", "--wait-ms", "100"], name="fuser", double=True,
                logdir=str(tmp_path), env={HOP_TRACE_ENV: str(hops)})
    try:
        lk.wait_services(s, "default", ["fuser"])
        tok = declare_alive(s, "default", "camera", "cam0", "1-aa")

        def put(seq, delay_s):
            kp, est = _camera(rng, "cam0", 1.0 + seq / 30, seq, 0.0)
            s.put(keys.camera_keypoints("default", "cam0"), schema.encode(kp))
            time.sleep(delay_s)
            s.put(keys.camera_estimate("default", "cam0"), schema.encode(est))

        for seq in range(16):  # 16 samples: its floor (10th percentile) holds even if a loaded fuser stamps one or
            put(seq, 0.25)     # two of its keypoint frames and estimates together (its Zenoh thread starved)
        lk.wait_for(lambda: statuses and statuses[-1].get("cameras_late") == ["cam0"], 20, what="cam0 late")
        assert any("cameras not waited for" in d and "cam0" in d for d in statuses[-1]["degraded"])
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 5.0, 100)))  # cam0 never passes it
        lk.wait_for(lambda: any(f.seq == 100 for f in fused.frames()), 20, what="the frame fused")
        for seq in range(16, 16 + 24):
            put(seq, 0.0)
            time.sleep(0.03)
        lk.wait_for(lambda: statuses[-1].get("cameras_late") == [] and "cam0" in statuses[-1]["cameras"], 20,
                    what="cam0 waited for again")
        assert not any("cameras not waited for" in d for d in statuses[-1]["degraded"])
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0 + 30 / 30, 101)))  # cam0 past it
        lk.wait_for(lambda: any(f.seq == 101 for f in fused.frames()), 20, what="the second frame fused")
        tok.undeclare()
    finally:
        p.stop()
        sub.undeclare()
        s.close()
    marks = {(ev, src, seq) for ev, src, seq, _t, _w in load_marks(hops)["fuser"] if ev.startswith("wait_")}
    assert ("wait_late_open", "cam0", 100) in marks
    assert ("wait_settled_passed", "cam0", 101) in marks


def test_a_phone_whose_acquisition_was_slow_is_waited_for_from_its_first_fusable_estimate():
    """A phone joins: its frames come 3 LiDAR periods (0.3 s) after their LiDAR frames (its source lag); its
    matcher's acquisition (3 ``searching``, 7 ``ambiguous`` estimates: searches, ambiguity checks) takes 3 periods an
    estimate, beyond the 0.1 s wait, and, as the matcher does (``--camera-stale-ms`` 0), takes the newest queued
    frame each time, shedding the others; its ``ok`` estimates then come with their frames. Before, the acquisition's
    delays were matching-delay samples: at its first fusable estimate the phone's median was 0.3 s, it was ``late``
    (not waited for) until 9 fast samples outvoted them, and its views missed their LiDAR frames (released at once)
    until then: first fused 12 frames after its first ``ok`` one. Only fusable estimates are samples now: it is never
    late, and fused within FUSED_WITHIN of its frames from its first ``ok`` one (counted: the LiDAR frames of the
    views in flight when it became fusable, LAG, go without it, the next one waits for it). Counted in frames of the
    test's own pace, never timed."""
    rng = np.random.default_rng(8)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    svc = FuserService(BusConfig(hub=hub), wait_s=0.1, max_dt_s=0.05, factory=lambda: double, view_factory=lk._View)
    th = _run(svc)
    LAG, SLOW, ACQUIRE, N = 3, 3, 10, 60
    FUSED_WITHIN = LAG + 3
    # the matcher's schedule, in LiDAR periods: frame j's keypoints come at step j + LAG; when free, it takes the
    # newest frame queued (the rest shed), the first ACQUIRE of them SLOW steps each, then at once
    due, status, free, last = {}, {}, 0, -1
    for k in range(N + LAG):
        queued = [j for j in range(last + 1, N) if j + LAG <= k]
        if k >= free and queued:
            last = j = max(queued)
            n = len(due)
            status[j] = "searching" if n < 3 else "ambiguous" if n < ACQUIRE else "ok"
            free = due[j] = k + (SLOW if n < ACQUIRE else 0)
    first_ok = min(j for j, st in status.items() if st == "ok")
    try:
        tok = declare_alive(s, "default", "camera", "phone-1", "1-a")
        frames = {}
        for j in range(N):  # the phone's frame j: LiDAR time 10 ms after LiDAR frame j's
            kp, est = _camera(rng, "phone-1", 1.0 + 0.1 * j + 0.01, j, 0.0)
            if status.get(j) == "searching":
                est = dataclasses.replace(est, status="searching", R_cam_from_world=None, t_cam_from_world=None)
            elif status.get(j) == "ambiguous":
                est = dataclasses.replace(est, status="ambiguous")
            frames[j] = (kp, est)
        late_seen = _stream_phone(s, svc, rng, frames, due, n_lidar=N, lag=LAG, steps=N + LAG)
        lk.wait_for(lambda: len(double.calls) == N, 10, what="every LiDAR frame fused")
        with_phone = [seq for seq, views, _ in double.calls if any(c == "phone-1" for c, _ in views)]
        assert with_phone and min(with_phone) <= first_ok + FUSED_WITHIN, (first_ok, with_phone, late_seen)
        assert not any(late_seen), late_seen
        # from then on most LiDAR frames get its views (a loaded machine may delay one past its wait now and then)
        later = range(first_ok + FUSED_WITHIN, N)
        assert len([k for k in with_phone if k in later]) >= 0.75 * len(later), with_phone
        assert svc.matching_delay("phone-1") < 0.1  # the ok estimates' delay, not the acquisition's
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_phone_whose_median_matching_delay_is_beyond_the_wait_is_still_waited_for_and_its_views_in_time_fused():
    """No cliff at the median: a phone (source lag 3 LiDAR periods, 0.3 s; wait 0.1 s) whose estimates come, in turn,
    with their keypoint frame and 2 periods after it (a matcher that is fast for one frame in three): its matching
    delay's median is 0.2 s, beyond the wait, its floor 0, within it. Before (median rule) it was ``late`` from its 4th
    sample on, not waited for at all, not even its lag, and none of its views reached a LiDAR frame after that (each
    released at once). Now it is waited for its lag plus the wait, and its fast third is fused: the frames of its fast
    estimates get its view (counted, in the test's own LiDAR periods; a loaded machine may push one past its wait)."""
    rng = np.random.default_rng(11)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    svc = FuserService(BusConfig(hub=hub), wait_s=0.1, max_dt_s=0.05, settle_s=0.0, factory=lambda: double,
                       view_factory=lk._View)
    th = _run(svc)
    LAG, SLOW, N = 3, 2, 48
    fast = [j % 3 == 0 for j in range(N)]
    due = {j: j + LAG + (0 if fast[j] else SLOW) for j in range(N)}
    try:
        tok = declare_alive(s, "default", "camera", "phone-1", "1-a")
        frames = {j: _camera(rng, "phone-1", 1.0 + 0.1 * j + 0.01, j, 0.0) for j in range(N)}
        late_seen = _stream_phone(s, svc, rng, frames, due, n_lidar=N, lag=LAG, steps=N + LAG + SLOW)
        lk.wait_for(lambda: len(double.calls) == N, 10, what="every LiDAR frame fused")
        assert svc.matching_delay("phone-1") > svc.wait_s >= svc.matching_delay_floor("phone-1")
        assert not any(late_seen), late_seen
        with_phone = {seq for seq, views, _ in double.calls if any(c == "phone-1" for c, _ in views)}
        counted = [j for j in range(12, N) if fast[j]]  # its lag and delays measured (4 samples) by then
        assert len(with_phone & set(counted)) >= 0.75 * len(counted), (sorted(with_phone), counted)
        tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_view_that_came_after_its_frames_wait_but_before_the_busy_worker_let_the_frame_go_is_fused_with_it(monkeypatch):
    """Frame B's wait runs out while the worker is busy fusing frame A; only then does the camera view that passes B
    arrive (after the wait: late by the rule), while B is still waiting for the worker. B is fused with it: the
    worker takes the queued camera items before it lets a frame go by time. Before, B went at once without it, and
    the view was lost though it had come before its frame went (the Chromium phones' ``given_not_used`` verdicts:
    estimates that arrived 40-100 ms before the release and were taken 70-590 ms after it, at load 5-8)."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 60.0)  # the held worker must not make cam0 look silent
    with _frame_b_waiting_behind_a_busy_worker(seed=6, wait_s=0.3) as (s, svc, double, rng):
        deadline = svc.views.deadline()  # B's
        lk.wait_for(lambda: time.time() > deadline + 0.05, 5, what="B's wait over")
        _put_camera(s, rng, "cam0", 0.92, 3, 0.2)  # LiDAR t 1.12: passes B, after B's wait, before B went
        lk.wait_for(lambda: sum(svc.inbox.sizes()[lane] for lane in fuser_mod.CAMERA_LANES) == 2, 5,
                    what="the view's two items queued")
        assert svc.inbox.oldest_arrival(fuser_mod.CAMERA_LANES) > deadline  # it came after B's wait
        double.release.set()
        lk.wait_for(lambda: len(double.calls) == 2, 5, what="B fused")
        assert double.calls[0][:2] == (10, [("cam0", 1), ("cam0", 2)])
        assert double.calls[1][:2] == (11, [("cam0", 3)])  # main: (11, []), the view came after B's wait


def test_a_shed_level_names_the_cameras_it_leaves_out():
    """At shedding level 2 (half the cameras) the camera with the larger reprojection error goes: the fuser's
    ``/status`` names it (``cameras_shed``, ``degraded``) and counts its views ``shed``, not ``given``; a phone that
    just joined is the worst fit and is held out so, said, not silently."""
    rng = np.random.default_rng(9)
    double = RecordingFuser()
    svc = FuserService(BusConfig(hub=lk.hub_endpoint()), factory=lambda: double, view_factory=lk._View)
    views = []
    for cam, err in (("cam0", 2.0), ("phone-1", 9.0)):
        kp, est = _camera(rng, cam, 1.0, 0, 0.0)
        views.append(lk._View(kp, dataclasses.replace(est, reproj_err_px=err)))
    svc.views_for = lambda fr: views  # the cameras' views of this frame (no bus: the shedding alone)
    svc.publish = lambda key, payload: None
    svc.shedder.level = 2  # one calm frame does not step it down (MIN_CALM_FRAMES)
    svc._fuse(_lidar(rng, 1.0, 0))
    assert double.calls[-1][1] == [("cam0", 0)]
    st = svc.status_extra()
    assert st["cameras_shed"] == ["phone-1"] and "cameras not fused (shed): phone-1" in st["degraded"]
    assert st["views"]["phone-1"] == {"given": 0, "provisional": 0, "shed": 1} and st["views"]["cam0"]["given"] == 1
    svc.lidar_end.take_ended = lambda ready=None: True  # the LiDAR stream ends: level 0, no camera left out
    svc.flush = lambda: None  # (no inbox lanes in this test: nothing queued to fuse)
    svc.tick()
    assert svc.shedder.level == 0 and svc.status_extra()["cameras_shed"] == []
    svc.shedder.level = 0
    svc._fuse(_lidar(rng, 1.1, 1))
    assert svc.status_extra()["cameras_shed"] == [] and sorted(c for c, _ in double.calls[-1][1]) == ["cam0", "phone-1"]


def test_matching_delay_samples_come_from_fusable_estimates_of_a_settled_camera():
    """The late-camera rule judges a camera's steady matching: an estimate that is not fusable (``ambiguous``), or
    fusable in the camera's first ``settle_s`` of posed estimates (the refits after an acquisition), is no sample;
    4 slow fusable estimates of a settled camera make it late."""
    rng = np.random.default_rng(10)
    svc = FuserService(BusConfig(hub=lk.hub_endpoint()), wait_s=0.1, settle_s=2.0, factory=lk.DoubleFuser,
                       view_factory=lk._View)
    seq = iter(range(100))

    def pair(status="ok", delay_s=0.3):
        kp, est = _camera(rng, "phone-1", 1.0, next(seq), 0.0)
        svc._pair(kp, 10.0, dataclasses.replace(est, status=status), 10.0 + delay_s)

    svc.posed_since["phone-1"] = time.time()  # posed just now: settling
    for _ in range(6):
        pair("ambiguous")
        pair("ok")
    assert svc.late_cameras() == [] and svc.matching_delay("phone-1") == 0.0
    svc.posed_since["phone-1"] = time.time() - 2.5  # settled
    for _ in range(3):
        pair("ambiguous")
        pair("ok")
    assert svc.late_cameras() == []  # 3 samples: fewer than MATCH_DELAY_MIN_SAMPLES
    pair("ok")
    assert svc.late_cameras() == ["phone-1"] and abs(svc.matching_delay("phone-1") - 0.3) < 1e-9
    # late by its floor (10th percentile), not its median: of its last 16, 2 fast ones leave the floor beyond the wait
    # (0.16 s: np.quantile's linear interpolation between the 2nd and 3rd smallest), 3 bring it within (0.02 s)
    delays = [0.3] * 11 + [0.02, 0.3, 0.02]
    for d in delays:
        pair("ok", d)
    window = ([0.3] * 5 + delays)[-16:]
    assert abs(svc.matching_delay_floor("phone-1") - np.quantile(window, 0.1)) < 1e-9
    assert svc.late_cameras() == ["phone-1"] and svc.matching_delay_floor("phone-1") > svc.wait_s
    pair("ok", 0.02)
    assert abs(svc.matching_delay_floor("phone-1") - 0.02) < 1e-9 and svc.matching_delay("phone-1") > svc.wait_s
    assert svc.late_cameras() == []  # its median still 0.3 s: waited for (lag + wait), its fast views fused
    # it loses its pose: the old delay goes with it, and it is waited for through the re-acquisition
    _, lost = _camera(rng, "phone-1", 1.1, next(seq), 0.0)
    svc._track_pose(dataclasses.replace(lost, status="searching"), time.time())
    assert svc.late_cameras() == [] and svc.matching_delay("phone-1") == 0.0 and "phone-1" not in svc.posed_since


def test_a_camera_id_without_a_liveliness_token_is_forgotten_once_silent():
    """Camera ids come from outside: an id that never declared a token (or a straggler of a camera that left) is
    forgotten ORPHAN_CAMERA_S after it last sent anything, every table keyed by it with it; a camera with a token is
    kept however long it is silent (its token says it is there)."""
    from services.stages.fuser import ORPHAN_CAMERA_S

    rng = np.random.default_rng(11)
    svc = FuserService(BusConfig(hub=lk.hub_endpoint()), factory=lk.DoubleFuser, view_factory=lk._View)
    svc.flush = lambda: None  # (no inbox lanes in this test)
    for cam in ("ghost", "cam0"):
        kp, est = _camera(rng, cam, 1.0, 0, 0.0)
        svc._track_pose(est, time.time())
        svc._pair(kp, 10.0, est, 10.0)
        svc.est_wall[cam] = svc.last_seen[cam] = time.time() - ORPHAN_CAMERA_S - 1.0
    svc.alive["cam0"].add("instance-1")
    svc.tick()
    assert "ghost" not in svc.last_seen and "ghost" not in svc.est_wall and "ghost" not in svc.posed_since
    assert "cam0" in svc.last_seen and "cam0" in svc.est_wall


def test_a_frame_no_camera_waits_for_does_not_go_while_a_queued_view_for_it_sits_unread(monkeypatch):
    """cam0 is ``late`` (its estimates came 0.35 s after their keypoint frames, beyond the 0.3 s wait: not waited
    for), cam1 on time. Frames A and B wait for cam1; the worker is held fusing A while cam1's view passing B and then
    cam0's view of B's instant arrive. Once cam1's view is in, no camera B waits for is open, yet cam0's items still
    sit in the inbox: B is fused after they have been taken, with cam0's view. Before, the flush after cam1's estimate
    let B go (a frame every waited camera has passed went even with camera items queued; only the releases by time
    were held back) and cam0's view, there before B went, missed it: the joining phones' ``given_not_taken`` (an
    estimate queued 16 ms before its frame went and taken 125 ms after, ``docs/experiments/
    given-not-taken-2026-12-21f.md``). Ordered by the inbox (camera items in arrival order), never timed."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 60.0)  # the held worker must not make a camera look silent
    rng = np.random.default_rng(12)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = BlockingFuser(hold_seq=10)
    svc = FuserService(BusConfig(hub=hub), wait_s=0.3, max_dt_s=0.05, settle_s=0.0, factory=lambda: double,
                       view_factory=lk._View)
    th = _run(svc)
    try:
        toks = [declare_alive(s, "default", "camera", cam, "1-a") for cam in ("cam0", "cam1")]
        lk.wait_for(lambda: svc.alive_cameras() == {"cam0", "cam1"}, 10, what="both tokens at the fuser")
        for seq in range(fuser_mod.MATCH_DELAY_MIN_SAMPLES):  # cam0's matching delay: 0.35 s, beyond the wait
            kp, est = _camera(rng, "cam0", 0.5 + seq / 30, seq, 0.0)
            s.put(keys.camera_keypoints("default", "cam0"), schema.encode(kp))
            time.sleep(0.35)
            s.put(keys.camera_estimate("default", "cam0"), schema.encode(est))
        lk.wait_for(lambda: svc.late_cameras() == ["cam0"], 10, what="cam0 late")
        for seq, tc in enumerate((0.96, 0.98)):  # cam1 on the LiDAR's clock, up to t 0.98
            _put_camera(s, rng, "cam1", tc, seq, 0.0)
        lk.wait_for(lambda: _newest_seq(svc, "cam1") == 1, 5, what="cam1's views")
        for t, seq in ((1.0, 10), (1.1, 11)):  # A and B, waiting for cam1 (cam0 is late: not waited for)
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, seq)))
        lk.wait_for(lambda: svc.views.pending == 2, 5, what="A and B waiting for cam1")
        _put_camera(s, rng, "cam1", 1.02, 2, 0.0)  # passes A, whose fusion holds the worker
        lk.wait_for(double.holding.is_set, 5, what="the worker busy with A")
        _put_camera(s, rng, "cam1", 1.12, 3, 0.0)  # passes B: taken first (it came first)
        _put_camera(s, rng, "cam0", 1.11, 20, 0.0)  # cam0's view of B's instant, queued behind it
        lk.wait_for(lambda: sum(svc.inbox.sizes()[lane] for lane in fuser_mod.CAMERA_LANES) == 4, 5,
                    what="the two views' four items queued")
        assert svc.late_cameras() == ["cam0"]  # B waits for cam1 alone
        double.release.set()
        lk.wait_for(lambda: len(double.calls) == 2, 5, what="B fused")
        assert double.calls[0][:2] == (10, [("cam1", 1), ("cam1", 2)])
        # main: (11, [("cam1", 3)]), cam0's view still queued when B went
        assert double.calls[1][:2] == (11, [("cam0", 20), ("cam1", 3)])
        for tok in toks:
            tok.undeclare()
    finally:
        double.release.set()
        svc.stop()
        th.join(10)
        s.close()


def test_a_phone_stamped_on_the_lidar_time_base_is_waited_for_its_lag_before_the_matcher_observes_its_offset(
        monkeypatch):
    """A phone's frames are stamped on the LiDAR's time base through its clock sync (``t_lidar_base``, ``t_sigma_s``
    4 ms), so its offset is 0 from the start; each reaches the fuser after the next LiDAR frame. Its
    estimates carry offset 0 and no observed offset yet (``clock_residual_s`` NaN: the matcher's first refit and its
    arrival residual come later): fusable, and lag samples too, so the LiDAR frames wait for the phone and are fused
    with its views from its first view on. Before (2026-12-21), a NaN residual gave no sample: lag 0, the phone
    (settling) was not waited for at all and none of its views reached a LiDAR frame (the Chromium phones' first
    2.7-3.3 s of fusable estimates). phone-2 (own clock, no ``t_sigma_s``), phone-3 (``t_sigma_s`` but on its own
    clock: a phone before the LiDAR declared its time base) and phone-4 (on the base, a poor sync: sigma 1 s) declare
    nothing and give no sample under a NaN residual. Counted, not timed: each item is sent once the fuser has taken
    the one before, the LiDAR period is 2 s of LiDAR time (the phone's lag is 2 s by count, whatever the wall time
    between sends: a frame waits that long for a view sent one LiDAR frame and four camera views later), and a frame
    that waits for the phone goes when its view passes it."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 60.0)  # a slow sender must not make a phone look silent
    rng = np.random.default_rng(13)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    double = RecordingFuser()
    wait_s = 0.1
    svc = FuserService(BusConfig(hub=hub), wait_s=wait_s, max_dt_s=0.05, max_camera_lag_s=5.0, shedding=False,
                       factory=lambda: double, view_factory=lk._View)
    th = _run(svc)
    phones = {"phone-1": (0.004, True), "phone-2": (None, False), "phone-3": (0.004, False), "phone-4": (1.0, True)}

    def put_phones(k):  # each phone's view of LiDAR frame k (10 ms after it); paired at the fuser before returning
        for i, (cam, (t_sigma_s, on_base)) in enumerate(phones.items()):
            kp, est = _camera(rng, cam, 1.0 + period * k + 0.01 * (i + 1), k, 0.0, float("nan"))
            kp = dataclasses.replace(kp, t_sigma_s=t_sigma_s, t_lidar_base=on_base)
            s.put(keys.camera_keypoints("default", cam), schema.encode(kp))
            s.put(keys.camera_estimate("default", cam), schema.encode(est))
            lk.wait_for(lambda cam=cam: _newest_seq(svc, cam) == k, 10, every=0.005, what=f"{cam}'s view {k}")

    try:
        toks = [declare_alive(s, "default", "camera", cam, "1-a") for cam in phones]
        lk.wait_for(lambda: svc.alive_cameras() == set(phones), 10, what="the tokens at the fuser")
        lag_frames, n, period = 1, 20, 2.0
        for k in range(n):
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0 + period * k, k)))
            lk.wait_for(lambda k=k: svc.views.pending + len(double.calls) == k + 1, 10, every=0.005,
                        what=f"LiDAR frame {k} taken")
            if k >= lag_frames:
                put_phones(k - lag_frames)
        for k in range(n - lag_frames, n):  # the phones' last views
            put_phones(k)
        lk.wait_for(lambda: len(double.calls) == n, 10, what="every LiDAR frame fused")
        assert svc.views.lag("phone-1") > wait_s  # measured from its first view: 2 s by count
        for cam in ("phone-2", "phone-3", "phone-4"):  # nothing declares their offset: no sample before the matcher's
            assert svc.views.lag(cam) == 0.0, cam
        with_phone = [seq for seq, views, _ in double.calls if ("phone-1", seq) in views]
        # main (2026-12-21): [] (lag 0: not waited for). Frames 0-1 went before the phone's first sample (view 0,
        # sent after frame 1); every later frame waited for the phone's view of its instant and has it
        assert with_phone[-(n - lag_frames - 1):] == list(range(lag_frames + 1, n)), double.calls
        for tok in toks:
            tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_declared_offset_needs_the_lidar_time_base_a_tight_sigma_and_offset_zero():
    """``declared_offset_known``: a stamp declares the offset (0) only on the LiDAR's time base, with a sigma whose
    3-sigma bound is within the tolerance, and with the offset in use 0 within it."""
    from services.stages.fuser import declared_offset_known

    rng = np.random.default_rng(14)
    kp, est = _camera(rng, "phone-1", 5.0, 0, 0.0, float("nan"))
    on = dataclasses.replace(kp, t_sigma_s=0.004, t_lidar_base=True)
    assert declared_offset_known(est, on, 0.03)  # 3 * 4 ms + 1 ms = 13 ms <= 30 ms
    assert not declared_offset_known(est, dataclasses.replace(on, t_lidar_base=False), 0.03)  # its own clock
    assert not declared_offset_known(est, dataclasses.replace(on, t_sigma_s=None), 0.03)  # unknown uncertainty
    assert not declared_offset_known(est, dataclasses.replace(on, t_sigma_s=1.0), 0.03)  # 3 s bound: a poor sync
    assert not declared_offset_known(est, on, 0.01)  # 13 ms > 10 ms
    moved = dataclasses.replace(est, clock_offset_s=0.02)  # the matcher moved it: 20 ms > 13 ms from 0
    assert not declared_offset_known(moved, on, 0.03)
    assert declared_offset_known(dataclasses.replace(est, clock_offset_s=0.012), on, 0.03)  # within 13 ms


def test_a_steady_stream_of_camera_items_does_not_hold_a_frame_beyond_those_queued_when_it_could_go(monkeypatch):
    """The worker is held fusing frame A while cam0's view passing frame B (cam0 the only camera B waits for; its wait
    is 30 s, so only that view lets it go) and the first item pair of a flooding camera (cam1, no token) queue. Each
    cam1 view the worker takes sends the next (the fuser's view factory puts it and returns once it is queued): the
    camera lanes are never empty while the flood lasts (``flood`` pairs). B could go once cam0's view was taken; it is
    held for the cam1 items queued by then, not for those that came after: it is fused with cam0's view while the
    flood goes on. Before (2026-12-22, no frame while any camera item was queued), B went only once the flood had
    ended: output froze under a steady backlog. Ordered by the worker itself, never timed."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 60.0)  # the held worker must not make cam0 look silent
    rng = np.random.default_rng(15)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    flood, sent = 40, [0]

    def queued():
        return sum(svc.inbox.sizes()[lane] for lane in fuser_mod.CAMERA_LANES)

    class StreamFuser(BlockingFuser):  # records, per frame, the flood pairs sent so far and the camera items queued
        def process(self, lidar, views):
            self.seen = getattr(self, "seen", {})
            self.seen[lidar.seq] = (sent[0], queued())
            return super().process(lidar, views)

    def view_factory(kp, est):  # on the worker: each cam1 view taken sends the next pair, queued before it goes on
        if est.camera_id == "cam1" and sent[0] < flood:
            sent[0] += 1
            before = queued()
            _put_camera(s, rng, "cam1", 2.0 + sent[0] / 30, sent[0], 0.0)
            lk.wait_for(lambda: queued() >= before + 2, 10, every=0.001, what="the next cam1 pair queued")
        return lk._View(kp, est)

    double = StreamFuser(hold_seq=10)
    svc = FuserService(BusConfig(hub=hub), wait_s=30.0, max_dt_s=0.05, settle_s=0.0, shedding=False,
                       factory=lambda: double, view_factory=view_factory)
    th = _run(svc)
    try:
        tok = declare_alive(s, "default", "camera", "cam0", "1-a")
        lk.wait_for(lambda: svc.alive_cameras() == {"cam0"}, 10, what="cam0's token at the fuser")
        for seq, tc in enumerate((0.76, 0.78)):  # cam0's clock 0.2 s behind: LiDAR t 0.96, 0.98
            _put_camera(s, rng, "cam0", tc, seq, 0.2)
        lk.wait_for(lambda: _newest_seq(svc, "cam0") == 1, 5, what="cam0's views")
        for t, seq in ((1.0, 10), (1.1, 11)):  # A and B, waiting for cam0
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, t, seq)))
        lk.wait_for(lambda: svc.views.pending == 2, 5, what="A and B waiting for cam0")
        _put_camera(s, rng, "cam0", 0.82, 2, 0.2)  # LiDAR t 1.02: passes A, whose fusion holds the worker
        lk.wait_for(double.holding.is_set, 5, what="the worker busy with A")
        _put_camera(s, rng, "cam0", 0.92, 3, 0.2)  # LiDAR t 1.12: passes B
        _put_camera(s, rng, "cam1", 2.0, 0, 0.0)  # the flood's first pair, behind it
        lk.wait_for(lambda: queued() == 4, 5, what="the four items queued")
        double.release.set()
        lk.wait_for(lambda: len(double.calls) == 2, 20, what="B fused")
        assert double.calls[1][:2] == (11, [("cam0", 3)])
        n_sent, n_queued = double.seen[11]
        # main: (40, 0), B went once the flood had ended and the lanes were empty
        assert n_sent < flood and n_queued > 0, double.seen
        lk.wait_for(lambda: sent[0] == flood and queued() == 0, 20, what="the flood taken")
        tok.undeclare()
    finally:
        double.release.set()
        svc.stop()
        th.join(10)
        s.close()


def _offline_fuser(monkeypatch, **kw):
    """A FuserService around a RecordingFuser that is handed its inbox items directly (:meth:`FuserService.handle`:
    no bus, no worker thread); what it publishes is kept in ``published``. Its waits (``wait_s``, default 1e6 s) and
    the staleness of a camera (``STALE_CAMERA_S``) are far beyond the test, so a frame goes only when the cameras it
    waits for have passed it: the order of the items decides, never the clock."""
    import services.stages.fuser as fuser_mod

    monkeypatch.setattr(fuser_mod, "STALE_CAMERA_S", 1e9)
    double = RecordingFuser()
    svc = FuserService(BusConfig(), **{"wait_s": 1e6, "max_dt_s": 0.05, "settle_s": 0.0, **kw},
                       factory=lambda: double, view_factory=lk._View)
    monkeypatch.setattr(svc, "subscribe", lambda *a, **k: None)
    monkeypatch.setattr(svc, "subscribe_liveliness", lambda *a, **k: None)
    svc.setup()  # the inbox lanes
    published = []
    monkeypatch.setattr(svc, "publish", lambda key, payload, source=None: published.append(key))
    return svc, double, published


def _hand(svc, *frames, t_recv: float) -> None:
    """Hand frames to the service as inbox items received at ``t_recv`` (wall s), in order."""
    from services.bus.inbox import Item

    for fr in frames:
        if isinstance(fr, LidarPersons):
            item = Item("lidar", keys.lidar_persons("default", fr.sensor_id), schema.encode(fr), t_recv)
        elif isinstance(fr, CameraKeypoints):
            item = Item("keypoints", keys.camera_keypoints("default", fr.camera_id), schema.encode(fr), t_recv)
        else:
            item = Item("estimate", keys.camera_estimate("default", fr.camera_id), schema.encode(fr), t_recv)
        svc.handle(item)


def test_a_phone_view_just_after_a_frame_is_fused_though_its_first_frames_were_stamped_on_the_host_clock(
        monkeypatch):
    """A phone that joins before the camera ingestor has the LiDAR's declared time base sends its first frames
    stamped on the host clock (t ~1.8e9 s, ``t_lidar_base`` false; the matcher: ``no_solution``), the next ones on
    the LiDAR's base. Its views come 8 a second, 48 ms after the LiDAR frames of their instants. LiDAR frame F (t 1.0)
    waits for the phone; its view at 1.048 passes F and F goes with it: the phone's nearest view after F (the one
    before, 0.923, is 77 ms off: beyond max_dt). Before (2026-12-22) the "after" view was the first in arrival order
    with t_lidar beyond F, the host-clock one, left out by max_dt: F went with no view of the phone, and so did every
    frame for the phone's next 64 views (its history) whose view was after it: the joining phones' ``given_not_taken``
    with phase +43..+50 ms (docs/experiments/phone-take-2026-12-22.md). Ordered by the items, never timed."""
    rng = np.random.default_rng(20)
    svc, double, published = _offline_fuser(monkeypatch)
    svc._on_alive(keys.alive("default", "camera", "phone-1", "1-a"), True)
    now = time.time()
    t_host = 1.797e9  # the host clock, s
    kp0 = CameraKeypoints("phone-1", t_host, 0, (640, 480), rng.uniform(0, 600, (2, 17, 2)), np.full((2, 17), 0.9), K)
    est0 = CameraEstimate("phone-1", t_host, t_host, 0, np.zeros((0, 2), int), np.zeros(0), np.zeros(0, int), None,
                          None, K, (640, 480), 0.0, status="no_solution")
    _hand(svc, kp0, est0, t_recv=now)
    for seq, tc in ((1, 0.798), (2, 0.923)):  # on the LiDAR's time base, offset 0 (observed: not provisional)
        _hand(svc, *_camera(rng, "phone-1", tc, seq, 0.0), t_recv=now)
    _hand(svc, _lidar(rng, 1.0, 10), t_recv=now)
    assert double.calls == [] and svc.views.pending == 1  # F waits for the phone (its newest view is 0.923)
    _hand(svc, *_camera(rng, "phone-1", 1.048, 3, 0.0), t_recv=now)
    assert [c[:2] for c in double.calls] == [(10, [("phone-1", 3)])]  # main: [(10, [])]
    assert published == [keys.fused_joints("default")]
