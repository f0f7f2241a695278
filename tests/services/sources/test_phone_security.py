"""The phone page on a shared network: decompression bombs refused before decoding (memory flat), wrong
tokens throttled with rate-limited logs, half-open and excess connections closed, hello fields cut, no
status/docs without the token, a maximum number of phones, and a token (and page) that survive a restart."""

from __future__ import annotations

import json
import logging
import os
import socket
import struct
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

from services.sources.phone import (
    FULL_CODE,
    REFUSED_CODE,
    THROTTLED_CODE,
    PhoneHub,
    encode_frame_message,
    jpeg_dimensions,
    parse_frame_message,
)
from services.sources.phone_server import PhoneServer

ROOT = Path(__file__).resolve().parents[3]


def _jpeg(w=64, h=48):
    ok, buf = cv2.imencode(".jpg", np.full((h, w, 3), 100, np.uint8))
    return buf.tobytes()


def _bomb(w=16000, h=16000) -> bytes:
    """A tiny JPEG whose frame header claims w x h px (what decoding would allocate: w*h*3 bytes)."""
    data = bytearray(_jpeg(8, 8))
    i = 2
    while True:
        marker, (seglen,) = data[i + 1], struct.unpack_from(">H", data, i + 2)
        if 0xC0 <= marker <= 0xC2:
            struct.pack_into(">HH", data, i + 5, h, w)
            return bytes(data)
        i += 2 + seglen


def _rss_mib() -> float:
    for line in open("/proc/self/status"):
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return 0.0


def _server(hub, **kw):
    return PhoneServer(hub, host="127.0.0.1", port=0, **kw).start()


def _hello(ws, client_id="c", **extra):
    ws.send(json.dumps({"type": "hello", "client_id": client_id, "width": 64, "height": 48, **extra}))
    return json.loads(ws.recv(timeout=5))


def test_jpeg_dimensions_come_from_the_jpeg_itself():
    assert jpeg_dimensions(_jpeg(64, 48)) == (64, 48)
    assert jpeg_dimensions(_bomb(16000, 16000)) == (16000, 16000) and len(_bomb()) < 1000
    for bad in (b"", b"\xff\xd8", b"\xff\xd8\xff\xd9", b"GIF89a"):
        with pytest.raises(ValueError):
            jpeg_dimensions(bad)
    small = encode_frame_message(seq=0, t=1.0, jpeg=_bomb(), width=64, height=48)  # lies about its size
    with pytest.raises(ValueError, match="16000x16000"):
        parse_frame_message("phone-1", small)
    with pytest.raises(ValueError, match="implausible"):
        parse_frame_message("phone-1", encode_frame_message(seq=0, t=1.0, jpeg=_bomb(), width=16000, height=16000))


def test_a_decompression_bomb_is_refused_with_memory_flat():
    hub = PhoneHub(token="tok")
    server = _server(hub)
    try:
        base = _rss_mib()
        with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=tok") as ws:
            cam = _hello(ws)["camera_id"]
            for seq in range(20):
                for w, h in ((16000, 16000), (64, 48)):  # the truth and a lie about it
                    ws.send(encode_frame_message(seq=seq, t=1.0 + seq, jpeg=_bomb(), width=w, height=h))
            ws.send(encode_frame_message(seq=99, t=99.0, jpeg=_jpeg(), width=64, height=48))
            assert json.loads(ws.recv(timeout=5))["seq"] == 99  # only the honest frame is acknowledged
            fr = hub.get(cam, 1.0)
            assert fr.seq == 99 and fr.decode().shape == (48, 64, 3)
        assert hub.stats()["bad_frames"] == 40
        assert _rss_mib() - base < 50  # one decoded bomb alone would be 16000*16000*3 B = 732 MiB
    finally:
        server.stop()


def test_wrong_tokens_are_throttled_per_client_with_rate_limited_logs(caplog):
    hub = PhoneHub(token="right")
    server = _server(hub)
    caplog.set_level(logging.WARNING, logger="freecap.phone")
    try:
        codes = []
        for _ in range(40):
            with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=guess") as ws:
                try:
                    ws.recv(timeout=5)
                except Exception:
                    pass
                codes.append(ws.close_code)
        assert codes[:5] == [REFUSED_CODE] * 5 and set(codes[5:]) == {THROTTLED_CODE}
        with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=right") as ws:  # blocked: even the right one
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=5)
            assert ws.close_code == THROTTLED_CODE
        lines = [r for r in caplog.records if "refused" in r.getMessage()]
        assert 1 <= len(lines) <= 2, [r.getMessage() for r in lines]  # 40 guesses, one or two log lines
        assert hub.cameras() == [] and hub.throttle.refused_blocked >= 35
    finally:
        server.stop()


def test_half_open_and_excess_connections_are_closed():
    hub = PhoneHub(token="tok")
    server = _server(hub, max_connections=20, header_timeout_s=1.0)
    try:
        socks = []
        for i in range(30):
            s = socket.create_connection(("127.0.0.1", server.port), timeout=5)
            if i % 2:
                s.sendall(b"GET /phone HTTP/1.1\r\nHost: x\r\n")  # a head that never ends
            socks.append(s)
        t0 = time.monotonic()
        closed = 0
        for s in socks:
            s.settimeout(5)
            try:
                closed += s.recv(100) == b""
            except (ConnectionResetError, TimeoutError):
                closed += 1
        assert closed == 30 and time.monotonic() - t0 < 4  # 10 beyond the cap at once, the rest after 1 s
        for s in socks:
            s.close()
        import httpx
        assert httpx.get(f"http://127.0.0.1:{server.port}/phone", timeout=5).status_code == 200  # still serving
    finally:
        server.stop()


def test_no_status_or_docs_without_the_token_and_hello_is_cut():
    import httpx

    hub = PhoneHub(token="tok", max_phones=1)
    server = _server(hub)
    url = f"http://127.0.0.1:{server.port}"
    try:
        assert httpx.get(url + "/phone/status").status_code == 401
        assert httpx.get(url + "/phone/status?token=nope").status_code == 401
        assert httpx.get(url + "/docs").status_code == 404 and httpx.get(url + "/openapi.json").status_code == 404
        with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=tok", max_size=None) as ws:
            ws.send(json.dumps({"type": "hello", "user_agent": "x" * (2 << 20)}))  # 2 MiB user agent
            with pytest.raises(ConnectionClosed):
                ws.recv(timeout=5)
            assert ws.close_code == 1002
        with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=tok") as ws:
            assert _hello(ws, user_agent="y" * 10_000, width="huge", fov_deg=1e308)["type"] == "welcome"
            st = httpx.get(url + "/phone/status", headers={"Authorization": "Bearer tok"}).json()
            info = st["phones"]["phone-1"]
            assert len(info["user_agent"]) == 256 and "fov_deg" not in info and info["width"] is None
            with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=tok") as ws2:  # max_phones=1
                ws2.send(json.dumps({"type": "hello", "client_id": "other"}))
                with pytest.raises(ConnectionClosed):
                    ws2.recv(timeout=5)
                assert ws2.close_code == FULL_CODE
        assert hub.stats()["full"] == 1
    finally:
        server.stop()


def test_the_phone_token_survives_a_restart(tmp_path):
    code = ("from services.bus.session import BusConfig; from services.stages.camera_ingest import phone_token; "
            "print(phone_token(BusConfig(site='venue')))")
    env = {**os.environ, "FREECAP_CONFIG_DIR": str(tmp_path / "cfg"), "PYTHONPATH": str(ROOT)}
    env.pop("FREECAP_PHONE_TOKEN", None)
    a, b = (subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
            .stdout.strip() for _ in range(2))
    assert a == b and len(a) >= 16  # two camera-live processes, one token
    mode = (tmp_path / "cfg" / "sites" / "venue" / "tokens.json").stat().st_mode & 0o777
    assert mode == 0o600
