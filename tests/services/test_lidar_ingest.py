"""lidar-ingest as a real process: replayed and synthetic frames arrive unchanged, paced in real time."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from services import keys  # noqa: E402
from services.bus import parse_alive  # noqa: E402


def _tokens(session, site="default"):
    got = {}

    def cb(s):
        p = parse_alive(str(s.key_expr))
        if p:
            got[p[:2]] = str(s.kind)
    sub = session.liveliness().declare_subscriber(keys.alive(site, "*", "*", "*"), cb, history=True)
    return got, sub


def test_replay_publishes_every_frame_unchanged_at_its_time(tmp_path):
    truth = lk.make_recording(tmp_path / "rec", seconds=3.0, persons=2, cameras=(), seed=1)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.lidar_persons("default"))
    toks, tsub = _tokens(s)
    p = None
    try:
        p = lk.Proc(["lidar-ingest", "--hub", hub, "--replay", str(tmp_path / "rec"), "--epoch",
                     repr(time.time() + 4.0)], name="lidar-ingest", logdir=tmp_path)
        lk.wait_for(lambda: len(col) >= len(truth["t"]), 30, what="all LiDAR frames")
        assert toks[("lidar", "lidar0")] == "SampleKind.PUT"
        items = list(col.items)
        st = lk.latest_status(s, "default", "lidar-ingest")
        epoch = st["time_base"]["epoch_wall"]
        assert [fr.seq for _, fr, _ in items] == list(range(len(truth["t"])))
        for _, fr, _ in items:
            np.testing.assert_allclose(fr.joints, truth["joints"][fr.seq], atol=1e-5)  # float32 on the wire
            np.testing.assert_array_equal(fr.track_ids, truth["ids"])
        late = np.array([w - (epoch + fr.t) for _, fr, w in items])
        # paced: never early (beyond 10 ms of sleep granularity), p90 under 100 ms late on 2 loaded cores
        assert late.min() > -0.01 and np.percentile(late, 90) < 0.1
    finally:
        if p is not None:
            p.stop()
        tsub.undeclare()
        s.close()


def test_synthetic_scene_frames_match_the_scene(tmp_path):
    from freecap_core.synthetic import build_scene

    scene = build_scene("single_walker", seed=2, seconds=2.0)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.lidar_persons("default"))
    p = None
    try:
        p = lk.Proc(["lidar-ingest", "--hub", hub, "--scene", "single_walker", "--seed", "2", "--seconds", "2",
                     "--epoch", repr(time.time() + 5.0)], name="lidar-ingest-syn", logdir=tmp_path)
        n = len(scene.lidar_t)
        lk.wait_for(lambda: len(col) >= n, 40, what="the scene's LiDAR frames")
        for fr in col.frames():
            ref = scene.lidar_persons(fr.seq)
            np.testing.assert_allclose(fr.joints, ref.joints, atol=1e-5)
            assert fr.t == ref.t
    finally:
        if p is not None:
            p.stop()
        s.close()
