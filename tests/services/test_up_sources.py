"""``freecap up`` with real sources, end to end over real Zenoh on loopback in real processes.

One supervised system: the LiDAR is a folder of PCD files written from a synthetic scene's sweeps
(plus a corrupt and an empty file), one real camera is a small video with generated ONNX models,
another names a video that does not exist; the scene's own synthetic camera stays on. People must
reach the gateway, LiDAR persons must match the scene's truth, the video camera's keypoint frames
must be on the bus with the drawn boxes, and the missing video and dropped files must show in
/status while the rest carries on. A second, cheaper check: a corrupt model file keeps the camera
process up with the error in its status.
"""

from __future__ import annotations

import signal
import subprocess
import sys
import time
import types
from pathlib import Path

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.session import BusConfig, free_port  # noqa: E402

SECONDS = 4.0
BOX = (200, 120, 200 + 119, 120 + 239)  # x0, y0, x1, y1 px (inclusive) of the bright "person" in the video


def _write_pcds(directory: Path):
    from freecap_core.pointcloud_io import encode_pcd
    from freecap_core.synthetic import build_scene

    scene = build_scene("single_walker", seed=0, seconds=SECONDS)
    directory.mkdir()
    for k in range(len(scene.lidar_t)):
        sweep, _ = scene.lidar_sweep(k)
        (directory / f"{k:04d}.pcd").write_bytes(encode_pcd(sweep.points))
    # after the good ones in name order, so the good sweeps keep t = k / 10 s (no timestamps file)
    (directory / "9998_empty.pcd").write_bytes(b"")
    (directory / "9999_corrupt.pcd").write_bytes(b"# .PCD v0.7\nFIELDS x y\ngarbage\x00\x01")
    return scene


def _write_video(path: Path, frames: int = 30) -> None:
    import cv2

    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 10.0, (640, 480))
    assert w.isOpened()
    for _ in range(frames):
        img = np.zeros((480, 640, 3), np.uint8)
        x0, y0, x1, y1 = BOX
        img[y0:y1 + 1, x0:x1 + 1, 1] = 230  # one channel: one box from the generated detector
        w.write(img)
    w.release()


def _models(tmp_path: Path):
    from services.offline.stand_in_models import make_blob_pose_onnx, make_box_detector_onnx

    det, pose = tmp_path / "det.onnx", tmp_path / "pose.onnx"
    make_box_detector_onnx(det, input_wh=(640, 640))
    make_blob_pose_onnx(pose, input_wh=(192, 256))
    return det, pose


def _service(st: dict, name: str) -> dict | None:
    alive = [s for s in st["services"] if s["name"] == name and s["alive"]]
    return alive[0] if alive else None


@pytest.mark.slow
def test_up_with_pcd_lidar_and_video_camera_reaches_the_gateway(tmp_path):
    scene = _write_pcds(tmp_path / "pcd")
    _write_video(tmp_path / "cam.avi")
    det, pose = _models(tmp_path)
    hub, port = lk.hub_endpoint(), free_port()
    log = open(tmp_path / "up.log", "w")
    argv = [sys.executable, "-m", "services.cli", "up", "--scene", "single_walker", "--seconds", str(SECONDS),
            "--hub", hub, "--port", str(port), "--lidar", f"pcd:{tmp_path / 'pcd'}",
            "--camera", f"video:{tmp_path / 'cam.avi'}", "--camera", f"gone=video:{tmp_path / 'missing.avi'}",
            "--det-model", str(det), "--pose-model", str(pose)]
    p = subprocess.Popen(argv, cwd=lk.ROOT, stdout=subprocess.PIPE, stderr=log, text=True)
    s = None
    try:
        head = [p.stdout.readline() for _ in range(4)]
        assert "camera-live" in "".join(head) and f"LiDAR pcd:{tmp_path / 'pcd'}" in "".join(head)
        s = lk.open_hub_session(hub)  # joins the supervisor's hub
        lidar = lk.Collector(s, keys.lidar_persons("default"))
        cam = lk.Collector(s, keys.camera_keypoints("default", "cam"))
        url = f"http://127.0.0.1:{port}"

        def people():
            try:
                return httpx.get(url + "/poses/latest", timeout=2).json()["persons"]
            except (httpx.HTTPError, ValueError, KeyError):
                return None
        try:
            persons = lk.wait_for(people, 90, every=0.5, what="people at the gateway")
        except TimeoutError:
            log.flush()
            raise AssertionError("no people at the gateway; up log:\n" + (tmp_path / "up.log").read_text()[-4000:]) from None
        assert len(persons) == 1 and len(persons[0]["joints"]) == 24  # single_walker: one person

        def ready():
            st = httpx.get(url + "/status", timeout=5).json()
            li, cl, sup = _service(st, "lidar-ingest"), _service(st, "camera-live"), _service(st, "supervisor")
            if not li or not cl or not li["extra"].get("source_stats") or li["extra"]["source_stats"]["dropped"] < 2:
                return None  # the two bad files come at the end of the first pass (4 s)
            if not sup or "camera-live" not in sup["extra"].get("source_errors", {}):
                return None
            return st, li, cl
        st, li, cl = lk.wait_for(ready, 30, every=0.5, what="dropped files and cameras in /status")
        reasons = li["extra"]["source_stats"]["dropped_reasons"]
        assert reasons.get("corrupt file", 0) + reasons.get("empty sweep", 0) >= 2
        assert li["extra"]["errors"] == [] and li["extra"]["model"].endswith("lidar_pose.onnx")  # default model
        cams = cl["extra"]["cameras"]
        assert cams["cam"]["published"] > 0 and cams["cam"]["state"] in ("ok", "ended")
        assert cams["gone"]["state"] == "failed" and "no such file" in cams["gone"]["last_error"]
        assert any("missing.avi" in e for e in cl["extra"]["errors"])
        sup = _service(st, "supervisor")  # the supervisor relays it (and its progress line counts it)
        assert any("missing.avi" in e for e in sup["extra"]["source_errors"]["camera-live"])
        sensors = {(x["kind"], x["id"]) for x in st["sensors"]}
        assert {("lidar", "lidar0"), ("camera", "cam"), ("camera", "cam0")} <= sensors  # real + synthetic camera

        # LiDAR persons from the PCD sweeps: the walker's mean joint within 0.3 m of the truth (the
        # segmented centroid of a one-sided scan plus the model's ~0.1 m joint error)
        gt = scene.ground_truth.joints
        n_files = len(gt) + 2  # the folder loops with its two bad files: sweep k of a pass is at k / 10 s

        def with_people():  # a loaded host publishes the sweeps more slowly: wait for ten, not for a time
            got = [(f, int(round(f.t * 10)) % n_files) for f in lidar.frames() if len(f.track_ids)]
            return got if len(got) >= 10 else None
        frames = lk.wait_for(with_people, 60, every=0.5, what="ten LiDAR frames with the walker")
        assert all(k < len(gt) for _, k in frames)
        err = [np.linalg.norm(f.joints[0].mean(0) - gt[k, 0].mean(0)) for f, k in frames]
        assert np.median(err) < 0.3, np.median(err)
        # video camera frames: the drawn box (MJPEG-compressed, letter-boxed and back) within 3 px
        kf = cam.frames()
        assert len(kf) >= 3 and all(f.image_size == (640, 480) for f in kf)
        for f in kf[:3]:
            assert f.num_detections == 1
            np.testing.assert_allclose(f.boxes[0], BOX, atol=3.0)
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0
    finally:
        if s is not None:
            s.close()
        if p.poll() is None:
            p.kill()
            p.wait()
        log.close()


def test_corrupt_model_file_is_reported_and_the_process_stays_up(tmp_path):
    _write_video(tmp_path / "cam.avi", frames=5)
    _, pose = _models(tmp_path)
    bad = tmp_path / "det.onnx"
    bad.write_bytes(b"not an onnx file")
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    proc = None
    try:
        proc = lk.Proc(["camera-ingest", "--hub", hub, "--camera", f"video:{tmp_path / 'cam.avi'}",
                        "--det-model", str(bad), "--pose-model", str(pose)], name="cam-bad-model", logdir=tmp_path)
        st = lk.latest_status(s, "default", "camera-live", timeout=30)
        assert "det.onnx" in st["model_error"] and st["cameras"]["cam"]["state"] == "failed"
        time.sleep(0.5)
        assert proc.alive() and "det.onnx" in proc.output()  # in the log too
    finally:
        if proc is not None:
            proc.stop()
        s.close()


def test_missing_lidar_folder_and_model_are_errors_not_crashes(tmp_path):
    from services.stages.camera_ingest import LiveCameraIngest
    from services.stages.lidar_ingest import LiveLidarIngest

    args = types.SimpleNamespace(lidar=f"pcd:{tmp_path / 'none'}", lidar_model=str(tmp_path / "x.onnx"),
                                 lidar_threads=1, lidar_rate=10.0, sensor_id="lidar0", loop=False, epoch=None,
                                 points=False)
    ing = LiveLidarIngest(BusConfig(), args)
    ing.setup()  # no bus needed: nothing opens
    assert len(ing.errors) == 2 and "x.onnx" in ing.errors[0] and "none" in ing.errors[1]
    assert ing.status_extra()["errors"] == ing.errors
    bad = tmp_path / "corrupt.onnx"
    bad.write_bytes(b"not an onnx file")
    cargs = types.SimpleNamespace(camera_specs=["video:/nonexistent.avi"], det_model=None, pose_model=str(bad),
                                  det_family="rtmdet", pose_threads=1, camera_id=None, loop=False, fx=None)
    cam = LiveCameraIngest(BusConfig(), cargs)
    cam.setup()
    extra = cam.status_extra()
    assert "corrupt.onnx" in extra["model_error"] and "cannot load" in extra["model_error"]
    assert extra["cameras"]["nonexistent"]["state"] == "failed"
    # no model flag: the shipped MoveNet loads; the missing video is the only error
    cam = LiveCameraIngest(BusConfig(), types.SimpleNamespace(**{**vars(cargs), "pose_model": None}))
    cam.setup()
    extra = cam.status_extra()
    assert extra["model_error"] is None and extra["cameras"]["nonexistent"]["state"] == "failed"


def test_phone_joins_camera_live_streams_keypoints_and_leaves(tmp_path):
    """--camera phone: a (non-browser) phone client with the printed join token becomes camera phone-1 on
    the bus with its frames' boxes; a wrong token is refused and counted; closing withdraws the camera."""
    import json
    import re

    import cv2
    from websockets.sync.client import connect

    from services.bus.session import parse_alive
    from services.sources.phone import encode_frame_message

    _, pose = _models(tmp_path)
    det = tmp_path / "det.onnx"
    hub, pport = lk.hub_endpoint(), free_port()
    s = lk.open_hub_session(hub)
    col = lk.Collector(s, keys.camera_keypoints("default", "phone-1"))
    events: list = []
    tsub = s.liveliness().declare_subscriber(keys.alive("default", "camera", "*", "*"),
                                             lambda x: events.append((parse_alive(str(x.key_expr))[1], str(x.kind))),
                                             history=True)
    proc = None
    try:
        proc = lk.Proc(["camera-ingest", "--hub", hub, "--camera", "phone", "--det-model", str(det), "--pose-model",
                        str(pose), "--phone-port", str(pport), "--phone-host", "127.0.0.1", "--phone-http"], name="cam-phone",
                       logdir=tmp_path)
        m = lk.wait_for(lambda: re.search(r"Phones join at: (\S+)\?token=(\S+)", proc.output()), 30, what="join URL")
        assert m.group(1) == f"http://127.0.0.1:{pport}/phone"
        from websockets.exceptions import ConnectionClosed

        with pytest.raises(ConnectionClosed) as refused, connect(f"ws://127.0.0.1:{pport}/phone/ws?token=wrong") as bad:
            bad.send(json.dumps({"type": "hello"}))
            bad.recv(timeout=5)
        assert refused.value.rcvd.code == 4403  # a wrong token is refused before any frame is read
        img = np.zeros((480, 640, 3), np.uint8)
        x0, y0, x1, y1 = BOX
        img[y0:y1 + 1, x0:x1 + 1, 1] = 230
        jpeg = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 95])[1].tobytes()
        acks = []
        with connect(f"ws://127.0.0.1:{pport}/phone/ws?token={m.group(2)}") as ws:
            ws.send(json.dumps({"type": "hello", "client_id": "t1", "width": 640, "height": 480}))
            assert json.loads(ws.recv(timeout=10))["camera_id"] == "phone-1"
            skew = 1000.0 - time.time()  # the phone's clock: 1000 s at the start of the test, this machine's rate

            def phone_now():
                return time.time() + skew

            for _ in range(4):  # the clock exchange the page runs when it joins (services/sources/clock_sync.py)
                ws.send(json.dumps({"type": "sync", "t0": phone_now()}))
                r = json.loads(ws.recv(timeout=10))
                ws.send(json.dumps({"type": "sync_result", "t0": r["t0"], "t1": r["t1"], "t2": r["t2"],
                                    "t3": phone_now()}))
            t_sent = time.time()
            for i in range(40):
                ws.send(encode_frame_message(seq=i, t=phone_now(), jpeg=jpeg, width=640, height=480,
                                             focal_px=500.0))
                acks.append(json.loads(ws.recv(timeout=10)))
                time.sleep(0.05)
                if len(col) >= 3 and acks[-1]["people"] == 1:
                    break
            assert acks[-1]["people"] == 1  # the page's "1 people seen", reported back by the ingestor
            st = lk.latest_status(s, "default", "camera-live", timeout=10)
            assert st["phone"]["refused"] >= 1 and "phone-1" in st["cameras"]
        frames = col.frames()
        assert len(frames) >= 3
        for f in frames:
            assert f.num_detections == 1 and f.K[0, 0] == 500.0  # the phone's focal length becomes K
            np.testing.assert_allclose(f.boxes[0], BOX, atol=3.0)  # JPEG-compressed, letter-boxed and back
            # stamped on this host's clock through the exchange, with its uncertainty (half the best round
            # trip over loopback, plus drift): the capture instant within it, not 1000 s off
            assert f.t_sigma_s is not None and 0.0 <= f.t_sigma_s < 0.1, f.t_sigma_s
            assert t_sent - 0.1 <= f.t <= time.time(), (f.t, t_sent)
        lk.wait_for(lambda: ("phone-1", "SampleKind.DELETE") in events, 10, what="phone-1 leaving the bus")
        assert ("phone-1", "SampleKind.PUT") in events and proc.alive()
    finally:
        if proc is not None:
            proc.stop()
        tsub.undeclare()
        s.close()


def test_system_specs_with_real_sources_and_option_parsing():
    import argparse

    from services.stages.camera_ingest import add_arguments
    from services.supervisor import system_specs

    specs, _ = system_specs(BusConfig(hub="tcp/127.0.0.1:7999"), epoch=10.0, lidar="pcd:/d",
                            lidar_args=("--lidar-model", "m.onnx"), cameras=("video:a.mp4", "phone"),
                            camera_args=("--det-model", "d.onnx"), synthetic_cameras=False)
    by = {s.name: s.argv for s in specs}
    assert list(by) == ["lidar-ingest", "camera-live", "matcher", "fuser", "solver", "gateway"]  # no synthetic cams
    li = by["lidar-ingest"]
    assert li[li.index("--lidar") + 1] == "pcd:/d" and "--scene" not in li and li[li.index("--epoch") + 1] == "10.0"
    cl = by["camera-live"]
    assert [cl[i + 1] for i, a in enumerate(cl) if a == "--camera"] == ["video:a.mp4", "phone"] and "d.onnx" in cl
    p = argparse.ArgumentParser()
    add_arguments(p)
    a = p.parse_args(["--cameras", "2"])  # the synthetic override is not a real camera
    assert a.cameras == 2 and a.camera_specs is None
    a = p.parse_args(["--camera", "door=rtsp://h/x?a=b", "--source", "video:v.mp4", "--detector", "d.onnx"])
    assert a.camera_specs == ["door=rtsp://h/x?a=b", "video:v.mp4"] and a.det_model == "d.onnx"
    from services.stages.camera_ingest import _split_camera_id

    assert _split_camera_id("door=rtsp://h/x?a=b") == ("door", "rtsp://h/x?a=b")
    assert _split_camera_id("rtsp://h/x?a=b") == (None, "rtsp://h/x?a=b")
