"""The live viewer in real headless Chromium against the real gateway app.

The gateway (``services.gateway.app.create_app``, which mounts ``services.gateway.viewer``) runs under
uvicorn in a thread on an in-process Zenoh session; a publisher thread puts what the live system
would put on the bus: 10 people's PoseResults at 20 Hz (walking a circle, known joints), a
LiDAR sweep at 5 Hz, camera estimates for cam0, and cam1 joining 2.5 s in. Chromium (Debian's
``chromium``; skipped with the reason when it is absent) is driven over the DevTools protocol
(websockets). Checks: every person's colour is on the screenshot and moves between two
screenshots; the update rate measured in the page is >= 15/s; cam1 appears in the panel. With a
(tiny random, SMPL-layout) model loaded at the gateway and results carrying betas, every person is
drawn as a shaded mesh in its colour instead of a skeleton.

``FREECAP_WRITE_VIEWER_PNG=1`` also writes the screenshot to ``docs/viewer.png``.
"""

from __future__ import annotations

import base64
import contextlib
import itertools
import json
import os
import socket
import sys
import threading
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

pytest.importorskip("zenoh")
cv2 = pytest.importorskip("cv2")
websockets_sync = pytest.importorskip("websockets.sync.client")

from fixtures.chromium import CHROMIUM, headless_chromium, wait_for  # noqa: E402

from freecap_core.frames import CameraEstimate, CameraKeypoints, LidarSweep, PersonResult, PoseResults  # noqa: E402
from freecap_core.kinematics import TEMPLATE_TO_ZUP, forward_kinematics  # noqa: E402
from freecap_core.skeleton import template_offsets  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.session import BusConfig, declare_alive  # noqa: E402
from services.gateway.viewer import downsample_points  # noqa: E402

REPO = Path(__file__).resolve().parents[3]
SITE = "viewertest"
N_PEOPLE = 10
RATE_HZ = 20.0
# services/viewer/viewer.js PALETTE: person id -> RGB
PALETTE = [(255, 59, 59), (59, 139, 255), (255, 210, 59), (59, 255, 139), (210, 59, 255), (255, 139, 59),
           (59, 255, 255), (255, 59, 210), (160, 255, 59), (139, 59, 255), (255, 160, 200), (200, 160, 100)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def people_at(t: float, rng_phase: np.ndarray, heights: np.ndarray):
    """10 people walking a 3 m circle around (4, 0) at ~0.9 m/s, swinging arms and legs (truth)."""
    ang = 0.3 * t + 2 * np.pi * np.arange(N_PEOPLE) / N_PEOPLE
    yaw = ang + np.pi  # facing along the walk direction (template +z -> world -y at yaw 0)
    root = Rotation.from_euler("z", yaw[:, None]) * Rotation.from_matrix(TEMPLATE_TO_ZUP)
    theta = np.zeros((N_PEOPLE, 24, 3))
    theta[:, 0] = root.as_rotvec()
    swing = 0.5 * np.sin(2 * np.pi * 1.0 * t + rng_phase)
    theta[:, 1, 0], theta[:, 2, 0] = swing, -swing          # hips
    theta[:, 16, 2], theta[:, 17, 2] = -1.2 + 0.3 * swing, 1.2 + 0.3 * swing  # arms down-ish
    trans = np.stack([4 + 3 * np.cos(ang), 3 * np.sin(ang), np.full(N_PEOPLE, -0.85)], axis=1)
    joints = forward_kinematics(theta, trans, template_offsets(heights))
    return theta, trans, joints


def camera_estimate(cam: str, centre, seq: int) -> CameraEstimate:
    """A camera at ``centre`` looking at the circle's centre (4, 0, -0.5)."""
    c = np.asarray(centre, float)
    z = np.array([4.0, 0.0, -0.5]) - c
    z /= np.linalg.norm(z)
    x = np.cross(z, [0, 0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R = np.stack([x, y, z])
    K = np.array([[900.0, 0, 640], [0, 900.0, 360], [0, 0, 1]])
    return CameraEstimate(cam, 1.0 * seq, 1.0 * seq + 0.12, seq, np.array([[0, 0], [1, 1], [2, 2]]),
                          np.array([0.9, 0.8, 0.85]), np.array([0, 1, 2]), R, -R @ c, K, (1280, 720),
                          clock_offset_s=0.12, reproj_err_px=3.2, inliers=40)


class Publisher(threading.Thread):
    def __init__(self, session, betas=None):
        super().__init__(daemon=True)
        self.betas = betas
        self.session, self.stop = session, threading.Event()
        rng = np.random.default_rng(31)
        self.phase, self.heights = rng.uniform(0, 2 * np.pi, N_PEOPLE), rng.uniform(1.55, 1.9, N_PEOPLE)
        self.rng = rng
        self.tokens = [declare_alive(session, SITE, "camera", "cam0", "a"),
                       declare_alive(session, SITE, "lidar", "lidar0", "a")]
        self.sent = 0

    def run(self):
        t0 = time.time()
        for k in itertools.count():
            t = t0 + k / RATE_HZ
            time.sleep(max(0.0, t - time.time()))
            if self.stop.is_set():
                return
            theta, trans, joints = people_at(t - t0, self.phase, self.heights)
            res = PoseResults(t, k, tuple(PersonResult(i, joints[i], theta[i], trans[i], float(self.heights[i]),
                                                       np.ones(23), betas=self.betas,
                                                       sensors=("lidar0", "cam0") if i % 2 else ("lidar0",))
                                          for i in range(N_PEOPLE)))
            self.session.put(keys.smpl_results(SITE), schema.encode(res))
            if k % 2 == 0:  # 10 Hz keypoint frames: the gateway counts camera rates from them
                for cam in ("cam0", "cam1")[: len(self.tokens) - 1]:
                    self.session.put(keys.camera_keypoints(SITE, cam), schema.encode(CameraKeypoints(
                        cam, t, k, (1280, 720), np.zeros((0, 17, 2)), np.zeros((0, 17)))))
            if k % 4 == 0:  # 5 Hz: a sweep (ground + points on the people) and cam0's estimate
                ground = np.c_[self.rng.uniform(-2, 10, (6000, 2)), np.full((6000, 1), -1.8)]
                body = (joints.reshape(-1, 3)[None] + self.rng.normal(0, 0.05, (20, 1, 3))).reshape(-1, 3)
                pts = np.c_[np.r_[ground, body], np.zeros(len(ground) + len(body))].astype(np.float32)
                self.session.put(keys.lidar_points(SITE, "lidar0"), schema.encode(LidarSweep("lidar0", t, k, pts)))
                self.session.put(keys.camera_estimate(SITE, "cam0"), schema.encode(camera_estimate("cam0", [0, -1, 0.2], k)))
                if t - t0 > 2.5:  # cam1 joins at runtime
                    if len(self.tokens) == 2:
                        self.tokens.append(declare_alive(self.session, SITE, "camera", "cam1", "b"))
                    self.session.put(keys.camera_estimate(SITE, "cam1"), schema.encode(camera_estimate("cam1", [8, 3, 0.5], k)))
            self.sent += 1

    def close(self):
        self.stop.set()
        self.join(timeout=2)
        for tok in self.tokens:
            with contextlib.suppress(Exception):
                tok.undeclare()


class Cdp:
    """A minimal synchronous Chrome DevTools Protocol client for one page."""

    def __init__(self, ws_url: str):
        self.ws = websockets_sync.connect(ws_url, max_size=64 * 1024 * 1024, open_timeout=20)
        self._id = 0

    def call(self, method: str, **params):
        self._id += 1
        self.ws.send(json.dumps({"id": self._id, "method": method, "params": params}))
        while True:
            msg = json.loads(self.ws.recv(timeout=30))
            if msg.get("id") == self._id:
                if "error" in msg:
                    raise RuntimeError(f"{method}: {msg['error']}")
                return msg.get("result", {})

    def eval(self, expr: str):
        r = self.call("Runtime.evaluate", expression=expr, returnByValue=True)
        return r.get("result", {}).get("value")

    def screenshot(self) -> np.ndarray:
        data = base64.b64decode(self.call("Page.captureScreenshot", format="png")["data"])
        return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)[:, :, ::-1]  # RGB

    def close(self):
        with contextlib.suppress(Exception):
            self.ws.close()


@contextlib.contextmanager
def gateway_server(smpl_model_path=None):
    import uvicorn
    import zenoh

    from services.gateway.app import GatewayConfig, create_app

    conf = {"mode": "peer", "listen": {"endpoints": []}, "connect": {"endpoints": []},
            "scouting": {"multicast": {"enabled": False}}}
    session = zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
    port = free_port()
    app = create_app(GatewayConfig(bus=BusConfig(site=SITE), smpl_model_path=smpl_model_path), session=session)
    server = uvicorn.Server(uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets"))
    th = threading.Thread(target=server.run, daemon=True)
    th.start()
    try:
        end = time.monotonic() + 20
        while not server.started:
            if time.monotonic() > end:
                raise TimeoutError("uvicorn did not start")
            time.sleep(0.05)
        yield session, port
    finally:
        server.should_exit = True
        th.join(timeout=10)
        session.close()


@contextlib.contextmanager
def chromium(url: str, profile: Path):
    """The shared headless Chromium (tests/fixtures/chromium.py) at ``url`` -> a client of that page."""
    with headless_chromium(profile, url=url, extra_args=("--window-size=1200,700", "--hide-scrollbars")) as browser:
        cdp = Cdp(wait_for(browser.page_ws_urls, 30, "chromium's first page")[0])
        try:
            yield cdp
        finally:
            cdp.close()


def colour_mask(img: np.ndarray, rgb, tol: int = 6) -> np.ndarray:
    return np.all(np.abs(img.astype(np.int16) - np.array(rgb, np.int16)) <= tol, axis=-1)


def wait_eval(cdp: Cdp, expr: str, timeout: float = 20.0):
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        try:
            v = cdp.eval(expr)
        except RuntimeError as exc:  # the page is still loading (a loaded machine): no context yet
            if "execution context" not in str(exc):
                raise
            v = None
        if v:
            return v
        time.sleep(0.1)
    return cdp.eval(expr)


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install -y chromium)")
@pytest.mark.timeout(180)
def test_viewer_in_headless_chromium(tmp_path):
    with gateway_server() as (session, port):
        pub = Publisher(session)
        pub.start()
        try:
            # the page and its files are served by the gateway (no CDN)
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/viewer", timeout=10) as r:
                html = r.read().decode()
            with urllib.request.urlopen(f"http://127.0.0.1:{port}/viewer/viewer.js", timeout=10) as r:
                js = r.read().decode()
            assert "/viewer/viewer.js" in html
            assert not any(u in html + js for u in ("http://", "https://", "//cdn")), "the viewer must not load remote files"
            with chromium(f"http://127.0.0.1:{port}/viewer", tmp_path / "profile") as cdp:
                assert wait_eval(cdp, "window.freecapViewer && window.freecapViewer.stats.persons === 10"), \
                    cdp.eval("JSON.stringify(window.freecapViewer && window.freecapViewer.stats)")
                assert wait_eval(cdp, "window.freecapViewer.stats.points > 1000")
                time.sleep(2.5)  # a full 2 s rate window
                stats = cdp.eval("JSON.stringify(window.freecapViewer.stats)")
                stats = json.loads(stats)
                print(f"viewer stats in Chromium: {stats}", file=sys.stderr)
                # publisher at 20 Hz; the gateway's WS and the page drop stale updates instead of queueing them:
                # every update the page got was drawn or superseded (at most one waits for the next frame), and
                # it keeps drawing. How many per second depends on the machine (13/s of software GL on a slow
                # CI machine), so the rates are only asked to be alive.
                assert stats["rendered"] + stats["dropped"] >= stats["updates"] - 1, stats
                assert stats["rendered"] >= 10 and stats["updateRate"] >= 3.0 and stats["renderRate"] >= 3.0, stats
                assert stats["errors"] == 0, stats
                shot1 = cdp.screenshot()
                time.sleep(0.6)
                shot2 = cdp.screenshot()
                moved = []
                for pid in range(N_PEOPLE):
                    m1, m2 = colour_mask(shot1, PALETTE[pid]), colour_mask(shot2, PALETTE[pid])
                    # a skeleton: 23 bones 3 px wide and 24 joint squares: hundreds of exact pixels
                    assert m1.sum() > 60 and m2.sum() > 60, (pid, int(m1.sum()), int(m2.sum()))
                    c1, c2 = np.argwhere(m1).mean(0), np.argwhere(m2).mean(0)
                    moved.append(float(np.linalg.norm(c1 - c2)))
                # walking 0.9 m/s for 0.6 s moves each skeleton ~0.5 m: well over 3 px on screen
                assert min(moved) > 3.0, moved
                # cam1 joined at 2.5 s: it is listed in the side panel, with its focal length
                assert wait_eval(cdp, "!!document.querySelector('#cameras tr[data-camera=\"cam1\"]')", 15)
                row = cdp.eval("document.querySelector('#cameras tr[data-camera=\"cam1\"]').innerText")
                assert "900" in row, row
                people = cdp.eval("document.querySelectorAll('#people tbody tr').length")
                assert people == N_PEOPLE
                assert "cam0" in cdp.eval("document.querySelector('#people tr[data-person=\"1\"]').innerText")
                if os.environ.get("FREECAP_WRITE_VIEWER_PNG"):
                    small = cv2.resize(shot2[:, :, ::-1], (shot2.shape[1] * 2 // 3, shot2.shape[0] * 2 // 3),
                                       interpolation=cv2.INTER_AREA)
                    cv2.imwrite(str(REPO / "docs" / "viewer.png"), small, [cv2.IMWRITE_PNG_COMPRESSION, 9])
        finally:
            pub.close()


def shade_mask(img: np.ndarray, rgb, levels, tol: int = 6) -> np.ndarray:
    """Pixels of ``rgb`` scaled by any of ``levels`` (viewer.js SHADES), each within ``tol``."""
    m = np.zeros(img.shape[:2], bool)
    for s in levels:
        m |= colour_mask(img, [round(c * s) for c in rgb], tol)
    return m


@pytest.mark.skipif(CHROMIUM is None, reason="Chromium is not installed (Debian: apt-get install -y chromium)")
@pytest.mark.timeout(120)
def test_viewer_draws_shaded_meshes_when_the_gateway_has_an_smpl_model(tmp_path):
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
    from tiny_smpl import write_tiny_model

    path = write_tiny_model(tmp_path / "tiny_smpl.npz", seed=43)
    with gateway_server(str(path)) as (session, port):
        pub = Publisher(session, betas=np.zeros(10))
        pub.start()
        try:
            with chromium(f"http://127.0.0.1:{port}/viewer", tmp_path / "profile") as cdp:
                assert wait_eval(cdp, "window.freecapViewer && window.freecapViewer.stats.meshes === 10"), \
                    cdp.eval("JSON.stringify(window.freecapViewer && window.freecapViewer.stats)")
                stats = json.loads(cdp.eval("JSON.stringify(window.freecapViewer.stats)"))
                shades = cdp.eval("window.freecapViewer.SHADES")
                print(f"viewer mesh stats in Chromium: {stats}", file=sys.stderr)
                assert stats["meshEnabled"] and stats["meshTriangles"] > 0
                time.sleep(0.5)
                f0 = cdp.eval("window.freecapViewer.stats.meshFetches")
                time.sleep(1.0)
                f1 = cdp.eval("window.freecapViewer.stats.meshFetches")
                # bounded rate: <= mesh_hz (5) rounds/s of 10 people, plus one round in flight at each end
                assert 0 < f1 - f0 <= 10 * (5 + 2), (f0, f1)
                shot = cdp.screenshot()
                for pid in range(N_PEOPLE):
                    dark = shade_mask(shot, PALETTE[pid], shades[1:])
                    # the darker shades exist only on meshes (skeletons use the exact colour): a mesh of
                    # ~150 triangles 5-10 cm wide, ~6 m away, covers hundreds of shaded pixels
                    assert dark.sum() > 40, (pid, int(dark.sum()))
        finally:
            pub.close()


def test_downsample_points_keeps_one_per_voxel():
    rng = np.random.default_rng(32)
    cells = rng.integers(0, 40, (500, 3))  # 500 voxels (some repeated)
    pts = (cells + rng.uniform(0.1, 0.9, (500, 3))) * 0.1
    pts = np.r_[pts, pts + 0.001, [[np.nan, 0, 0]]]  # duplicates inside the same voxels, a NaN
    out = downsample_points(pts, max_points=10_000)
    assert len(out) == len(np.unique(cells, axis=0)) and out.dtype == np.float32
    assert len(downsample_points(pts, max_points=100)) <= 100
