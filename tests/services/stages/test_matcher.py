"""matcher service in-process over real Zenoh: per-camera matchers follow liveliness; shards split cameras."""

from __future__ import annotations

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
        lk.wait_for(lambda: "phone-1" in svc.matchers, 5, what="matcher created on the token alone")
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
