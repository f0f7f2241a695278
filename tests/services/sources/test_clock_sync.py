"""Phone clocks against the host's: the NTP-like exchange, min-RTT samples, drift, host-clock stamps."""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from services.sources.clock_sync import BURST, ClockSync
from services.sources.phone import PhoneHub, PhoneSource, encode_frame_message
from services.sources.phone_server import PhoneServer


def _exchange(sync, host_t, offset, drift, rng, base_delay=0.01, jitter=0.02):
    """One simulated exchange at host time ``host_t``; the phone clock reads host * (1 + drift) - offset."""
    phone = lambda h: h * (1 + drift) - offset  # noqa: E731
    up, down = base_delay + rng.exponential(jitter), base_delay + rng.exponential(jitter)  # asymmetric, jittered
    t0 = phone(host_t)
    t1 = host_t + up
    t2 = t1 + 0.0005
    t3 = phone(t2 + down)
    sync.add_sample(t0, t1, t2, t3)


@pytest.mark.parametrize("offset", [5.0, -3.0, 1234.5])
def test_offset_within_half_the_best_round_trip(offset):
    rng = np.random.default_rng(0)
    s = ClockSync()
    assert s.to_host(0.0) is None and not s.synced
    for k in range(BURST):
        _exchange(s, 1000.0 + 0.05 * k, offset, 0.0, rng)
    t_host, unc = s.to_host(1000.5 - offset)
    assert abs(t_host - 1000.5) <= unc + 1e-9 and unc < 0.02
    assert s.status()["synced"] and s.status()["bursts"] == 1


def test_the_fit_is_made_once_per_burst_not_per_frame(monkeypatch):
    rng = np.random.default_rng(2)
    s = ClockSync()
    for b in range(4):  # 4 bursts over 9 s: the drift line is fitted (>= 3 bursts spanning >= 5 s)
        for k in range(BURST):
            _exchange(s, 1000.0 + 3.0 * b + 0.05 * k, 2.0, 0.0, rng)
    fits = []
    real = np.linalg.lstsq
    monkeypatch.setattr(np.linalg, "lstsq", lambda *a, **kw: fits.append(1) or real(*a, **kw))
    stamps = [s.to_host(1010.0 + i / 30)[0] for i in range(300)]  # 10 s of frames at 30 fps
    assert len(fits) == 1 and np.ptp(np.diff(stamps)) < 1e-9  # one line for all of them
    _exchange(s, 1013.0, 2.0, 0.0, rng)  # a new burst begins: the next stamp refits, once
    s.to_host(1020.0), s.to_host(1020.1)
    assert len(fits) == 2


def test_drift_is_tracked_over_bursts():
    rng = np.random.default_rng(1)
    s = ClockSync()
    drift = 200e-6  # a poor phone crystal
    for b in range(12):  # a minute of bursts every 5 s on a good Wi-Fi link
        for k in range(BURST):
            _exchange(s, 1000.0 + 5.0 * b + 0.05 * k, 5.0, drift, rng, base_delay=0.002, jitter=0.005)
    est = s.estimate()
    assert abs(est["drift_ppm"] + 200) < 60  # host - phone offset shrinks as the phone runs fast
    host = 1060.0
    t_host, unc = s.to_host(host * (1 + drift) - 5.0)
    assert abs(t_host - host) < 0.005


def test_implausible_samples_are_refused():
    s = ClockSync()
    assert not s.add_sample(0.0, 1.0, 0.5, 2.0)   # host replied before it received
    assert not s.add_sample(0.0, 1.0, 1.0, 5.0)   # round trip of 5 s
    assert not s.add_sample(float("nan"), 1.0, 1.0, 1.0)
    assert s.samples == 0


def test_phone_with_a_wrong_clock_gets_host_clock_stamps_over_the_websocket():
    """A client whose clock is 5 s ahead runs the page's exchange; its frames come out on the host clock."""
    import cv2
    from websockets.sync.client import connect

    hub = PhoneHub(token="tok")
    server = PhoneServer(hub, host="127.0.0.1", port=0).start()
    skew = 5.0
    phone_now = lambda: time.time() + skew  # noqa: E731
    try:
        with connect(f"ws://127.0.0.1:{server.port}/phone/ws?token=tok", open_timeout=10) as ws:
            ws.send(json.dumps({"type": "hello", "client_id": "skewed"}))
            cam = json.loads(ws.recv(timeout=10))["camera_id"]
            for _ in range(BURST):
                ws.send(json.dumps({"type": "sync", "t0": phone_now()}))
                m = json.loads(ws.recv(timeout=10))
                assert m["type"] == "sync" and m["t1"] <= m["t2"]
                ws.send(json.dumps({"type": "sync_result", "t0": m["t0"], "t1": m["t1"], "t2": m["t2"], "t3": phone_now()}))
            deadline = time.time() + 5
            while hub.clock(cam).samples < BURST and time.time() < deadline:
                time.sleep(0.01)
            src = PhoneSource(hub, cam)
            jpg = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
            captured = time.time()
            ws.send(encode_frame_message(seq=0, t=captured + skew, jpeg=jpg, width=16, height=16))
            json.loads(ws.recv(timeout=10))
            t, _, t_sigma_s, _on_base = next(src.frames())
            assert abs(t - captured) < 0.02, t - captured
            st = src.status()["clock"]
            assert st["synced"] and st["source"] == "sync" and abs(st["offset_ms"] + 5000) < 20
            assert st["uncertainty_ms"] < 20
            assert t_sigma_s is not None and abs(t_sigma_s * 1e3 - st["uncertainty_ms"]) < 1.0  # on the frame too
    finally:
        server.stop()
