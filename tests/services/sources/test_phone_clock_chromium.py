"""Real Chromium pages whose clocks are 5 s ahead and 3 s behind join, are matched and are fused within 2 s.

The page's clock (``performance.timeOrigin``) is moved by an init script over the DevTools protocol before
the page loads; the server's clock exchange (services/sources/clock_sync.py) must put the pages' frames on
the host clock. Each page's camera (Chromium's fake capture) plays a video of a synthetic scene
(tests/fixtures/matching_scenes.py: 3 people walking, seen from a static camera) whose frames carry their
index as a bar code; the consumer -- the camera ingestor's stand-in -- reads it back from the phone's JPEG
and takes that frame's 2D keypoints from the scene (in place of a pose model: the people of the image are
known exactly). The LiDAR side is the scene's 3D people of the same frame, stamped with the host time the
phone frame arrived (the host clock, independent of the page's): a phone stamped on its own clock would be
5 s or 3 s off and never match. The consumer runs the real matcher and fuser (freecap_core) on the
host-stamped frames and checks that within 2 s of joining the phone is matched (right people) and fused.
No data download; needs Debian's Chromium (``apt-get install -y chromium``), skipped with that reason
otherwise.
"""

from __future__ import annotations

import dataclasses
import math
import threading
import time

import cv2
import numpy as np
import pytest
from fixtures.chromium import CHROMIUM, SKIP_REASON, headless_chromium, wait_for, write_y4m
from fixtures.matching_scenes import make_scene

from freecap_core.frames import CameraKeypoints
from freecap_core.fusion import CameraView, Fuser
from freecap_core.matching import CameraMatcher
from services.sources.phone import PhoneHub, PhoneSource
from services.sources.phone_server import PhoneServer

SKEWS_S = {"ahead": 5.0, "behind": -3.0}
W, H, FPS, SECONDS = 640, 360, 10, 12.0
BITS, BLOCK = 12, 20  # bar code: the frame index and its complement, 24 blocks of 20 px along the bottom
JOIN_TO_FUSED_S = 2.0


def _scene():
    # 3 people ~12 m from the camera, 0.5 px noise; LiDAR and camera both at 10 Hz (camera 20 ms later)
    return make_scene(3, P=3, seconds=SECONDS + 0.2, lidar_hz=FPS, fps=FPS, size=(W, H), noise_px=0.5)


def _frame_image(sc, i: int) -> np.ndarray:
    """Video frame ``i``: the scene's 2D people as dots (for a person looking at it) and the bar code."""
    y = np.full((H, W), 16, np.uint8)
    for kp in sc.camera[i].keypoints:
        for u, v in kp:
            if np.isfinite(u) and np.isfinite(v):
                cv2.circle(y, (int(round(u)), int(round(v))), 2, 200, -1)
    bits = [(i >> b) & 1 for b in range(BITS)] + [1 - ((i >> b) & 1) for b in range(BITS)]
    for k, bit in enumerate(bits):
        y[H - BLOCK:, k * BLOCK:(k + 1) * BLOCK] = 235 if bit else 16
    return y


def _read_index(img) -> int | None:
    """The frame index of a decoded phone JPEG (BGR), or None when the bar code does not check."""
    g = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    if g.shape != (H, W):
        return None
    bits = [int(g[H - BLOCK // 2, k * BLOCK + BLOCK // 2] > 128) for k in range(2 * BITS)]
    if any(a == b for a, b in zip(bits[:BITS], bits[BITS:])):
        return None
    return sum(bit << b for b, bit in enumerate(bits[:BITS]))


class _Consumer:
    """One phone's camera ingestor + LiDAR + matcher + fuser, on the host clock."""

    def __init__(self, hub: PhoneHub, sc):
        self.hub, self.sc = hub, sc
        self.rows: list[dict] = []
        self.joined: dict[str, float] = {}
        self._stop = threading.Event()
        self._th = threading.Thread(target=self._run, daemon=True)
        self._th.start()

    def stop(self):
        self._stop.set()
        self._th.join(5)

    def _run(self):
        state = {}
        while not self._stop.is_set():
            for cid in self.hub.cameras():
                if cid not in state:
                    self.joined[cid] = time.time()
                    state[cid] = {"src": PhoneSource(self.hub, cid, poll_s=0.02), "matcher": CameraMatcher(cid),
                                  "raw": CameraMatcher(cid), "fuser": Fuser(), "last_i": None, "last_t": -math.inf,
                                  "seq": 0}
                self._frame(cid, state[cid])
            time.sleep(0.002)

    def _frame(self, cid, st):
        fr = self.hub.get(cid, timeout=0.02)
        if fr is None:
            return
        t_host = st["src"].host_time(fr)
        i = _read_index(fr.decode())
        if i is None or i >= len(self.sc.camera):
            return
        m = st["matcher"]
        # the LiDAR saw frame i (and any skipped since the last) when it arrived: stamped on the host clock
        first = 0 if st["last_i"] is None or i < st["last_i"] else st["last_i"] + 1  # i < last: the video looped
        lidar = None
        for j in range(first, i + 1):
            t_l = fr.received_t - (i - j) / FPS
            if t_l > st["last_t"]:
                lidar = dataclasses.replace(self.sc.lidar[j], t=t_l)
                m.add_lidar(lidar)
                st["raw"].add_lidar(lidar)
                st["last_t"] = t_l
        st["last_i"] = i
        if lidar is None:
            return
        scene_frame = self.sc.camera[i]
        kp = CameraKeypoints(cid, t_host, st["seq"], (fr.width, fr.height), scene_frame.keypoints,
                             scene_frame.scores, K=fr.K)
        st["seq"] += 1
        est = m.process(kp)
        # the control: the same frames on the phone's own clock never match, and the matcher says why
        raw = st["raw"].process(dataclasses.replace(kp, t=fr.t))
        fused = st["fuser"].process(lidar, [CameraView(kp, est)])
        dets = self.sc.det_person[i]
        right = all(int(dets[d]) == int(lid) for lid, d in est.matches)
        self.rows.append({"cid": cid, "since": time.time() - self.joined[cid], "source": st["src"].clock_source,
                          "unc": st["src"].uncertainty_s, "t_phone": fr.t, "t_host": t_host, "t_recv": fr.received_t,
                          "status": est.status, "matched": len(est.matches), "right": right,
                          "fused": any(cid in s for s in fused.sensors), "clock_in_range": est.clock_in_range,
                          "raw_status": raw.status, "raw_residual_s": raw.clock_residual_s,
                          "raw_in_range": raw.clock_in_range})


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_pages_with_wrong_clocks_are_matched_and_fused_within_2_s(tmp_path):
    sc = _scene()
    n = min(len(sc.camera), len(sc.lidar))
    y4m = tmp_path / "scene.y4m"
    write_y4m(y4m, (_frame_image(sc, i) for i in range(n)), fps=FPS)
    assert all(_read_index(cv2.cvtColor(_frame_image(sc, i), cv2.COLOR_GRAY2BGR)) == i for i in (0, 7, n - 1))
    fov_deg = math.degrees(2 * math.atan((W / 2) / sc.K[0, 0]))  # the page sends focal_px = (w / 2) / tan(fov / 2)
    hub = PhoneHub(queue_size=2)
    server = PhoneServer(hub, host="127.0.0.1", port=0).start()
    consumer = _Consumer(hub, sc)
    try:
        with headless_chromium(tmp_path / "profile", fake_video=y4m) as browser:
            cdp = browser.cdp
            for name, skew in SKEWS_S.items():  # one page at a time: each plays the scene from its start
                before = set(hub.cameras())
                tid, sid = cdp.open_page("about:blank")
                cdp.call("Page.enable", session=sid)
                cdp.call("Page.addScriptToEvaluateOnNewDocument", {"source": (
                    "Object.defineProperty(performance, 'timeOrigin', "
                    f"{{value: performance.timeOrigin + {skew * 1000.0}, configurable: true}});")}, session=sid)
                cdp.call("Page.navigate", {"url": f"http://127.0.0.1:{server.port}/phone?fps={FPS}"
                                                  f"&fov_deg={fov_deg:.4f}&token={hub.token}"}, session=sid)
                cid = wait_for(lambda b=before: (set(hub.cameras()) - b) or None, 60, f"the {name} page to join").pop()
                wait_for(lambda c=cid: [r for r in consumer.rows if r["cid"] == c and r["since"] > 3.0], 30,
                         f"{name}: 3 s of frames")
                clock = hub.clock(cid).status()
                cdp.call("Target.closeTarget", {"targetId": tid})
                wait_for(lambda c=cid: c not in hub.cameras(), 20, f"the {name} page to leave")

                rows = [r for r in consumer.rows if r["cid"] == cid]
                early = [r for r in rows if r["since"] <= JOIN_TO_FUSED_S]
                assert early, f"{name}: no frame in the first 2 s"
                synced = [r for r in early if r["source"] == "sync"]
                assert synced, f"{name}: not synced within 2 s of joining"
                for r in synced:
                    # the browser runs on this machine, so its true capture instant on the host clock is t_phone - skew
                    assert abs(r["t_host"] - (r["t_phone"] - skew)) < 0.05, (name, r["t_host"] - (r["t_phone"] - skew))
                    assert r["t_host"] <= r["t_recv"] + 0.05 and r["unc"] is not None and r["unc"] < 0.05
                fused = [r for r in synced if r["fused"]]
                assert fused, (f"{name}: not fused within 2 s of joining",
                               [(round(r["since"], 2), r["source"], r["status"], r["matched"]) for r in early])
                assert all(r["right"] for r in rows if r["matched"]), f"{name}: a wrong match"
                assert all(r["clock_in_range"] for r in rows if r["source"] == "sync")
                # stamped on the phone's clock instead: not fused within 2 s, and from its 10th frame on the matcher
                # says clock_out_of_range with the residual (LiDAR minus phone time: -skew, plus the frame's way to
                # the consumer); 3 s behind it may later lock onto the people of 3 s before ("ambiguous": not fused),
                # still out of range
                assert not any(r["raw_status"] in ("ok", "tracking") for r in early)
                late = rows[12:]
                assert late, f"{name}: only {len(rows)} frames"
                odd = [(round(r["since"], 2), r["raw_status"]) for r in late
                       if r["raw_status"] not in ("clock_out_of_range", "ambiguous")]
                assert not odd, f"{name}: raw clock frames neither out of range nor ambiguous: {odd}"
                odd = [(round(r["since"], 2), r["raw_status"]) for r in late
                       if r["since"] <= JOIN_TO_FUSED_S and r["raw_status"] != "clock_out_of_range"]
                assert not odd, f"{name}: raw clock frames in the first 2 s not clock_out_of_range: {odd}"
                # the residual is LiDAR minus phone time: -skew plus the frames' way from capture to the consumer
                # (the LiDAR stand-in is stamped on arrival), which grows on a slow machine: measure it
                way_s = float(np.median([r["t_recv"] - r["t_host"] for r in late]))
                odd = [(round(r["since"], 2), r["raw_in_range"], round(r["raw_residual_s"] + skew - way_s, 3))
                       for r in late if r["raw_in_range"] or abs(r["raw_residual_s"] + skew - way_s) >= 0.3]
                assert not odd, f"{name}: raw residual off -skew + {way_s:.3f} s of transport: {odd}"
                assert abs(clock["offset_ms"] / 1000 + skew) < 0.05, clock
    finally:
        consumer.stop()
        server.stop()
