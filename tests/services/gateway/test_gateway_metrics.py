"""``GET /metrics`` and ``GET /export/...`` on the real gateway app over a real (loopback-free,
in-process) Zenoh session: frames published on the bus show up as Prometheus metrics with the
values that were sent, and the session's export decodes back to the motion that was published."""

from __future__ import annotations

import io
import json
import time

import msgpack
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("zenoh")
pytest.importorskip("prometheus_client")

from fastapi.testclient import TestClient  # noqa: E402
from prometheus_client.parser import text_string_to_metric_families  # noqa: E402

from freecap_core.bvh import bvh_to_smpl, read_bvh  # noqa: E402
from freecap_core.frames import CameraEstimate, PersonResult, PoseResults  # noqa: E402
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics  # noqa: E402
from freecap_core.skeleton import template_offsets  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig, declare_alive  # noqa: E402
from services.gateway.app import GatewayConfig, create_app  # noqa: E402
from services.gateway.metrics import LATENCY_BUCKETS, metric_families  # noqa: E402

SITE = "metricstest"


@pytest.fixture
def session():
    import zenoh

    conf = {"mode": "peer", "listen": {"endpoints": []}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}}
    s = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    try:
        yield s
    finally:
        s.close()


def wait_for(pred, timeout=10.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if pred():
            return True
        time.sleep(0.02)
    return False


def motion(rng, frames):
    t = np.arange(frames) / 10.0
    root = Rotation.from_euler("z", (0.3 * t)[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    theta = 0.3 * np.sin(t[:, None, None] + rng.uniform(0, 6, (24, 3)))
    theta[:, 0] = root.as_rotvec()
    trans = np.stack([1 + 0.2 * t, 0 * t, -0.85 + 0 * t], axis=1)
    return theta, trans


def scrape(client) -> dict:
    r = client.get("/metrics")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/plain")
    out = {}
    for fam in text_string_to_metric_families(r.text):
        for s in fam.samples:
            out[(s.name, tuple(sorted(s.labels.items())))] = s.value
    return out


def test_metrics_and_export_from_the_bus(session):
    rng = np.random.default_rng(21)
    app = create_app(GatewayConfig(bus=BusConfig(site=SITE)), session=session)
    frames, h, scale = 25, 1.75, rng.uniform(0.95, 1.05, 23)
    theta, trans = motion(rng, frames)
    joints = forward_kinematics(theta, trans, template_offsets(h, scale))
    with TestClient(app, base_url="http://127.0.0.1") as client:
        tok = declare_alive(session, SITE, "camera", "cam0", "a1")
        svc_tok = declare_alive(session, SITE, "service", "matcher", "m1")
        status = {"service": "matcher", "instance": "m1", "counters": {
            "in": {"camera/cam0": 120, "lidar/lidar0": 40}, "out": {"camera/cam0": 118},
            "dropped": {"camera/cam0": 2}, "shed": {"camera/cam0": 7}, "bad": {"camera/cam0": 3},
            "last_error": {}}}
        session.put(keys.status(SITE, "matcher", "m1"), msgpack.packb(status, use_bin_type=True))
        # the LiDAR clock is wall time here (time base epoch 0, t0 0), as for a real LiDAR
        session.put(keys.status(SITE, "lidar-ingest", "l1"), msgpack.packb(
            {"service": "lidar-ingest", "instance": "l1", "lidar_time_base": {"epoch_wall": 0.0, "t0": 0.0}}))
        assert wait_for(lambda: app.state.gateway.time_base() == (0.0, 0.0))
        est = CameraEstimate("cam0", 10.0, 10.25, 1, np.array([[0, 0], [1, 1]]), np.array([0.9, 0.7]),
                             np.array([5, 6]), np.eye(3), np.array([0.0, 0.0, 4.0]),
                             np.array([[1000, 0, 640], [0, 1000, 360], [0, 0, 1.0]]), (1280, 720),
                             clock_offset_s=0.25, reproj_err_px=2.5, inliers=20)
        session.put(keys.camera_estimate(SITE, "cam0"), schema.encode(est))
        # results on a 50 Hz LiDAR grid t_k = T0 + 0.02 k, each published 30 ms after its capture
        # time: with that time base the gateway's latency is arrival - t, so each lands in
        # the (0.03, 0.05] bucket (in-process delivery takes well under 20 ms)
        t0 = time.time()
        for k in range(frames):
            t_k = t0 + 0.02 * k
            time.sleep(max(0.0, t_k + 0.03 - time.time()))
            res = PoseResults(t_k, k, (PersonResult(4, joints[k], theta[k], trans[k], h, scale,
                                                     sensors=("lidar0", "cam0")),))
            session.put(keys.smpl_results(SITE), schema.encode(res))
        st = app.state.gateway
        assert wait_for(lambda: st.results_received == frames and "cam0" in st.cameras and
                        st.alive_ids("camera") and any("/matcher/" in k for k in st.status_by_key))
        m = scrape(client)
        lab = (("instance", "m1"), ("service", "matcher"), ("source", "camera/cam0"))
        assert m[("freecap_frames_in_total", lab)] == 120
        assert m[("freecap_frames_out_total", lab)] == 118
        assert m[("freecap_frames_dropped_total", lab)] == 2
        assert m[("freecap_frames_shed_total", lab)] == 7
        assert m[("freecap_frames_bad_total", lab)] == 3
        assert m[("freecap_frames_in_total", (("instance", "m1"), ("service", "matcher"),
                                              ("source", "lidar/lidar0")))] == 40
        assert m[("freecap_service_up", (("instance", "m1"), ("service", "matcher")))] == 1
        assert m[("freecap_people_tracked", ())] == 1
        assert m[("freecap_results_received_total", ())] == frames
        assert m[("freecap_cameras_alive", ())] == 1
        cam = (("camera", "cam0"),)
        assert m[("freecap_camera_match_confidence", cam)] == pytest.approx(0.8)
        assert m[("freecap_camera_matches", cam)] == 2
        assert m[("freecap_camera_reprojection_error_pixels", cam)] == pytest.approx(2.5)
        assert m[("freecap_camera_clock_offset_seconds", cam)] == pytest.approx(0.25)
        assert m[("freecap_e2e_latency_seconds_count", ())] == frames
        le = {b: m[("freecap_e2e_latency_seconds_bucket", (("le", str(b)),))] for b in LATENCY_BUCKETS}
        # every result is at least 30 ms old (published 30 ms after capture): none in the buckets
        # below; delivery time on a loaded machine varies, so only the total bounds the top
        assert le[0.02] == 0 and le[5.0] == frames
        assert all(le[a] <= le[b] for a, b in zip(LATENCY_BUCKETS, LATENCY_BUCKETS[1:]))

        # the export of the session so far: the motion that was published
        r = client.get("/export/4.bvh")
        assert r.status_code == 200 and "attachment" in r.headers["content-disposition"]
        back = bvh_to_smpl(read_bvh(r.text))
        # every published frame, on the 50 Hz grid; BVH file precision -> 1e-6 m
        assert read_bvh(r.text).frame_time_s == pytest.approx(0.02)
        np.testing.assert_allclose(back.joints_m, joints, atol=1e-6)
        npz = np.load(io.BytesIO(client.get("/export/4.npz").content))
        assert npz["observed"].all() and float(npz["mocap_framerate"]) == pytest.approx(50.0)
        np.testing.assert_allclose(npz["poses"], theta.reshape(frames, 72), atol=1e-12)
        doc = client.get("/export/4.json").json()
        assert doc["person_id"] == 4 and len(doc["joint_names"]) == 24
        assert client.get("/export/99.bvh").status_code == 404
        assert client.get("/export/4.fbx").status_code == 422
        tok.undeclare()
        svc_tok.undeclare()


def test_metric_families_from_a_status_dict():
    """The collector alone: missing and non-finite values are left out, never reported as 0."""
    snap = {"services": [{"name": "fuser", "instance": "f1", "alive": False,
                          "counters": {"in": {"fused": 7}, "bad": {"x": float("nan")}}}],
            "sensors": [{"id": "lidar0", "kind": "lidar", "fps": 10.0}],
            "cameras": [{"camera_id": "c1", "alive": True, "match_confidence": 0.5, "reproj_err_px": None}],
            "persons_tracked": 3, "results_received": 9}
    got = {(s.name, tuple(sorted(s.labels.items()))): s.value for f in metric_families(snap) for s in f.samples}
    assert got[("freecap_frames_in_total", (("instance", "f1"), ("service", "fuser"), ("source", "fused")))] == 7
    assert not any(k[0] == "freecap_frames_bad_total" for k in got)
    assert got[("freecap_service_up", (("instance", "f1"), ("service", "fuser")))] == 0
    assert got[("freecap_sensor_fps", (("kind", "lidar"), ("sensor", "lidar0")))] == 10
    assert got[("freecap_people_tracked", ())] == 3 and got[("freecap_cameras_alive", ())] == 1
    assert ("freecap_camera_reprojection_error_pixels", (("camera", "c1"),)) not in got
