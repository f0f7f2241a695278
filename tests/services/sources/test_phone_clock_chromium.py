"""Real Chromium pages whose clocks are 5 s ahead and 3 s behind join and are stamped on the host clock.

The page's clock (``performance.timeOrigin``) is moved by an init script over the DevTools protocol
before the page loads; the server's clock exchange (services/sources/clock_sync.py) must put the
pages' frames back on the host clock within 2 s of joining. Needs Debian's Chromium
(``apt-get install -y chromium``); skipped with that reason otherwise. The Chromium helpers (fake
camera, DevTools client) are those of test_phone.py.
"""

from __future__ import annotations

import importlib.util
import re
import subprocess
import tempfile
import threading
import time
from pathlib import Path

import pytest

from services.sources.phone import PhoneHub, PhoneSource
from services.sources.phone_server import PhoneServer

_spec = importlib.util.spec_from_file_location("phone_test_helpers", Path(__file__).with_name("test_phone.py"))
_h = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(_h)

SKEWS_S = {"ahead": 5.0, "behind": -3.0}


@pytest.mark.skipif(_h.CHROMIUM is None, reason="chromium not installed (apt-get install -y chromium); "
                    "the clock-offset test needs a real browser")
def test_pages_with_wrong_clocks_are_on_the_host_clock_within_2_s(tmp_path):
    hub = PhoneHub(queue_size=2)
    server = PhoneServer(hub, host="127.0.0.1", port=0).start()
    y4m = tmp_path / "fake.y4m"
    _h._write_y4m(y4m)
    got: dict[str, list] = {}
    joined: dict[str, float] = {}
    stop = threading.Event()

    def consume():
        sources = {}
        while not stop.is_set():
            for cid in hub.cameras():
                if cid not in sources:
                    joined[cid] = time.time()
                    sources[cid] = PhoneSource(hub, cid, poll_s=0.02)
                src = sources[cid]
                fr = hub.get(cid, timeout=0.02)
                if fr is not None:
                    got.setdefault(cid, []).append((time.time() - joined[cid], fr.t, src.host_time(fr), fr.received_t,
                                                    src.clock_source, src.uncertainty_s))
            time.sleep(0.005)

    threading.Thread(target=consume, daemon=True).start()
    profile = tempfile.mkdtemp(prefix="freecap-chromium-")
    proc = subprocess.Popen([_h.CHROMIUM, "--headless", "--no-sandbox", "--disable-gpu", "--no-first-run",
                             "--disable-background-networking", "--disable-component-update", "--disable-sync",
                             "--disable-dev-shm-usage", f"--user-data-dir={profile}", "--remote-debugging-port=0",
                             "--use-fake-device-for-media-stream", "--use-fake-ui-for-media-stream",
                             f"--use-file-for-fake-video-capture={y4m}", "about:blank"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        ws_url, deadline = None, time.monotonic() + 60
        while ws_url is None and time.monotonic() < deadline:
            line = proc.stderr.readline()
            if not line and proc.poll() is not None:
                break
            m = re.search(r"DevTools listening on (ws://\S+)", line)
            ws_url = m.group(1) if m else None
        assert ws_url, f"chromium did not start (exit {proc.poll()})"
        threading.Thread(target=proc.stderr.read, daemon=True).start()
        cdp = _h._Cdp(ws_url)
        cams = {}
        for name, skew in SKEWS_S.items():
            before = set(hub.cameras())
            _, sid = cdp.open_page("about:blank")
            cdp.call("Page.enable", session=sid)
            cdp.call("Page.addScriptToEvaluateOnNewDocument", {"source": (
                "Object.defineProperty(performance, 'timeOrigin', "
                f"{{value: performance.timeOrigin + {skew * 1000.0}, configurable: true}});")}, session=sid)
            cdp.call("Page.navigate", {"url": f"http://127.0.0.1:{server.port}/phone?fps=10&token={hub.token}"},
                     session=sid)
            cams[name] = _h._wait(lambda b=before: (set(hub.cameras()) - b) or None, 60, f"the {name} page to join").pop()
        for name, skew in SKEWS_S.items():
            cid = cams[name]
            _h._wait(lambda c=cid: [r for r in got.get(c, []) if r[0] > 2.0], 30, f"{name}: frames after 2 s")
            rows = [r for r in got[cid] if r[0] <= 2.0]
            assert rows, f"{name}: no frame in the first 2 s"
            synced = [r for r in rows if r[4] == "sync"]
            assert synced, f"{name}: not synced within 2 s of joining"
            for _since, t_phone, t_host, t_recv, _, unc in synced:
                # the browser runs on this machine, so its true capture instant on the host clock is t_phone - skew
                assert abs(t_host - (t_phone - skew)) < 0.05, (name, t_host - (t_phone - skew))
                assert t_host <= t_recv + 0.05                   # and it precedes the frame's arrival
                assert unc is not None and unc < 0.05
            st = hub.clock(cid).status()
            assert abs(st["offset_ms"] / 1000 + skew) < 0.05, st
    finally:
        stop.set()
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
        server.stop()
