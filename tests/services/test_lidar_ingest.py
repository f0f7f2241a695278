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


def test_replay_paces_camera_frames_at_their_lidar_time(tmp_path):
    """Camera frames carry their own clock: a replay must publish them at t_camera + clock offset."""
    from freecap_core.frames import CameraKeypoints
    from services.lidar_ingest import paced, recording_clock_offsets
    from services.recording import Recording, RecordingWriter

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    with RecordingWriter(tmp_path / "r", metadata={"config": {"cameras": [{"id": "cam3", "clock_offset_s": 0.18}]},
                                                   "camera_clock_offsets_s": {"cam9": -0.1}}) as w:
        w.append("camera.cam3.keypoints", CameraKeypoints("cam3", 0.02, 0, (640, 480), np.zeros((0, 17, 2)),
                                                          np.zeros((0, 17)), K))
    offs = recording_clock_offsets(Recording(tmp_path / "r"))
    assert offs == {"cam3": 0.18, "cam9": -0.1}
    fr = next(Recording(tmp_path / "r").iter_frames("camera.cam3.keypoints"))
    epoch = time.time() + 0.1
    out = list(paced(iter([fr]), epoch=epoch, t0=0.0, stop=lambda: False, camera_offsets=offs))
    # LiDAR time of the frame = 0.02 + 0.18 = 0.2 s: published at epoch + 0.2 (not epoch + 0.02); 50 ms slack
    assert out == [fr] and abs(time.time() - (epoch + 0.2)) < 0.05
