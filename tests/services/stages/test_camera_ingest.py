"""camera-ingest as a real process: one liveliness token per camera, present only while it streams."""

from __future__ import annotations

import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.recording import Recording  # noqa: E402
from services.bus.session import parse_alive  # noqa: E402


def test_cameras_join_and_leave_with_their_streams(tmp_path):
    lk.make_recording(tmp_path / "rec", seconds=4.0, persons=2, cameras=("cam0", "cam1", "cam9"), seed=3,
                      windows={"cam0": (0.0, 2.0), "cam1": (1.5, 4.0)})
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.camera_keypoints("default"))
    events: list = []
    sub = s.liveliness().declare_subscriber(
        keys.alive("default", "camera", "*", "*"),
        lambda x: events.append((parse_alive(str(x.key_expr))[1], str(x.kind), time.time())), history=True)
    p = None
    try:
        gate = lk.StartGate(tmp_path)
        p = lk.Proc(["camera-ingest", "--hub", hub, "--replay", str(tmp_path / "rec"), *gate.argv,
                     "--only", "cam0,cam1"], name="camera-ingest", logdir=tmp_path)
        epoch = gate.open(s, instances={"camera-ingest": 1})
        lk.wait_for(lambda: sum(1 for e in events if e[1] == "SampleKind.DELETE") >= 2, 40, what="both cameras left")
        put = {c: w for c, k, w in events if k == "SampleKind.PUT"}
        assert set(put) == {"cam0", "cam1"}  # cam9 filtered out by --only
        # cam1's first frame is at LiDAR t=1.5: its token appears then (0.3 s: process + delivery on loaded cores)
        assert abs(put["cam1"] - (epoch + 1.5)) < 0.3 and abs(put["cam0"] - epoch) < 0.3
        gone = {c: w for c, k, w in events if k == "SampleKind.DELETE"}
        # cam0's frames stop at 2 s while cam1 goes on: it leaves after 1 s of silence, long before the end
        assert epoch + 2.0 < gone["cam0"] < epoch + 3.5 and gone["cam1"] > epoch + 3.5
        rec = Recording(tmp_path / "rec")
        for cam in ("cam0", "cam1"):
            ref = list(rec.iter_frames(f"camera.{cam}.keypoints"))
            got = [f for k, f, _ in col.items if k.endswith(f"/{cam}/keypoints")]
            assert [f.seq for f in got] == [f.seq for f in ref]
            np.testing.assert_allclose(got[-1].keypoints, ref[-1].keypoints, atol=1e-4)  # float32 px
    finally:
        if p is not None:
            p.stop()
        sub.undeclare()
        s.close()


def test_local_camera_source_runs_the_2d_pose_pipeline(tmp_path):
    """--source images:DIR with generated ONNX models whose boxes are known functions of the image."""
    import cv2

    from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx

    det, pose = tmp_path / "det.onnx", tmp_path / "pose.onnx"
    make_box_detector_onnx(det, input_wh=(640, 640))  # one box per colour channel: the bright pixels
    make_blob_pose_onnx(pose, input_wh=(192, 256))
    (tmp_path / "img").mkdir()
    rng = np.random.default_rng(7)
    boxes = []
    for i in range(4):
        img = np.zeros((480, 640, 3), np.uint8)
        bx = []
        for c in range(2):
            x0, y0 = int(rng.integers(20 + 300 * c, 120 + 300 * c)), int(rng.integers(20, 150))
            img[y0:y0 + 260, x0:x0 + 110, c] = 230
            bx.append((x0, y0, x0 + 109, y0 + 259))
        cv2.imwrite(str(tmp_path / "img" / f"{i:03d}.png"), img)
        boxes.append(bx)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.camera_keypoints("default"))
    p = None
    try:
        p = lk.Proc(["camera-ingest", "--hub", hub, "--source", f"images:{tmp_path / 'img'}", "--camera-id", "door",
                     "--detector", str(det), "--pose-model", str(pose), "--fx", "800", "--loop"], name="cam-live",
                    logdir=tmp_path)
        lk.wait_for(lambda: len(col) >= 4, 60, what="four keypoint frames")
        for k, fr, _ in col.items[:4]:
            assert k.endswith("/camera/door/keypoints") and fr.camera_id == "door"
            assert fr.image_size == (640, 480) and fr.K[0, 0] == 800.0 and fr.K[0, 2] == 319.5
            assert fr.num_detections == 2
            got = sorted(fr.boxes.tolist())
            # live: a frame the model is late for is dropped, so the image comes from t (10 fps, looped)
            want = sorted(boxes[round(fr.t * 10) % 4])
            # the detector's box is the bright region (letter-boxed to 640x640 and back): within 2 px
            np.testing.assert_allclose(got, want, atol=2.0)
    finally:
        if p is not None:
            p.stop()
        s.close()


def test_replay_merges_cameras_in_lidar_time_so_an_offset_camera_delays_no_other(tmp_path):
    """cam_late's clock is 0.2 s behind the LiDAR's: its frames must not hold back cam0's (same LiDAR times)."""
    import types

    from freecap_core.frames import CameraKeypoints
    from services.bus.recording import RecordingWriter
    from services.bus.session import BusConfig
    from services.stages.camera_ingest import CameraIngest

    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    with RecordingWriter(tmp_path / "r", metadata={"camera_clock_offsets_s": {"cam_late": 0.2}}) as w:
        for i in range(10):
            w.append("camera.cam0.keypoints", CameraKeypoints("cam0", 0.1 * i, i, (640, 480), np.zeros((0, 17, 2)),
                                                              np.zeros((0, 17)), K))
            w.append("camera.cam_late.keypoints", CameraKeypoints("cam_late", 0.1 * i - 0.2, i, (640, 480),
                                                                  np.zeros((0, 17, 2)), np.zeros((0, 17)), K))
    args = types.SimpleNamespace(replay=str(tmp_path / "r"), loop=False, only="", epoch=0.0, scene="x", seed=0,
                                 seconds=1.0, points=False)
    ing = CameraIngest(BusConfig(), args)
    frames, offs, _ = ing.open_source(args, want=ing.want)
    lidar_t = [round(f.t + offs.get(f.camera_id, 0.0), 6) for f in frames]
    assert lidar_t == sorted(lidar_t) and len(lidar_t) == 20  # LiDAR-time order across both cameras


def test_a_stream_camera_is_stamped_on_the_lidar_time_base(tmp_path):
    """--camera http://... (an IP camera's stream: here a small video served over HTTP by the test, looped by
    the source's reconnect): its frames are read on the host clock and published on the time base the LiDAR
    ingestor declares in its status (a replay 50 s in, LiDAR time from 3 s), as a phone's are; before, they
    carried host time (1.8e9 s), which the matcher's offset search can never reach from a replayed LiDAR."""
    import functools
    import http.server
    import threading

    import cv2
    import msgpack

    from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx

    det, pose = tmp_path / "det.onnx", tmp_path / "pose.onnx"
    make_box_detector_onnx(det, input_wh=(640, 640))
    make_blob_pose_onnx(pose, input_wh=(192, 256))
    wr = cv2.VideoWriter(str(tmp_path / "cam.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    for _ in range(10):
        img = np.zeros((480, 640, 3), np.uint8)
        img[120:360, 200:320, 1] = 230
        wr.write(img)
    wr.release()
    handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tmp_path))
    handler.log_message = lambda *a: None
    httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    epoch_wall, t0 = time.time() - 50.0, 3.0
    declared = msgpack.packb({"service": "lidar-ingest", "lidar_time_base": {"epoch_wall": epoch_wall, "t0": t0}})
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.camera_keypoints("default", "ipcam"))
    p = None
    try:
        p = lk.Proc(["camera-ingest", "--hub", hub, "--camera", f"ipcam=http://127.0.0.1:{httpd.server_address[1]}/"
                     "cam.avi", "--detector", str(det), "--pose-model", str(pose)], name="cam-stream", logdir=tmp_path)

        def on_base():  # the LiDAR ingestor's status, every half second as the real one publishes it
            s.put(keys.status("default", "lidar-ingest", "1-test"), declared)
            return sum(1 for f in col.frames() if f.t < 1e6) >= 3
        lk.wait_for(on_base, 60, every=0.5, what="three stream frames on the LiDAR's time base")
        items = list(col.items)
        first = next(k for k, (_, f, _) in enumerate(items) if f.t < 1e6)
        assert all(f.t < 1e6 for _, f, _ in items[first:])  # once declared, every frame is on it
        assert all(f.t > 1e9 for _, f, _ in items[:first])  # before: host time
        for _, f, wall in items[first:]:  # read before it was published: up to the pose model's time earlier
            assert wall - epoch_wall + t0 - 5.0 < f.t <= wall - epoch_wall + t0, (f.t, wall - epoch_wall + t0)
        st = lk.latest_status(s, "default", "camera-live")
        assert st["cameras"]["ipcam"]["clock"] == {"source": "host",
                                                   "lidar_time_base": {"epoch_wall": epoch_wall, "t0": t0}}
    finally:
        if p is not None:
            p.stop()
        httpd.shutdown()
        httpd.server_close()
        s.close()
