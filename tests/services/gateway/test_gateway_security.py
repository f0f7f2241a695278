"""The gateway's guard and limits: a real gateway process reached from another host (a network namespace)
needs the bearer token, refuses foreign Hosts and WebSocket Origins, has no /docs; a poisoned status map
leaves /status at 200; 20 concurrent exports neither drop results nor block /health."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit, netkit
import livekit as lk  # noqa: E402
import netkit  # noqa: E402

from freecap_core.frames import PersonResult, PoseResults  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.secrets import ensure_secret  # noqa: E402
from services.bus.session import BusConfig, free_port  # noqa: E402
from services.gateway.app import GatewayConfig, create_app  # noqa: E402

#: Runs on the foreign host against the gateway at FC_URL with the token FC_TOKEN; prints one JSON map.
PROBE = r"""
import asyncio, json, os
import httpx, websockets
url, token = os.environ["FC_URL"], os.environ["FC_TOKEN"]
auth = {"Authorization": f"Bearer {token}"}
out = {}
with httpx.Client(timeout=5) as c:
    out["no_token"] = c.get(url + "/health").status_code
    out["wrong_token"] = c.get(url + "/health", headers={"Authorization": "Bearer nope"}).status_code
    r = c.get(url + "/health", headers=auth)
    out["token"], out["headers"] = r.status_code, {k: r.headers.get(k) for k in (
        "x-content-type-options", "x-frame-options", "content-security-policy", "referrer-policy")}
    out["metrics_no_token"] = c.get(url + "/metrics").status_code
    out["export_no_token"] = c.get(url + "/export/1.json").status_code
    out["viewer_no_token"] = c.get(url + "/viewer").status_code
    r = c.get(url + "/viewer", params={"token": token})  # a browser opening the viewer's link
    out["query_token"], out["cookie"] = r.status_code, "freecap_token" in r.headers.get("set-cookie", "")
    out["cookie_then"] = c.get(url + "/status").status_code  # the page's own fetches carry the cookie
    c.cookies.clear()
    out["docs"] = c.get(url + "/docs", headers=auth).status_code
    out["evil_host"] = c.get(url + "/health", headers={**auth, "Host": "evil.example"}).status_code
ws = url.replace("http", "ws") + "/ws/poses"
async def attempt(**kw):
    try:
        async with websockets.connect(ws, open_timeout=5, **kw):
            return "open"
    except Exception as exc:
        return type(exc).__name__
host = url.split("//")[1]
out["ws_no_token"] = asyncio.run(attempt())
out["ws_evil_origin"] = asyncio.run(attempt(additional_headers=auth, origin="http://evil.example"))
out["ws_own_origin"] = asyncio.run(attempt(additional_headers=auth, origin=f"http://{host}"))
out["ws_no_origin"] = asyncio.run(attempt(additional_headers=auth))
print(json.dumps(out))
"""


def test_gateway_off_loopback_requires_the_token_and_checks_host_and_origin(tmp_path):
    with netkit.foreign_host() as host:
        if host.kind != "netns":
            pytest.skip("no network namespace here (needs root and `ip netns`): cannot bind off loopback")
        port = free_port()
        env = {**os.environ, "FREECAP_CONFIG_DIR": str(tmp_path / "cfg"), "PYTHONPATH": str(lk.ROOT)}
        log = open(tmp_path / "gw.log", "w")
        p = subprocess.Popen([sys.executable, "-m", "services.cli", "run", "gateway", "--hub", lk.hub_endpoint(),
                              "--host", host.ip, "--port", str(port)], cwd=lk.ROOT, env=env, stdout=log,
                             stderr=subprocess.STDOUT)
        try:
            url = f"http://{host.ip}:{port}"
            os.environ["FREECAP_CONFIG_DIR"] = str(tmp_path / "cfg")
            try:
                token = ensure_secret("default").tokens["gateway"]  # the one the gateway took
            finally:
                del os.environ["FREECAP_CONFIG_DIR"]

            def up():
                try:
                    return httpx.get(url + "/health", headers={"Authorization": f"Bearer {token}"}, timeout=1).status_code == 200
                except httpx.HTTPError:
                    return False
            lk.wait_for(up, 30, every=0.3, what="the gateway")
            r = host.python(PROBE, env={"FC_URL": url, "FC_TOKEN": token})
            assert r.returncode == 0, r.stderr[-2000:]
            out = json.loads(r.stdout.strip().splitlines()[-1])
        finally:
            p.terminate()
            p.wait(20)
    assert out["no_token"] == out["wrong_token"] == 401 and out["token"] == 200 and out["query_token"] == 200
    assert out["cookie"] and out["cookie_then"] == 200
    assert out["metrics_no_token"] == out["export_no_token"] == out["viewer_no_token"] == 401
    assert out["docs"] == 404  # no docs off loopback
    assert out["evil_host"] == 400
    h = out["headers"]
    assert h["x-content-type-options"] == "nosniff" and h["x-frame-options"] == "DENY"
    assert "default-src 'self'" in h["content-security-policy"] and h["referrer-policy"] == "no-referrer"
    assert out["ws_no_token"] != "open" and out["ws_evil_origin"] != "open"
    assert out["ws_own_origin"] == "open" and out["ws_no_origin"] == "open"


def test_gateway_refuses_to_start_off_loopback_without_a_token():
    with pytest.raises(ValueError, match="token"):
        create_app(GatewayConfig(host="0.0.0.0"))


def _results(rng, t, seq, ids):
    persons = tuple(PersonResult(int(i), rng.normal(size=(24, 3)), rng.normal(0, 0.3, size=(24, 3)),
                                 rng.normal(size=3), 1.7, np.ones(23), None, ("lidar0",), 0.01) for i in ids)
    return PoseResults(t, seq, persons)


def test_a_poisoned_status_map_leaves_status_at_200():
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(create_app(GatewayConfig(bus=BusConfig(hub=hub))), base_url="http://127.0.0.1") as client:
            time.sleep(0.3)
            poison = {"service": "evil", "counters": {"in": {b"k": b"\x00" * 10}}, "blob": b"\xff" * 100,
                      "deep": [[[[[[[[[[["x"]]]]]]]]]]], "long": "a" * 100_000, "inf": 1e400, "ext": msgpack.ExtType(5, b"x")}
            for _ in range(3):
                s.put(keys.status("default", "evil", "1-abc"), msgpack.packb(poison, use_bin_type=True))
                time.sleep(0.1)
            lk.wait_for(lambda: any(x["name"] == "evil" for x in client.get("/status").json()["services"]), 5,
                        what="the poisoned status stored")
            r = client.get("/status")
            assert r.status_code == 200
            evil = [x for x in r.json()["services"] if x["name"] == "evil"][0]
            assert evil["extra"]["blob"] == "<100 bytes>" and len(evil["extra"]["long"]) <= 2048
            assert client.get("/metrics").status_code == 200
    finally:
        s.close()


def test_concurrent_exports_neither_drop_results_nor_block_health(monkeypatch):
    import services.gateway.export as export_mod

    real = export_mod.export_person

    def slow_export(*a, **kw):  # as after a long capture: seconds of CPU, holding the GIL
        end = time.perf_counter() + 0.6
        while time.perf_counter() < end:
            sum(range(1000))
        return real(*a, **kw)
    monkeypatch.setattr(export_mod, "export_person", slow_export)
    rng = np.random.default_rng(2)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        app = create_app(GatewayConfig(bus=BusConfig(hub=hub)))
        with TestClient(app, base_url="http://127.0.0.1") as client:
            time.sleep(0.3)
            sent = 0
            for seq in range(50):
                s.put(keys.smpl_results("default"), schema.encode(_results(rng, 0.1 * seq, seq, [1, 2])))
                sent += 1
            lk.wait_for(lambda: client.get("/status").json()["results_received"] == sent, 10, what="results")
            codes: list = []
            health_ms: list = []
            stop = threading.Event()

            def publish():
                nonlocal sent
                seq = 1000
                while not stop.is_set():
                    s.put(keys.smpl_results("default"), schema.encode(_results(rng, 0.1 * seq, seq, [1, 2])))
                    sent += 1
                    seq += 1
                    time.sleep(0.01)  # 100 Hz: ten times the live rate

            def export(i):
                codes.append(client.get(f"/export/{1 + i % 2}.json").status_code)

            pub = threading.Thread(target=publish)
            pub.start()
            threads = [threading.Thread(target=export, args=(i,)) for i in range(20)]
            for t in threads:
                t.start()
            for _ in range(5):
                t0 = time.perf_counter()
                assert client.get("/health").status_code == 200
                health_ms.append((time.perf_counter() - t0) * 1e3)
                time.sleep(0.1)
            for t in threads:
                t.join(30)
            stop.set()
            pub.join(5)
            lk.wait_for(lambda: client.get("/status").json()["results_received"] == sent, 10,
                        what="every result received")
            st = client.get("/status").json()["gateway"]["counters"]
            assert not st.get("dropped"), st
            assert codes.count(200) >= 1 and set(codes) <= {200, 429}, codes
            assert max(health_ms) < 2000, health_ms  # was: 20 exports never finished in 120 s
            # asked again with no new result: served from the cache (built at most once more, for the last
            # result, then a hit: counted, not timed)
            cache = app.state.export_cache
            builds, hits = cache.builds, cache.hits
            a = client.get("/export/1.json")
            b = client.get("/export/1.json")
            assert a.status_code == b.status_code == 200 and a.content == b.content
            assert cache.builds - builds <= 1 and cache.hits - hits >= 1, (cache.builds - builds, cache.hits - hits)
    finally:
        s.close()
