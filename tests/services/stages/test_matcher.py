"""matcher service in-process over real Zenoh: per-camera matchers follow liveliness; shards split cameras."""

from __future__ import annotations

import os
import sys
import threading
import time
import zlib
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import CameraKeypoints, LidarPersons  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig, declare_alive  # noqa: E402
from services.stages.matcher import MatcherService, shard_of  # noqa: E402

K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def _run(svc):
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
    th.start()
    lk.wait_for(lambda: svc.session is not None and len(svc._subs) >= 3, 20, what="matcher up")
    time.sleep(0.3)
    return th


def _lidar(rng, t, seq, ids):
    j = rng.normal(size=(len(ids), 24, 3))
    return LidarPersons("lidar0", t, seq, np.array(ids), j, np.ones((len(ids), 24)), j.mean(1))


def _kp(rng, cam, t, seq, d):
    return CameraKeypoints(cam, t, seq, (640, 480), rng.uniform(0, 600, size=(d, 17, 2)), np.full((d, 17), 0.9), K)


def test_shard_is_a_stable_hash():
    assert shard_of("cam0", 4) == zlib.crc32(b"cam0") % 4
    assert {shard_of(f"cam{i}", 3) for i in range(30)} == {0, 1, 2}


def test_camera_liveliness_creates_and_drops_its_matcher():
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    made: list[str] = []

    def factory(cam):
        made.append(cam)
        return lk.DoubleMatcher(cam)

    svc = MatcherService(BusConfig(hub=hub), factory=factory)
    th = _run(svc)
    try:
        tok = declare_alive(s, "default", "camera", "phone-1", "77-aa")
        time.sleep(0.5)
        assert "phone-1" not in svc.matchers  # a token alone creates nothing ...
        s.put(keys.camera_keypoints("default", "phone-1"),
              schema.encode(_kp(np.random.default_rng(0), "phone-1", 1.0, 1, 1)))
        lk.wait_for(lambda: "phone-1" in svc.matchers, 5, what="matcher created on the first valid frame")
        t_gone = time.time()
        tok.undeclare()
        lk.wait_for(lambda: "phone-1" not in svc.matchers, 5, what="matcher dropped")
        assert time.time() - t_gone < 2.0  # the target for a camera that leaves
        assert made == ["phone-1"]
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_two_shards_split_the_cameras_and_estimates_match_the_lidar_tracks():
    rng = np.random.default_rng(1)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svcs = [MatcherService(BusConfig(hub=hub), shard=(i, 2), factory=lk.DoubleMatcher) for i in range(2)]
    ths = [_run(v) for v in svcs]
    try:
        est = lk.Collector(s, keys.camera_estimate("default"))
        cams = [f"cam{i}" for i in range(6)]
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 10, [4, 9, 11])))
        time.sleep(0.2)
        for c in cams:
            s.put(keys.camera_keypoints("default", c), schema.encode(_kp(rng, c, 1.01, 3, 2)))
        lk.wait_for(lambda: len(est) >= len(cams), 10, what="one estimate per camera")
        time.sleep(0.3)
        frames = est.frames()
        assert sorted(f.camera_id for f in frames) == cams  # each camera handled exactly once
        for i, v in enumerate(svcs):
            assert set(v.matchers) == {c for c in cams if shard_of(c, 2) == i}
        for f in frames:  # the double pairs detection i with the i-th LiDAR track of the latest frame
            np.testing.assert_array_equal(f.matches, [[4, 0], [9, 1]])
            assert f.seq == 3 and f.t == 1.01
    finally:
        for v in svcs:
            v.stop()
        for th in ths:
            th.join(10)
        s.close()


def test_matching_config_option(tmp_path):
    # --matching-config FILE: a bad file is refused before the service starts (exit 2); a good one configures
    # every matcher the service creates; `freecap up` passes it on to each matcher child
    import argparse

    from freecap_core.matching import load_matching_config
    from services.stages import matcher as svc
    from services.supervisor import system_specs

    p = argparse.ArgumentParser()
    svc.add_arguments(p)
    bad = tmp_path / "bad.toml"
    bad.write_text("[tracking]\nnope = 1\n")
    assert svc.main(p.parse_args(["--matching-config", str(bad)])) == 2
    good = tmp_path / "good.toml"
    good.write_text("[tracking]\nlost_after_s = 0.8\n")
    m = svc.matcher_factory(load_matching_config(good))("cam0")
    assert m.config.tracking.lost_after_s == 0.8
    specs, _ = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), epoch=10.0, matchers=2,
                            matcher_args=("--matching-config", str(good)))
    argvs = [s.argv for s in specs if s.name.startswith("matcher")]
    assert len(argvs) == 2 and all(a[-2:] == ("--matching-config", str(good)) for a in argvs)


def test_300_cameras_joining_and_leaving_leave_no_residue_and_the_301st_works():
    """The issue's finding: lanes kept every camera id ever seen and refused the 257th; 1,000 tokens
    without frames created 1,072 matchers. Now: 300 phones come (token + frames) and go in waves, plus
    1,000 tokens that never send a frame; afterwards no matcher, lane entry, counter or estimate of any
    of them remains in the matcher or the gateway, and camera 301 gets its estimate."""
    from fastapi.testclient import TestClient

    from services.gateway.app import GatewayConfig, create_app

    rng = np.random.default_rng(7)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = MatcherService(BusConfig(hub=hub), factory=lk.DoubleMatcher)
    th = _run(svc)
    try:
        with TestClient(create_app(GatewayConfig(bus=BusConfig(hub=hub))), base_url="http://127.0.0.1") as gw:
            est = lk.Collector(s, keys.camera_estimate("default"))
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 1, [1, 2])))
            idle = [declare_alive(s, "default", "camera", f"idle-{i}", "1-aa") for i in range(1000)]
            for wave in range(10):
                cams = [f"phone-{wave * 30 + i}" for i in range(30)]
                toks = [declare_alive(s, "default", "camera", c, "1-aa") for c in cams]
                for seq in range(3):
                    for c in cams:
                        s.put(keys.camera_keypoints("default", c), schema.encode(_kp(rng, c, 1.0 + seq / 30, seq, 1)))
                lk.wait_for(lambda cams=cams: {f.camera_id for f in est.frames()} >= set(cams), 20,
                            what=f"estimates of wave {wave}")
                for t in toks:
                    t.undeclare()
            assert not svc.matchers.keys() & {f"idle-{i}" for i in range(1000)}  # tokens alone: no matcher
            for t in idle:
                t.undeclare()

            def clean():
                st = svc.status()
                srcs = [k for kind in ("in", "out", "dropped", "bad") for k in st["counters"][kind] if "phone-" in k]
                gst = gw.get("/status").json()
                gsrcs = [k for kind in ("in", "dropped", "bad") for k in gst["gateway"]["counters"][kind]
                         if "phone-" in k]
                return (not svc.matchers and not svc.last_estimate and not svc.fed_wall and not svc.alive
                        and not svc.inbox.keys_of("camera") and not srcs
                        and not gst["cameras"] and not gsrcs
                        and "phone-" not in gw.get("/metrics").text) or None  # the matcher's next status
            try:
                lk.wait_for(clean, 10, what="no residue of 1,300 cameras")
            except TimeoutError:
                st = svc.status()
                gst = gw.get("/status").json()
                raise AssertionError(repr(dict(m=list(svc.matchers)[:5], le=list(svc.last_estimate)[:5], fw=list(svc.fed_wall)[:5],
                                               al=list(svc.alive)[:5], lane=svc.inbox.keys_of("camera")[:5],
                                               c={k: list(v)[:5] for k, v in st["counters"].items()},
                                               gc=[c["camera_id"] for c in gst["cameras"]][:5],
                                               gcn={k: list(v)[:5] for k, v in gst["gateway"]["counters"].items()}))) from None
            # the 301st camera works
            s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 2.0, 2, [1, 2])))
            tok = declare_alive(s, "default", "camera", "phone-300", "1-aa")
            s.put(keys.camera_keypoints("default", "phone-300"), schema.encode(_kp(rng, "phone-300", 2.0, 1, 1)))
            lk.wait_for(lambda: any(f.camera_id == "phone-300" for f in est.frames()), 10, what="camera 301")
            assert svc.counters.get("dropped", "camera/phone-300") == 0
            tok.undeclare()
    finally:
        svc.stop()
        th.join(10)
        s.close()


def test_a_camera_whose_frames_are_all_dropped_is_flagged():
    from fastapi.testclient import TestClient

    from services.gateway.app import GatewayConfig, create_app

    rng = np.random.default_rng(8)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    release, blocked = threading.Event(), threading.Event()

    class Stuck(lk.DoubleMatcher):  # a matcher that never finishes its first frame
        def process(self, kp):
            blocked.set()
            release.wait(30)
            return super().process(kp)

    svc = MatcherService(BusConfig(hub=hub), factory=Stuck, camera_queue=2)
    th = _run(svc)
    try:
        with TestClient(create_app(GatewayConfig(bus=BusConfig(hub=hub))), base_url="http://127.0.0.1") as gw:
            tok = declare_alive(s, "default", "camera", "slow", "1-aa")
            s.put(keys.camera_keypoints("default", "slow"), schema.encode(_kp(rng, "slow", 1.0, 0, 1)))
            lk.wait_for(blocked.is_set, 5, what="the stuck matcher")

            def flagged():
                for seq in range(1, 6):  # everything after the first frame piles up and is dropped
                    s.put(keys.camera_keypoints("default", "slow"), schema.encode(_kp(rng, "slow", 1.0 + seq, seq, 1)))
                cams = {c["camera_id"]: c for c in gw.get("/status").json()["cameras"]}
                return cams.get("slow", {}).get("status") == "starved" and cams["slow"]
            cam = lk.wait_for(flagged, 15, every=0.2, what="the camera flagged in /status")
            assert cam["all_frames_dropped"] is True
            tok.undeclare()
    finally:
        release.set()
        svc.stop()
        th.join(10)
        s.close()


def _nice_of_threads(pid: int) -> set[int]:
    """The niceness of every thread of a process (``/proc/<pid>/task/*/stat`` field 19)."""
    out = set()
    for tid in os.listdir(f"/proc/{pid}/task"):
        with open(f"/proc/{pid}/task/{tid}/stat") as f:
            out.add(int(f.read().rpartition(")")[2].split()[16]))
    return out


def test_a_matcher_behind_sheds_stale_frames_for_each_cameras_newest_at_a_lower_cpu_priority(tmp_path):
    """A matcher process stuck on a frame (a blocking refit) while a camera's frames queue: when it resumes it
    matches the camera's newest frame, sheds the older ones (counted `shed`, not `dropped`, and said in its
    status), and keeps another camera's single frame; it and its transport's threads run at the lower priority."""
    from services.bus.service import decode_status

    rng = np.random.default_rng(9)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    gate = tmp_path / "go"
    statuses: list = []
    sub = s.declare_subscriber(keys.status("default", "matcher"),
                               lambda smp: statuses.append(decode_status(smp.payload.to_bytes())))
    est = lk.Collector(s, keys.camera_estimate("default"))
    p = lk.Proc(["matcher", "--hub", hub, "--nice", "3"], name="matcher", double=True, logdir=str(tmp_path),
                env={"LIVEKIT_MATCHER_GATE": str(gate)})
    try:
        lk.wait_services(s, "default", ["matcher"])
        assert _nice_of_threads(p.pid) == {min(19, os.nice(0) + 3)}, p.output()  # Zenoh's threads inherit it
        toks = [declare_alive(s, "default", "camera", c, "1-aa") for c in ("cam0", "cam1")]
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 1, [4, 9])))

        def counted(cam, n):
            def ok():
                st = statuses[-1] if statuses else {}
                return st and st["counters"]["in"].get(f"camera/{cam}", 0) >= n and not st["queues"].get("camera")
            return ok
        s.put(keys.camera_keypoints("default", "cam0"), schema.encode(_kp(rng, "cam0", 1.0, 0, 2)))
        lk.wait_for(counted("cam0", 1), 20, what="the first frame taken (and held)")
        for seq in (1, 2, 3):
            s.put(keys.camera_keypoints("default", "cam0"), schema.encode(_kp(rng, "cam0", 1.0 + seq / 30, seq, 2)))
        s.put(keys.camera_keypoints("default", "cam1"), schema.encode(_kp(rng, "cam1", 1.05, 0, 2)))
        lk.wait_for(lambda: statuses and statuses[-1]["queues"].get("camera") == 4, 20, what="4 frames queued")
        gate.touch()
        lk.wait_for(lambda: {(f.camera_id, f.seq) for f in est.frames()} >= {("cam0", 3), ("cam1", 0)}, 20,
                    what="the newest frames matched")
        got = [(f.camera_id, f.seq) for f in est.frames()]
        assert got == [("cam0", 0), ("cam0", 3), ("cam1", 0)]  # cam0's 1 and 2 shed: never matched
        lk.wait_for(lambda: statuses[-1]["counters"]["out"].get("camera/cam0") == 2, 10,
                    what="the status after the frames")
        c = statuses[-1]["counters"]
        assert c["shed"].get("camera/cam0") == 2 and not c["dropped"].get("camera/cam0")
        assert not c["shed"].get("camera/cam1")
        assert any("camera frames shed: 2" in " ".join(st.get("extra", st).get("degraded", [])) for st in statuses)
        for t in toks:
            t.undeclare()
    finally:
        p.stop()
        sub.undeclare()
        s.close()


def test_a_matcher_s_deferred_work_waits_while_a_frame_is_queued():
    """The estimate is published first; the matcher's deferred work (``CameraMatcher.finish``: a refit's slice) runs
    in pieces, only while no frame waits, so another camera's frame or a LiDAR frame waits at most for one piece."""

    class Deferring:
        finished = 0
        pieces = 0

        def finish(self, max_steps=None):  # two pieces
            self.pieces += 1
            self.finished += self.pieces == 2
            return self.pieces == 2

    svc = MatcherService(BusConfig(hub="tcp/127.0.0.1:1"))
    svc.lane("camera", policy="keyed", maxlen=4, priority=1, stale_s=0.0)
    m = svc._pending["cam0"] = Deferring()
    assert svc.next_deadline() is not None  # the worker wakes for it
    svc.inbox.put("camera", keys.camera_keypoints("default", "cam1"), b"")
    assert svc.finish_pending() == 0 and m.finished == 0  # cam1's frame first
    assert svc.inbox.get(timeout=0) is not None
    assert svc.finish_pending() == 1 and (m.pieces, m.finished) == (2, 1)
    assert svc.next_deadline() is None and svc.finish_pending() == 0
    # a queued LiDAR frame is taken first too (the LiDAR lane is the matcher's first priority)
    svc.lane("lidar", policy="fifo", maxlen=4, priority=0)
    m2 = svc._pending["cam0"] = Deferring()
    svc.inbox.put("lidar", keys.lidar_persons("default", "lidar0"), b"")
    assert svc.finish_pending() == 0 and m2.pieces == 0
    assert svc.inbox.get(timeout=0) is not None
    assert svc.finish_pending() == 1
    # a camera that is forgotten takes its deferred work with it
    svc._pending["cam0"] = Deferring()
    svc._forget("cam0", "left")
    assert svc.next_deadline() is None


def test_the_hop_marks_give_each_estimate_s_thread_cpu_beside_its_wall(tmp_path):
    """The ``cpu`` mark is ``start`` plus the match's thread CPU: a matcher that burns at least 30 ms of CPU in its
    estimate shows at least that much between ``start`` and ``cpu``, for its camera frame (issue 20: CPU vs wall)."""
    from services.bus.hoptrace import HopTrace
    from services.bus.inbox import Item

    burn_s = 0.03

    class Burning(lk.DoubleMatcher):
        def estimate(self, kp):
            c0 = time.thread_time()
            while time.thread_time() - c0 < burn_s:
                pass
            return self.process(kp)

    svc = MatcherService(BusConfig(hub="tcp/127.0.0.1:1"), factory=Burning)
    svc.hops = HopTrace(tmp_path, "matcher", "0")
    svc.publish = lambda key, payload, source=None: None  # no session: the estimate goes nowhere
    rng = np.random.default_rng(0)
    svc.handle(Item("lidar", keys.lidar_persons("default", "lidar0"), schema.encode(_lidar(rng, 1.0, 0, [4, 7])),
                    time.time()))
    fr = _kp(rng, "cam0", 1.0, 3, 2)
    svc.handle(Item("camera", keys.camera_keypoints("default", "cam0"), schema.encode(fr), time.time()))
    marks = {ev: (src, seq, w) for ev, src, seq, _t, w in svc.hops.marks}
    assert set(marks) == {"recv", "start", "publish", "cpu"}
    assert marks["cpu"][:2] == ("cam0", 3) and marks["start"][:2] == ("cam0", 3)
    assert marks["cpu"][2] - marks["start"][2] >= burn_s
