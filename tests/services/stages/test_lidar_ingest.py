"""lidar-ingest as a real process: replayed and synthetic frames arrive unchanged, paced in real time."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.session import parse_alive  # noqa: E402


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
        gate = lk.StartGate(tmp_path)
        p = lk.Proc(["lidar-ingest", "--hub", hub, "--replay", str(tmp_path / "rec"), *gate.argv],
                    name="lidar-ingest", logdir=tmp_path)
        gate.open(s, instances={"lidar-ingest": 1})
        lk.wait_for(lambda: toks.get(("lidar", "lidar0")) == "SampleKind.PUT", 30, what="the sensor's token")
        lk.wait_for(lambda: len(col) >= len(truth["t"]), 30, what="all LiDAR frames")
        # the sensor's token lasts while it streams: withdrawn once the replay ended, the service's stays
        lk.wait_for(lambda: toks.get(("lidar", "lidar0")) == "SampleKind.DELETE", 10, what="the token withdrawn")
        assert toks[("service", "lidar-ingest")] == "SampleKind.PUT"
        items = list(col.items)
        st = lk.latest_status(s, "default", "lidar-ingest")
        epoch = st["lidar_time_base"]["epoch_wall"]
        assert [fr.seq for _, fr, _ in items] == list(range(len(truth["t"])))
        for _, fr, _ in items:
            np.testing.assert_allclose(fr.joints, truth["joints"][fr.seq], atol=1e-5)  # float32 on the wire
            np.testing.assert_array_equal(fr.track_ids, truth["ids"])
        late = np.array([w - (epoch + fr.t) for _, fr, w in items])
        # paced: never early (beyond 10 ms of sleep granularity), and on time: p50 under 100 ms late even on
        # 2 loaded cores (one frame may wait for the scheduler much longer)
        assert late.min() > -0.01 and np.percentile(late, 50) < 0.1, np.round(late, 3)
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
        gate = lk.StartGate(tmp_path)
        p = lk.Proc(["lidar-ingest", "--hub", hub, "--scene", "single_walker", "--seed", "2", "--seconds", "2",
                     *gate.argv], name="lidar-ingest-syn", logdir=tmp_path)
        gate.open(s, instances={"lidar-ingest": 1})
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
    from services.bus.recording import Recording, RecordingWriter
    from services.sources.replay import paced, recording_clock_offsets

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


def _status_once(session, service, done):
    """A ``wait_for`` predicate: ``service``'s latest status (session "default") once ``done(status)`` holds, else None."""

    def poll():
        st = lk.latest_status(session, "default", service)
        return st if st and done(st) else None

    return poll


def test_live_udp_lidar_runs_the_pose_stage_and_counts_truncated_packets(tmp_path):
    """--lidar udp:PORT: FreeCap point frames of a synthetic scene's sweeps -> LidarPersons; a truncated
    datagram is dropped and counted in the status, the stream carries on. The frames carry the stage's facing
    evidence (``facing_llr``), and the fuser, over the same bus, gets it for its cameras' test (its status'
    ``camera_facing.lidar_prior``)."""
    import socket

    from freecap_core.synthetic import build_scene
    from services.bus.session import free_port
    from services.sources.lidar import encode_point_frame

    scene = build_scene("single_walker", seed=0, seconds=3.0)
    hub, port = lk.hub_endpoint(), free_port()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.lidar_persons("default"))
    p = fuser = None
    sk = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        fuser = lk.Proc(["fuser", "--hub", hub, "--settle-s", "0"], name="fuser", logdir=tmp_path)
        p = lk.Proc(["lidar-ingest", "--hub", hub, "--lidar", f"udp:{port}"], name="lidar-udp", logdir=tmp_path)
        lk.latest_status(s, "default", "lidar-ingest", timeout=30)  # up and listening
        lk.latest_status(s, "default", "fuser", timeout=30)
        for k in range(len(scene.lidar_t)):
            sweep, _ = scene.lidar_sweep(k)
            grams = encode_point_frame(sweep.points, float(scene.lidar_t[k]), k)
            if k == 5:
                sk.sendto(grams[0][:-7], ("127.0.0.1", port))  # truncated: dropped, frame 5 never completes
                grams = grams[1:]
            for g in grams:
                sk.sendto(g, ("127.0.0.1", port))
            time.sleep(0.1)
        lk.wait_for(lambda: len(col) >= len(scene.lidar_t) - 2, 20, what="LiDAR persons from UDP")
        st = lk.wait_for(_status_once(s, "lidar-ingest", lambda st: (st.get("source_stats") or {}).get("dropped", 0) >= 1),
                         10, what="the dropped datagram in the status")
        assert "truncated or inconsistent datagram" in st["source_stats"]["dropped_reasons"]
        frames = col.frames()
        gt = scene.ground_truth.joints
        # one walker, its mean joint within 0.3 m of the truth (one-sided scan centroid + ~0.1 m model error)
        err = [np.linalg.norm(f.joints[0].mean(0) - gt[int(round(f.t * 10)), 0].mean(0)) for f in frames
               if len(f.track_ids) == 1]
        assert len(err) >= len(frames) - 3 and np.median(err) < 0.3
        assert all(len(f.track_ids) <= 1 for f in frames) and 5 not in [round(f.t * 10) for f in frames]
        # the stage's facing evidence travels with each person (nats for the facing as given): the walker's,
        # once tracked, is for the facing it comes out with
        llr = np.array([f.facing_llr[0] for f in frames if len(f.track_ids) == 1])
        assert all(f.facing_llr is not None and f.facing_llr.shape == f.track_ids.shape for f in frames)
        assert np.isfinite(llr).sum() >= len(llr) - 3 and np.nanmedian(llr) > 0, llr
        st = lk.wait_for(_status_once(s, "fuser", lambda st: st.get("camera_facing", {}).get("lidar_prior", 0) >= 5),
                         20, what="the fuser's facing test given the LiDAR's evidence")
        assert st["fused"] >= 5
        assert p.alive() and fuser.alive()
    finally:
        sk.close()
        for proc in (p, fuser):
            if proc is not None:
                proc.stop()
        s.close()
