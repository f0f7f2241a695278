"""Phone cameras: the hub, the WebSocket protocol, the QR code, and the page in real Chromium."""

from __future__ import annotations

import json
import shutil
import subprocess
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from fixtures.chromium import CHROMIUM, SKIP_REASON, headless_chromium, wait_for, write_y4m
from starlette.testclient import TestClient
from starlette.websockets import WebSocketDisconnect

from services.sources.phone import (
    REFUSED_CODE,
    PhoneHub,
    PhoneSource,
    encode_frame_message,
    parse_frame_message,
    qr_matrix,
    qr_terminal,
)
from services.sources.phone_server import PhoneServer, make_phone_app


def _jpeg(img):
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])
    return buf.tobytes()


def test_frame_message_round_trip_and_rejects():
    img = np.zeros((48, 64, 3), np.uint8)
    msg = encode_frame_message(seq=7, t=1700000000.25, jpeg=_jpeg(img), width=64, height=48, focal_px=50.0)
    fr = parse_frame_message("phone-1", msg, received_t=1.0)
    assert (fr.seq, fr.t, fr.width, fr.height, fr.focal_px) == (7, 1700000000.25, 64, 48, 50.0)
    assert fr.decode().shape == (48, 64, 3)
    np.testing.assert_allclose(fr.K, [[50, 0, 31.5], [0, 50, 23.5], [0, 0, 1]])  # centre of a 64x48 image
    for bad in (b"", b"\x05\x00\x00\x00{}", msg[:4] + b"x" * 10, encode_frame_message(
            seq=1, t=0.0, jpeg=b"not a jpeg", width=1, height=1)):
        with pytest.raises(ValueError):
            parse_frame_message("phone-1", bad)


def test_hub_queue_is_bounded_and_counts_drops():
    hub = PhoneHub(token="tok", queue_size=2)
    cid = hub.join("client-a")
    jpg = _jpeg(np.zeros((8, 8, 3), np.uint8))
    for i in range(5):
        hub.put(parse_frame_message(cid, encode_frame_message(seq=i, t=float(i), jpeg=jpg, width=8, height=8)))
    assert hub.dropped(cid) == 3
    assert [hub.get(cid, 0.1).seq for _ in range(2)] == [3, 4]  # only the newest two were kept
    assert hub.get(cid, 0.01) is None
    hub.leave(cid)
    assert hub.join("client-a") == cid           # same browser tab reconnecting keeps its camera id
    assert hub.join("client-b") == "phone-2"
    assert hub.join("client-a") == "phone-3"     # already connected elsewhere: a new id
    assert not hub.check_token("wrong") and not hub.check_token(None) and hub.check_token("tok")


def test_websocket_protocol_and_refused_token():
    hub = PhoneHub(token="secret-token")
    client = TestClient(make_phone_app(hub))
    page = client.get("/phone?token=anything")
    assert page.status_code == 200 and "getUserMedia" in page.text and "<script src" not in page.text  # no CDN
    with client.websocket_connect("/phone/ws?token=nope") as ws:
        with pytest.raises(WebSocketDisconnect) as exc:
            ws.send_bytes(b"\x00" * 8)
            ws.receive_text()
        assert exc.value.code == REFUSED_CODE
    assert hub.stats()["refused"] == 1 and hub.cameras() == []

    img = np.full((48, 64, 3), 128, np.uint8)
    with client.websocket_connect("/phone/ws?token=secret-token") as ws:
        ws.send_text(json.dumps({"type": "hello", "client_id": "c1", "width": 64, "height": 48}))
        welcome = ws.receive_json()
        assert welcome == {"type": "welcome", "camera_id": "phone-1"}
        ws.send_bytes(encode_frame_message(seq=0, t=10.0, jpeg=_jpeg(img), width=64, height=48))
        assert ws.receive_json()["people"] is None        # nothing reported yet
        fr = hub.get("phone-1", 1.0)
        assert fr.seq == 0 and fr.t == 10.0 and fr.decode().shape == (48, 64, 3)
        hub.report_people("phone-1", 3)
        ws.send_bytes(b"garbage")                           # counted, no ack, connection stays
        ws.send_bytes(encode_frame_message(seq=1, t=10.1, jpeg=_jpeg(img), width=64, height=48))
        ack = ws.receive_json()
        assert ack["seq"] == 1 and ack["people"] == 3
        assert client.get("/phone/status?token=secret-token").json()["phones"]["phone-1"]["frames"] == 2
    deadline = time.monotonic() + 5
    while hub.cameras() and time.monotonic() < deadline:
        time.sleep(0.01)
    st = hub.stats()
    assert hub.cameras() == [] and st["bad_frames"] == 1 and st["left"] == 1


def test_phone_source_yields_until_phone_leaves():
    hub = PhoneHub(token="t", queue_size=8)
    cid = hub.join()
    rng = np.random.default_rng(0)
    ramp = np.linspace(0, 200, 24)[None, :, None] * np.ones((16, 1, 3))
    imgs = [(ramp + rng.uniform(0, 50)).astype(np.uint8) for _ in range(3)]  # smooth: JPEG keeps it
    for i, im in enumerate(imgs):
        hub.put(parse_frame_message(cid, encode_frame_message(seq=i, t=5.0 + i, jpeg=_jpeg(im), width=24, height=16)))
    hub.leave(cid)  # queued frames of a phone that left are discarded
    assert list(PhoneSource(hub, cid).frames()) == []
    cid = hub.join()
    src = PhoneSource(hub, cid, poll_s=0.05)
    jpg = _jpeg(imgs[0])
    threading.Timer(0.1, lambda: hub.put(parse_frame_message(
        cid, encode_frame_message(seq=0, t=9.0, jpeg=jpg, width=24, height=16)))).start()
    threading.Timer(0.3, lambda: hub.leave(cid)).start()
    got = list(src.frames())
    assert len(got) == 1 and abs(got[0][0] - time.time()) < 1.0  # no clock exchange yet: stamped on arrival
    assert src.clock_source == "arrival" and got[0][2] is None  # its time uncertainty: unknown
    # JPEG q90 of a smooth grey ramp: within a few levels (measured < 2)
    assert np.abs(got[0][1].astype(int) - imgs[0]).mean() < 4


def test_qr_code_decodes_back_to_the_join_url():
    hub = PhoneHub(token="Zq3-abc_123")
    url = hub.join_url("https://192.168.1.20:8000/")
    assert url == "https://192.168.1.20:8000/phone?token=Zq3-abc_123"
    m = qr_matrix(url)
    img = np.where(np.kron(m, np.ones((8, 8), bool)), 0, 255).astype(np.uint8)
    decoded, _, _ = cv2.QRCodeDetector().detectAndDecode(img)
    assert decoded == url
    # the terminal rendering is the same matrix, two module rows per character row
    lines = qr_terminal(url).splitlines()
    assert len(lines) == (len(m) + 1) // 2 and all(len(line) == m.shape[1] for line in lines)
    top = np.array([[c in "\u2588\u2580" for c in line] for line in lines])  # light upper half
    np.testing.assert_array_equal(~top, m[0::2])


def test_announce_prints_url_and_qr():
    import io

    hub = PhoneHub(token="abc")
    out = io.StringIO()
    url = hub.announce("https://10.1.2.3:8443", stream=out)
    text = out.getvalue()
    assert url == "https://10.1.2.3:8443/phone?token=abc" and url in text
    assert text.count("\u2588") > 100  # the QR code's light modules (decoded in the test above)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl CLI not installed (needed to make a test certificate)")
def test_phone_server_over_https_with_self_signed_certificate(tmp_path):
    """Phones need HTTPS for getUserMedia: the page and the WebSocket work over TLS."""
    import ssl

    import httpx
    from websockets.sync.client import connect

    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-keyout", str(key), "-out", str(cert),
                    "-days", "1", "-subj", "/CN=freecap-test",
                    "-addext", "subjectAltName=IP:127.0.0.1"], check=True, capture_output=True, timeout=60)
    hub = PhoneHub(token="tls-token")
    server = PhoneServer(hub, host="127.0.0.1", port=0, ssl_certfile=str(cert), ssl_keyfile=str(key)).start()
    try:
        assert server.base_url == f"https://127.0.0.1:{server.port}"
        r = httpx.get(hub.join_url(server.base_url), verify=str(cert))
        assert r.status_code == 200 and "getUserMedia" in r.text
        ctx = ssl.create_default_context(cafile=str(cert))  # verified: the certificate names IP 127.0.0.1
        with connect(f"wss://127.0.0.1:{server.port}/phone/ws?token=tls-token", ssl=ctx, open_timeout=10) as ws:
            ws.send(json.dumps({"type": "hello", "client_id": "tls"}))
            assert json.loads(ws.recv(timeout=10)) == {"type": "welcome", "camera_id": "phone-1"}
            jpg = _jpeg(np.zeros((8, 8, 3), np.uint8))
            ws.send(encode_frame_message(seq=0, t=1.0, jpeg=jpg, width=8, height=8))
            assert json.loads(ws.recv(timeout=10))["seq"] == 0
        assert hub.stats()["joined"] == 1
    finally:
        server.stop()


# --------------------------------------------------------------------------- real Chromium
VW, VH, N_PEOPLE = 320, 240, 3


def _write_y4m(path: Path, frames: int = 10):
    """A fake camera: N_PEOPLE white bars on black."""
    def frame(i):
        y = np.full((VH, VW), 16, np.uint8)
        for p in range(N_PEOPLE):
            x0 = 30 + 100 * p + (i % 5)
            y[40:200, x0:x0 + 40] = 235
        return y

    write_y4m(path, (frame(i) for i in range(frames)))


def _count_people(img):
    """Stand-in for pose2d: bright connected regions of a decoded phone frame."""
    mask = (cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) > 128).astype(np.uint8)
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask)
    return int(np.sum(stats[1:, cv2.CC_STAT_AREA] > 200))


def _state(cdp, sid):
    """The phone page's state (``window.freecap``) and its status / people lines."""
    return json.loads(cdp.evaluate(
        "JSON.stringify({s: window.freecap || null, "
        "text: document.getElementById('status') && document.getElementById('status').textContent, "
        "people: document.getElementById('people') && document.getElementById('people').textContent})", session=sid))


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_phone_page_end_to_end_in_headless_chromium(tmp_path):
    hub = PhoneHub(queue_size=2)
    server = PhoneServer(hub, host="127.0.0.1", port=0).start()
    port = server.port

    # the camera ingestor stand-in: drains every phone, checks frames, reports people seen
    seen: dict[str, list] = {}
    stop = threading.Event()

    def consume():
        while not stop.is_set():
            cams = hub.cameras()
            if not cams:
                time.sleep(0.02)
            for cid in cams:
                fr = hub.get(cid, timeout=0.02)
                if fr is None:
                    continue
                img = fr.decode()
                seen.setdefault(cid, []).append((fr.t, fr.received_t, img.shape, fr.width, fr.height))
                hub.report_people(cid, _count_people(img))

    ct = threading.Thread(target=consume, daemon=True)
    ct.start()

    y4m = tmp_path / "fake.y4m"
    _write_y4m(y4m)
    try:
        with headless_chromium(tmp_path / "profile", fake_video=y4m) as browser:
            cdp = browser.cdp
            base = f"http://127.0.0.1:{port}/phone?fps=8&token="
            (t1, s1), (_t2, s2) = cdp.open_page(base + hub.token), cdp.open_page(base + hub.token)  # two at once

            def both_see_people():
                a, b = _state(cdp, s1), _state(cdp, s2)
                ok = all(x["s"] and x["s"]["status"] == "connected" and x["s"]["people"] == N_PEOPLE for x in (a, b))
                return (a, b) if ok else None

            a, b = wait_for(both_see_people, 60, "both pages connected and showing the people count")
            assert {a["s"]["cameraId"], b["s"]["cameraId"]} == {"phone-1", "phone-2"}
            assert a["text"].startswith("connected as phone-") and a["people"] == f"{N_PEOPLE} people seen"
            assert sorted(hub.cameras()) == ["phone-1", "phone-2"]
            for cid in ("phone-1", "phone-2"):
                frames = seen[cid]
                assert len(frames) >= 2
                t = np.array([f[0] for f in frames])
                assert np.all(np.diff(t) > 0)                     # capture times increase
                # the phone's clock is this machine's here: capture precedes arrival by < 2 s
                recv = np.array([f[1] for f in frames])
                assert np.all((recv - t > -0.5) & (recv - t < 2.0))
                assert all(f[2] == (VH, VW, 3) and (f[3], f[4]) == (VW, VH) for f in frames)  # 320 <= max width 640

            # one page closes: its camera leaves, the other keeps streaming
            cdp.call("Target.closeTarget", {"targetId": t1})
            wait_for(lambda: len(hub.cameras()) == 1, 20, "the closed page's camera to leave")
            left = hub.cameras()[0]
            n_before = len(seen[left])
            wait_for(lambda: len(seen[left]) > n_before + 2, 20, "the remaining page to keep streaming")

            # a page with a wrong token is refused, counted, and says so
            _, s3 = cdp.open_page(f"http://127.0.0.1:{port}/phone?token=wrong")
            bad = wait_for(lambda: (x := _state(cdp, s3))["s"] and x["s"]["status"] == "refused" and x, 30, "refusal")
            assert "invalid join token" in bad["text"]
            assert hub.stats()["refused"] == 1 and len(hub.cameras()) == 1
    finally:
        stop.set()
        server.stop()


@pytest.mark.skipif(CHROMIUM is None, reason=SKIP_REASON)
def test_phone_page_rejoins_by_itself_after_a_server_restart(tmp_path):
    """camera-live restarts (here: its phone server and hub are replaced, same port, same token: the
    capture secret's): the open page re-joins by itself, nobody touches the phone."""
    hub = PhoneHub(token="capture-token")
    server = PhoneServer(hub, host="127.0.0.1", port=0).start()
    port = server.port
    y4m = tmp_path / "fake.y4m"
    _write_y4m(y4m)
    server2 = None
    try:
        with headless_chromium(tmp_path / "profile", fake_video=y4m) as browser:
            cdp = browser.cdp
            _, sid = cdp.open_page(f"http://127.0.0.1:{port}/phone?fps=5&token=capture-token")
            wait_for(lambda: hub.cameras() and _state(cdp, sid)["s"]["status"] == "connected", 30, "the page connected")
            server.stop()  # camera-live goes down ...
            wait_for(lambda: _state(cdp, sid)["s"]["status"] == "disconnected", 20, "the page to notice")
            hub2 = PhoneHub(token="capture-token")  # ... and a new one comes up with the same token
            server2 = PhoneServer(hub2, host="127.0.0.1", port=port).start()
            wait_for(lambda: hub2.cameras() and _state(cdp, sid)["s"]["status"] == "connected", 30, "the page re-joined")
            cam = hub2.cameras()[0]
            assert hub2.get(cam, timeout=5) is not None  # and streams again
    finally:
        for s in (server, server2):
            if s is not None:
                s.stop()


def test_malformed_frames_and_clock_messages_are_counted_drops_and_the_phone_stays():
    """Bad input on the phone path is dropped and counted, never fatal: frame headers with NaN, infinite or
    absurd fields, and clock messages that are not JSON, lack finite times or give an implausible sample."""
    hub = PhoneHub(token="tok")
    client = TestClient(make_phone_app(hub))
    jpg = _jpeg(np.full((48, 64, 3), 128, np.uint8))

    def frame(**hdr):
        h = json.dumps({"seq": 0, "t": 10.0, "width": 64, "height": 48, **hdr}).encode()
        return len(h).to_bytes(4, "little") + h + jpg

    bad_frames = [frame(t=float("nan")), frame(t=float("inf")), frame(t="soon"), frame(width=0), frame(height=-48),
                  frame(width=65), frame(seq=None), b"\x01\x00", (5000).to_bytes(4, "little") + b"{}"]
    bad_clock = ["not json", '{"type": "sync", "t0": NaN}', '{"type": "sync", "t0": "now"}',
                 '{"type": "sync", "t0": true}', '{"type": "sync_result", "t0": 1.0}',
                 '{"type": "sync_result", "t0": NaN, "t1": 1, "t2": 1, "t3": 1}',
                 '{"type": "sync_result", "t0": 0, "t1": 1, "t2": 1, "t3": 9}',      # a 9 s round trip
                 '{"type": "sync_result", "t0": 0, "t1": 2, "t2": 1, "t3": 3}']      # replied before it received
    with client.websocket_connect("/phone/ws?token=tok") as ws:
        ws.send_text(json.dumps({"type": "hello", "client_id": "c1", "width": 64, "height": 48}))
        assert ws.receive_json()["camera_id"] == "phone-1"
        for msg in bad_frames:
            ws.send_bytes(msg)
        for text in bad_clock:
            ws.send_text(text)
        ws.send_text('{"type": "keepalive"}')                  # neither a frame nor a clock message: ignored
        ws.send_text('{"type": "sync", "t0": 5.0}')            # still answered
        assert ws.receive_json()["type"] == "sync"
        ws.send_bytes(frame(seq=3, t=10.5, focal_px=float("nan")))  # a NaN focal length: unknown, the frame kept
        assert ws.receive_json()["seq"] == 3
        assert hub.get("phone-1", 1.0).focal_px is None
        st = hub.stats()
    assert st["bad_frames"] == len(bad_frames) and st["bad_clock"] == len(bad_clock), st
    assert hub.clock("phone-1").samples == 0 and not hub.clock("phone-1").synced


def test_a_stamp_that_cannot_be_the_capture_time_is_stamped_on_arrival_and_counted():
    hub = PhoneHub(token="t", queue_size=8)
    cid = hub.join()
    now = time.time()
    for k in range(4):  # a synced clock: the phone is 100 s behind the host, 2 ms round trips
        hub.clock(cid).add_sample(now - 100 + 0.01 * k, now + 0.01 * k + 0.001, now + 0.01 * k + 0.001,
                                  now - 100 + 0.01 * k + 0.002)
    jpg = _jpeg(np.zeros((8, 8, 3), np.uint8))
    src = PhoneSource(hub, cid)
    stamps = {"good": now - 100, "future": now - 100 + 60.0, "past": now - 100 - 3600.0, "absurd": 1e300}
    got = {}
    for name, t in stamps.items():
        fr = parse_frame_message(cid, encode_frame_message(seq=0, t=t, jpeg=jpg, width=8, height=8), received_t=now + 0.03)
        got[name] = (src.host_time(fr), src.clock_source)
    assert abs(got["good"][0] - now) < 0.01 and got["good"][1] == "sync"
    for name in ("future", "past", "absurd"):  # after arrival, an hour before it, 1e300 s: on arrival
        assert got[name] == (now + 0.03, "arrival"), (name, got[name])
    assert src.implausible_stamps == 3 and src.status()["implausible_stamps"] == 3


def test_phone_stamps_go_onto_the_lidar_time_base_once_it_is_declared():
    """A LiDAR replayed from LiDAR time 0 at wall time epoch_wall: a phone frame at host time h is at LiDAR
    time h - epoch_wall + t0 (services/bus/service.py LIDAR_TIME_BASE), and says so (``t_lidar_base``, the frames'
    4th element: the fuser reads the offset as known only then); before any is declared, host time, and says not."""
    hub = PhoneHub(token="t", queue_size=8)
    cid = hub.join()
    base = {"tb": None}
    src = PhoneSource(hub, cid, poll_s=0.05, lidar_time_base=lambda: base["tb"])
    jpg = _jpeg(np.zeros((8, 8, 3), np.uint8))
    for seq in range(2):
        hub.put(parse_frame_message(cid, encode_frame_message(seq=seq, t=0.0, jpeg=jpg, width=8, height=8),
                                    received_t=1000.0 + seq))
    frames = src.frames()
    first = next(frames)
    assert first[0] == 1000.0 and src.status()["clock"]["lidar_time_base"] is None  # not declared yet
    assert first[3] is False  # host time: not the LiDAR's time base
    base["tb"] = (990.0, 2.0)
    second = next(frames)
    assert second[0] == 1001.0 - 990.0 + 2.0 and second[3] is True
    assert src.status()["clock"]["lidar_time_base"] == {"epoch_wall": 990.0, "t0": 2.0}
    hub.leave(cid)
