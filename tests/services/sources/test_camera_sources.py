"""Camera sources: real files and a real HTTP stream made by the test, with known frame content."""

from __future__ import annotations

import functools
import http.server
import threading
import time

import cv2
import numpy as np
import pytest

from services.sources.camera import CameraSource, FrameGrabber, SourceError, StreamSource, parse_camera_spec

N_FRAMES, FPS, W, H = 12, 10.0, 64, 48


def _write_video(path, n=N_FRAMES, fps=FPS):
    """Frame i is uniformly grey at level 20 * i (MJPEG .avi: lossy, see tolerances below)."""
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (W, H))
    assert wr.isOpened(), "this OpenCV build cannot write MJPG .avi"
    for i in range(n):
        wr.write(np.full((H, W, 3), 20 * i, np.uint8))
    wr.release()


@pytest.fixture(scope="module")
def video(tmp_path_factory):
    p = tmp_path_factory.mktemp("vid") / "hall.avi"
    _write_video(p)
    return p


def test_parse_specs(tmp_path, video):
    assert parse_camera_spec(f"video:{video}").kind == "video"
    assert parse_camera_spec(str(video)).camera_id == "hall"
    assert parse_camera_spec(str(tmp_path)).kind == "images"
    assert parse_camera_spec("0").kind == "webcam"
    s = parse_camera_spec("rtsp://admin:secret@10.0.0.5:554/live", camera_id="door")
    assert (s.kind, s.camera_id) == ("stream", "door")
    assert "secret" not in StreamSource(s).status()["target"]  # credentials never reach /status
    assert parse_camera_spec("phone").kind == "phone"
    with pytest.raises(SourceError, match="not understood"):
        parse_camera_spec("/no/such/thing.mp4")
    with pytest.raises(SourceError, match="PhoneHub"):
        CameraSource.open("phone")


def test_video_file_frames_and_timestamps(video):
    with CameraSource.open(f"video:{video}", camera_id="cam0") as src:
        got = list(src.frames())
        st = src.status()
    assert len(got) == N_FRAMES and st["state"] == "ended" and st["frames"] == N_FRAMES
    ts = np.array([t for t, _ in got])
    np.testing.assert_allclose(ts, np.arange(N_FRAMES) / FPS, atol=1e-6)  # the file's own timestamps
    levels = np.array([img.mean() for _, img in got])
    # MJPEG + YUV conversion shifts a flat grey by < 3 levels; frames are 20 levels apart
    np.testing.assert_allclose(levels, 20 * np.arange(N_FRAMES), atol=3)
    assert got[0][1].shape == (H, W, 3) and got[0][1].dtype == np.uint8


def test_video_loop_keeps_time_increasing_and_realtime_paces(video):
    src = CameraSource.open(f"video:{video}", loop=True, realtime=True)
    t0 = time.monotonic()
    ts = []
    for t, _ in src.frames():
        ts.append(t)
        if len(ts) == N_FRAMES + 3:
            break
    elapsed = time.monotonic() - t0
    src.close()
    np.testing.assert_allclose(np.diff(ts), 1 / FPS, atol=1e-6)  # the loop continues the clock
    # 14 frame intervals at 10 fps = 1.4 s of pacing; scheduling on a loaded box adds, never removes
    assert elapsed >= 1.3


def test_image_folder(tmp_path):
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 255, (H, W, 3), dtype=np.uint8) for _ in range(4)]
    for i, im in enumerate(imgs):
        cv2.imwrite(str(tmp_path / f"f{i:03d}.png"), im)
    (tmp_path / "f002b.png").write_bytes(b"not a png")  # sorted between f002 and f003: skipped, counted
    (tmp_path / "notes.txt").write_text("ignored")
    src = CameraSource.open(f"images:{tmp_path}", fps=5.0)
    got = list(src.frames())
    assert [t for t, _ in got] == pytest.approx([0.0, 0.2, 0.4, 0.8])  # frame i at i / fps; the bad one keeps its slot
    for (_, im), want in zip(got, imgs):
        np.testing.assert_array_equal(im, want)  # PNG is lossless
    assert src.status()["skipped"] == 1


def test_unreadable_sources_fail_clearly(tmp_path):
    with pytest.raises(SourceError, match="no such file"):
        CameraSource.open(f"video:{tmp_path / 'missing.mp4'}")
    bad = tmp_path / "bad.mp4"
    bad.write_bytes(np.random.default_rng(0).bytes(4096))
    with pytest.raises(SourceError, match="cannot decode"):
        CameraSource.open(f"video:{bad}")
    with pytest.raises(SourceError, match="holds no images"):
        CameraSource.open(f"images:{tmp_path}")


class _Server:
    """Serves a folder over HTTP on an ephemeral port (a stand-in for an IP camera's HTTP stream)."""

    def __init__(self, folder):
        handler = functools.partial(_QuietHandler, directory=str(folder))
        self.httpd = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.port = self.httpd.server_address[1]
        self.thread = threading.Thread(target=self.httpd.serve_forever, daemon=True)
        self.thread.start()

    def stop(self):
        self.httpd.shutdown()
        self.httpd.server_close()


class _QuietHandler(http.server.SimpleHTTPRequestHandler):
    def log_message(self, *args):
        pass


def test_http_stream_drop_reconnect_then_give_up(video):
    server = _Server(video.parent)
    url = f"http://127.0.0.1:{server.port}/{video.name}"
    src = CameraSource.open(url, camera_id="ipcam", reconnect_initial_s=0.05, reconnect_max_s=0.2,
                            max_reconnects=3, timeout_s=2.0)
    levels, stamps, stopped_at = [], [], None
    with pytest.raises(SourceError, match=r"ipcam .*gave up after 4 failed attempts"):
        for t, img in src.frames():
            levels.append(img.mean())
            stamps.append(t)
            if len(levels) == N_FRAMES + 2 and stopped_at is None:
                server.stop()  # the camera goes away for good
                stopped_at = time.monotonic()
    st = src.status()
    # the end of the HTTP body is a drop: re-opened once, so frames 0..11 then 0.. again
    assert st["reconnects"] >= 1 and st["state"] == "failed"
    np.testing.assert_allclose(levels[:N_FRAMES], 20 * np.arange(N_FRAMES), atol=3)
    assert abs(levels[N_FRAMES] - 0) < 3  # the stream restarted at its first frame
    assert np.all(np.diff(stamps) >= 0)   # host clock stamps never run backwards
    # back-off 0.05 + 0.1 + 0.2 s between the 4 failed attempts (then give up), plus buffered frames
    assert time.monotonic() - stopped_at >= 0.3


class _FlakyCapture:
    """Scripted capture: ``reads`` frames, then read failures."""

    def __init__(self, reads):
        self.reads, self.released = reads, False

    def isOpened(self):
        return True

    def read(self):
        if self.reads:
            self.reads -= 1
            return True, np.zeros((4, 4, 3), np.uint8)
        return False, None

    def get(self, prop):
        return 25.0

    def release(self):
        self.released = True


def test_stream_backoff_doubles_and_resets():
    attempts = []
    plan = [None, None, 3, None, 2]  # fail, fail, open (3 frames), fail, open (2 frames), then fail for good

    def factory():
        attempts.append(time.monotonic())
        step = plan.pop(0) if plan else None
        return _FlakyCapture(step) if step else None

    spec = parse_camera_spec("rtsp://cam/x", camera_id="c1", reconnect_initial_s=0.05, reconnect_max_s=1.0,
                             max_reconnects=2)
    src = StreamSource(spec, capture_factory=factory)
    n = 0
    with pytest.raises(SourceError, match="gave up after 3"):
        for _ in src.frames():
            n += 1
    assert n == 5 and src.status()["reconnects"] == 1
    gaps = np.diff(attempts)
    # waits 0.05, 0.1 before the first success; after the drop the back-off restarts at 0.05
    assert gaps[0] >= 0.045 and gaps[1] >= 0.095 and gaps[1] > 1.5 * gaps[0] * 0.9
    assert gaps[2] < 0.09  # the drop re-opens immediately (no back-off for the first retry)


def test_frame_grabber_keeps_newest_and_counts_drops(video):
    src = CameraSource.open(f"video:{video}")
    grab = FrameGrabber(src, maxlen=2)
    grab.done.wait(10)
    kept = []
    while (item := grab.get(timeout=0.1)) is not None:
        kept.append(item[0])
    grab.stop()
    assert kept == pytest.approx([1.0, 1.1]) and grab.dropped == N_FRAMES - 2 and grab.error is None


def test_live_camera_video_to_tracked_keypoints(tmp_path):
    """Video file -> LiveCamera (generated detector + RTMPose-like models, 2D tracker) -> published frames."""
    pytest.importorskip("freecap_core.tracking2d", reason="the 2D tracker is not in this build")
    from freecap_core.pose2d import CameraPose2D, DetectorConfig, Pose2DConfig, PoseModelConfig, TopDownPose
    from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx
    from services.sources.camera import LiveCamera

    make_box_detector_onnx(tmp_path / "det.onnx", input_wh=(64, 64), threshold=0.5)
    make_blob_pose_onnx(tmp_path / "pose.onnx", input_wh=(30, 40), channel=1)
    # normalisation as in tests/core/test_pose2d.py: R/B rectangles reach the detector, green does not
    pose = TopDownPose(Pose2DConfig(
        DetectorConfig(str(tmp_path / "det.onnx"), mean=(100, 50, 20), std=(155, 1000, 235), to_rgb=True),
        PoseModelConfig(str(tmp_path / "pose.onnx"), mean=(100, 50, 20), std=(155, 205, 235))))
    path = tmp_path / "two.avi"
    wr = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10, (128, 96))
    for i in range(6):
        img = np.zeros((96, 128, 3), np.uint8)
        img[10:70, 8 + i:40 + i] = (0, 0, 200)
        img[20:90, 70 + i:110 + i] = (200, 0, 0)
        img[28:33, 18 + i:23 + i] = (0, 255, 0)
        wr.write(img)
    wr.release()
    published, fail_once = [], [True]

    def publish(frame):
        if fail_once[0]:  # a bus hiccup on the first frame: counted, the camera carries on
            fail_once[0] = False
            raise ConnectionError("bus down")
        published.append(frame)

    live = LiveCamera(CameraSource.open(f"video:{path}", camera_id="hall", realtime=True),
                      CameraPose2D("hall", pose), publish, maxlen=8).start()
    _wait = time.monotonic() + 20
    while live.running and time.monotonic() < _wait:
        time.sleep(0.05)
    live.stop()
    st = live.status()
    assert st["errors"] == 1 and "bus down" in st["pose_error"] and st["published"] == 5
    assert [f.seq for f in published] == [1, 2, 3, 4, 5]
    for f in published:
        assert f.camera_id == "hall" and f.num_detections == 2 and f.image_size == (128, 96)
    ids = [dict(zip((f.boxes[:, 0] > 60).tolist(), f.track_ids.tolist())) for f in published]
    assert all(d == ids[0] for d in ids)  # each person keeps its track over the clip


def test_a_host_clock_stream_is_moved_onto_the_lidar_time_base(video):
    """A webcam or stream is stamped on the host clock; OnLidarTimeBase moves each stamp onto the LiDAR's
    declared time base (a replay 50 s in, its LiDAR time starting at 3 s): host time while none is declared."""
    from services.sources.camera import OnLidarTimeBase, lidar_time

    epoch_wall, t0 = time.time() - 50.0, 3.0
    asked = []

    def time_base():  # declared from the third frame on
        asked.append(1)
        return None if len(asked) <= 2 else (epoch_wall, t0)

    captures = [_FlakyCapture(4)]  # 4 frames, then the camera is gone
    spec = parse_camera_spec("rtsp://cam/x", camera_id="door", max_reconnects=0)
    src = OnLidarTimeBase(StreamSource(spec, capture_factory=lambda: captures.pop() if captures else None), time_base)
    assert src.camera_id == "door" and src.status()["clock"] == {"source": "host", "lidar_time_base": None}
    got = []
    with pytest.raises(SourceError, match="gave up"):
        for t, _img, _sigma, _on_base in src.frames():
            got.append((time.time(), t))
    assert len(got) == 4
    for k, (after, t) in enumerate(got):
        host_after = after if k < 2 else lidar_time(after, (epoch_wall, t0))  # the frame was read before
        assert host_after - 1.0 < t <= host_after, (k, t, host_after)
    assert src.status()["clock"]["lidar_time_base"] == {"epoch_wall": epoch_wall, "t0": t0}
    assert src.status()["state"] == "failed"  # the source's own status, the clock added
    with pytest.raises(SourceError, match="not the host's clock"):  # a video file keeps its own timestamps
        OnLidarTimeBase(CameraSource.open(f"video:{video}"), lambda: (epoch_wall, t0))
