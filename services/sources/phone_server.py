"""The phone join page and its WebSocket, served next to the camera ingestor that drains the hub.

:class:`PhoneServer` runs uvicorn on a background thread of the ``camera-live`` process with
:func:`make_phone_app`: ``GET /phone`` (the self-contained join page, :data:`PAGE_HTML`),
``GET /phone/status`` (the hub's counters) and ``WebSocket /phone/ws`` (the protocol in
:mod:`services.sources.phone`). The :class:`~services.sources.phone.PhoneHub` is injected from
``app.state.phone_hub``.

getUserMedia needs a secure context: on a phone, serve the page over **HTTPS** (uvicorn
``--ssl-keyfile/--ssl-certfile``, a self-signed certificate is fine on a venue network);
plain http works only for ``localhost``.

Limits (a venue network is shared with strangers): at most ``max_connections`` open connections
(beyond: closed at once), a request head must arrive within ``header_timeout_s`` (half-open and
slow-header connections are closed), 16 KiB of request head, idle keep-alive 5 s, WebSocket
messages of at most :data:`~services.sources.phone.MAX_FRAME_BYTES`, pings every 10 s. No ``/docs``;
``/phone/status`` needs the token. Refusals are logged at most once per 5 s per kind.
"""

from __future__ import annotations

import asyncio
import json
import logging
import socket
import threading
import time

from fastapi import APIRouter, HTTPException, Request, WebSocket, WebSocketDisconnect
from fastapi.responses import HTMLResponse

from ..bus.service import RateLimitedLog
from .clock_sync import BURST, sync_reply, sync_result
from .phone import (
    FULL_CODE,
    MAX_FRAME_BYTES,
    REFUSED_CODE,
    THROTTLED_CODE,
    PhoneHub,
    clean_hello,
    lan_base_url,
    parse_frame_message,
)

log = logging.getLogger("freecap.phone")
rlog = RateLimitedLog(log)
#: Largest ``hello`` message, bytes.
MAX_HELLO_BYTES = 16 * 1024

router = APIRouter(tags=["phone"])


def _hub(app) -> PhoneHub:
    return app.state.phone_hub


@router.get("/phone", response_class=HTMLResponse, summary="the phone join page")
async def phone_page(request: Request) -> HTMLResponse:
    """The self-contained join page (no CDN). The token stays in the URL; the page holds no secret."""
    return HTMLResponse(PAGE_HTML, headers={"Cache-Control": "no-store"})


@router.get("/phone/status", summary="connected phones, refused connections, drops (needs the token)")
async def phone_status(request: Request, token: str = "") -> dict:
    hub = _hub(request.app)
    auth = request.headers.get("authorization", "")
    given = auth[7:].strip() if auth[:7].lower() == "bearer " else token
    client = request.client.host if request.client else "?"
    if hub.throttle.blocked(client) or not hub.check_token(given):
        if given and hub.throttle.failure(client):
            rlog.warning("blocked", "phone page: %s blocked for %.0f s after repeated wrong tokens", client,
                         hub.throttle.block_s)
        raise HTTPException(status_code=401, detail="the join token is required")
    return hub.stats()


@router.websocket("/phone/ws")
async def phone_ws(websocket: WebSocket, token: str = ""):
    hub = _hub(websocket.app)
    client = websocket.client.host if websocket.client else "?"
    if hub.throttle.blocked(client):  # after repeated wrong tokens: refused before anything is read
        hub.count_refused()
        await websocket.accept()
        await websocket.close(code=THROTTLED_CODE, reason="too many wrong tokens: wait a minute")
        return
    await websocket.accept()
    if not hub.check_token(token):
        hub.count_refused()
        blocked = hub.throttle.failure(client)
        rlog.warning("refused", "phone connection from %s refused: invalid join token%s", client,
                     f" (blocked for {hub.throttle.block_s:.0f} s)" if blocked else "")
        await websocket.close(code=REFUSED_CODE, reason="invalid join token")
        return
    try:
        text = await asyncio.wait_for(websocket.receive_text(), timeout=15.0)
        if len(text) > MAX_HELLO_BYTES:
            raise ValueError("hello too long")
        hello = json.loads(text)
        if not isinstance(hello, dict) or hello.get("type") != "hello":
            raise ValueError("first message must be a hello")
    except (TimeoutError, ValueError, KeyError, WebSocketDisconnect, RuntimeError):
        hub.count_bad_frame()
        with _suppress():
            await websocket.close(code=1002, reason="expected a hello message")
        return
    cid = hello.get("client_id")
    cam = hub.join(client_id=cid[:64] if isinstance(cid, str) and cid else None, info=clean_hello(hello))
    if cam is None:
        rlog.warning("full", "phone from %s refused: %d phones connected already (--max-phones)", client,
                     hub.max_phones)
        await websocket.close(code=FULL_CODE, reason="too many phones connected")
        return
    try:
        await websocket.send_json({"type": "welcome", "camera_id": cam})
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                break
            data = msg.get("bytes")
            if data is None:  # text after hello: the clock exchange (clock_sync), anything else is a keep-alive
                await _clock_message(websocket, hub, cam, msg.get("text"))
                continue
            try:
                frame = parse_frame_message(cam, data)
            except ValueError as exc:
                hub.count_bad_frame()
                log.debug("phone %s: bad frame: %s", cam, exc)
                continue
            hub.put(frame)
            await websocket.send_json({"type": "ack", "seq": frame.seq, "people": hub.people(cam),
                                       "dropped": hub.dropped(cam)})
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        hub.leave(cam)


async def _clock_message(websocket: WebSocket, hub: PhoneHub, cam: str, text: str | None) -> None:
    """Answer a ``sync`` at once (host receive and send times) or record a ``sync_result`` sample."""
    t1 = time.time()
    try:
        m = json.loads(text or "")
    except ValueError:
        hub.count_bad_clock()
        return
    kind = m.get("type") if isinstance(m, dict) else None
    if kind not in ("sync", "sync_result"):
        return  # a keep-alive or a message of a newer page: ignored
    reply = sync_reply(m, t1, time.time())
    if reply is not None:
        reply["t2"] = time.time()
        await websocket.send_json(reply)
        return
    sample = sync_result(m)
    if sample is None or not hub.clock(cam).add_sample(*sample):
        hub.count_bad_clock()  # a sync without a finite t0, a result without 4 finite times, an implausible sample


class _suppress:
    def __enter__(self):
        return self

    def __exit__(self, *exc):
        return True


def make_phone_app(hub: PhoneHub):
    """A minimal FastAPI app serving only the phone router with ``hub`` (standalone ingestor, tests)."""
    from fastapi import FastAPI

    app = FastAPI(title="FreeCap phone cameras", docs_url=None, redoc_url=None, openapi_url=None)
    app.state.phone_hub = hub
    app.include_router(router)
    return app


def guarded_h11(max_connections: int, header_timeout_s: float):
    """uvicorn's h11 protocol with a cap on open connections (closed at once beyond it) and a deadline
    for the first request head (uvicorn has none: half-open and slow-header connections stayed)."""
    from uvicorn.protocols.http.h11_impl import H11Protocol

    class GuardedH11Protocol(H11Protocol):
        def connection_made(self, transport):
            self._deadline = None
            if len(self.server_state.connections) >= max_connections:
                rlog.warning("connections", "phone page: %d connections open: refusing more", max_connections)
                transport.close()
                return
            super().connection_made(transport)
            self._deadline = self.loop.call_later(header_timeout_s, self._head_timeout)

        def _head_timeout(self):
            if self.cycle is None and self.transport.get_protocol() is self and not self.transport.is_closing():
                rlog.warning("slow", "phone page: closed connection(s) without a request head after %.0f s",
                             header_timeout_s)
                self.transport.close()

        def data_received(self, data):
            super().data_received(data)
            if self.cycle is not None and self._deadline is not None:
                self._deadline.cancel()
                self._deadline = None

        def connection_lost(self, exc):
            if getattr(self, "_deadline", None) is not None:
                self._deadline.cancel()
            if getattr(self, "transport", None) is None:
                return  # refused in connection_made
            super().connection_lost(exc)

    return GuardedH11Protocol


class PhoneServer:
    """Serves the phone page and WebSocket for ``hub`` with uvicorn on a background thread.

    ``PhoneServer(hub, host="0.0.0.0", port=8443, ssl_certfile=..., ssl_keyfile=...).start()``;
    ``port=0`` picks a free port (``.port`` after start). Phones need HTTPS (see the module
    docstring); without certificates the page works from ``localhost`` only. ``base_url`` is the
    LAN address to print (:meth:`PhoneHub.announce`).
    """

    def __init__(self, hub: PhoneHub, *, host: str = "0.0.0.0", port: int = 8443,
                 ssl_certfile: str | None = None, ssl_keyfile: str | None = None, max_connections: int = 256,
                 header_timeout_s: float = 10.0):
        self.hub, self.host, self.port = hub, host, port
        self.max_connections, self.header_timeout_s = max_connections, header_timeout_s
        self._ssl = (ssl_certfile, ssl_keyfile)
        self._server = None
        self._thread: threading.Thread | None = None

    @property
    def scheme(self) -> str:
        return "https" if self._ssl[0] else "http"

    @property
    def base_url(self) -> str:
        if self.host in ("127.0.0.1", "localhost"):
            return f"{self.scheme}://127.0.0.1:{self.port}"
        return lan_base_url(self.port, self.scheme)

    def start(self, timeout_s: float = 10.0) -> PhoneServer:
        import uvicorn

        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind((self.host, self.port))
        self.port = sock.getsockname()[1]
        cfg = uvicorn.Config(make_phone_app(self.hub), log_level="warning", lifespan="off", ws="auto",
                             ssl_certfile=self._ssl[0], ssl_keyfile=self._ssl[1],
                             http=guarded_h11(self.max_connections, self.header_timeout_s),
                             timeout_keep_alive=5, h11_max_incomplete_event_size=16 * 1024,
                             ws_max_size=MAX_FRAME_BYTES + 4096, ws_ping_interval=10.0, ws_ping_timeout=10.0,
                             limit_concurrency=self.max_connections + 16)
        self._server = uvicorn.Server(cfg)
        self._thread = threading.Thread(target=self._server.run, kwargs={"sockets": [sock]},
                                        name="phone-server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout_s
        while not self._server.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self._server.started:
            raise RuntimeError(f"phone server on {self.host}:{self.port} did not start (see the log)")
        return self

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._server is not None:
            self._server.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout_s)


PAGE_HTML = r"""<!doctype html>
<html lang="en"><head><meta charset="utf-8">
<meta name="viewport" content="width=device-width, initial-scale=1">
<title>FreeCap camera</title>
<style>
 body{font-family:system-ui,sans-serif;margin:0;background:#111;color:#eee;text-align:center}
 #status{font-size:1.4em;padding:.6em}
 .connected{background:#185c2a}.refused,.error{background:#7a1d1d}.connecting,.disconnected{background:#5c4d18}
 video{max-width:100%;max-height:70vh}
 #info{font-size:.9em;color:#aaa;padding:.3em}
</style></head>
<body>
<div id="status" class="connecting">starting camera&hellip;</div>
<div id="people"></div>
<video id="preview" autoplay muted playsinline></video>
<div id="info"></div>
<div id="tls" style="font-size:.8em;color:#888;padding:.5em">The capture machine serves this page with its own
self-signed certificate: the browser's one-time "not private" warning before it was expected.</div>
<canvas id="canvas" style="display:none"></canvas>
<script>
"use strict";
const params = new URLSearchParams(location.search);
const token = params.get("token") || "";
const maxFps = Math.max(1, Math.min(30, Number(params.get("fps")) || 10));
const maxWidth = Math.max(160, Number(params.get("width")) || 640);
const fovDeg = Number(params.get("fov_deg")) || null;
const state = {status: "starting", detail: "", cameraId: null, people: null, sent: 0, acked: 0, width: 0, height: 0, syncs: 0};
const SYNC_BURST = __SYNC_BURST__, SYNC_EVERY_MS = 3000;
function nowS() { return (performance.timeOrigin + performance.now()) / 1000; }
// capture time of the frame on screen: requestVideoFrameCallback's captureTime (or presentation time)
let lastCaptureS = null;
function watchFrames(video) {
  if (!video.requestVideoFrameCallback) return;
  const cb = (now, meta) => { const c = meta.captureTime || meta.presentationTime || now;
    lastCaptureS = (performance.timeOrigin + c) / 1000; video.requestVideoFrameCallback(cb); };
  video.requestVideoFrameCallback(cb);
}
window.freecap = state;
let clientId = sessionStorage.getItem("freecap-client");
if (!clientId) { clientId = Math.random().toString(36).slice(2) + Date.now().toString(36); sessionStorage.setItem("freecap-client", clientId); }
function setStatus(s, detail) {
  state.status = s; state.detail = detail || "";
  const el = document.getElementById("status");
  el.className = s;
  el.textContent = s === "connected" ? ("connected as " + state.cameraId) : (s + (detail ? ": " + detail : ""));
}
function showPeople() {
  const p = state.people;
  document.getElementById("people").textContent = p === null ? "" : (p + (p === 1 ? " person" : " people") + " seen");
  document.getElementById("info").textContent = state.width + "x" + state.height + " @ <=" + maxFps + " fps, frames sent " + state.sent;
}
async function start() {
  if (!navigator.mediaDevices || !navigator.mediaDevices.getUserMedia) {
    setStatus("error", "camera access needs HTTPS (open the https:// address)"); return;
  }
  let stream;
  try {
    stream = await navigator.mediaDevices.getUserMedia({audio: false,
      video: {facingMode: {ideal: "environment"}, width: {ideal: 1280}, height: {ideal: 720}}});
  } catch (e) { setStatus("error", "camera access denied (" + e.name + ")"); return; }
  const video = document.getElementById("preview");
  video.srcObject = stream;
  await video.play().catch(() => {});
  while (!video.videoWidth) await new Promise(r => setTimeout(r, 50));
  watchFrames(video);
  connect(video);
}
let retryMs = 500;
function connect(video) {
  setStatus("connecting");
  const wsUrl = (location.protocol === "https:" ? "wss://" : "ws://") + location.host +
      location.pathname.replace(/\/$/, "") + "/ws?token=" + encodeURIComponent(token);
  const ws = new WebSocket(wsUrl);
  ws.binaryType = "arraybuffer";
  const canvas = document.getElementById("canvas");
  const ctx = canvas.getContext("2d");
  let inflight = 0, seq = 0, timer = null, busy = false, syncTimer = null, syncLeft = 0;
  // clock exchange (services/sources/clock_sync.py): a burst of sequential round trips now and every few s
  function syncBurst() { if (ws.readyState !== WebSocket.OPEN) return; syncLeft = SYNC_BURST - 1; ws.send(JSON.stringify({type: "sync", t0: nowS()})); }
  ws.onopen = () => ws.send(JSON.stringify({type: "hello", client_id: clientId, width: video.videoWidth,
      height: video.videoHeight, fov_deg: fovDeg, user_agent: navigator.userAgent}));
  ws.onmessage = (ev) => {
    let m; try { m = JSON.parse(ev.data); } catch (e) { return; }
    if (m.type === "welcome") { retryMs = 500; state.cameraId = m.camera_id; setStatus("connected"); timer = setInterval(tick, 1000 / maxFps);
      syncBurst(); syncTimer = setInterval(syncBurst, SYNC_EVERY_MS); }
    else if (m.type === "sync") { const t3 = nowS(); ws.send(JSON.stringify({type: "sync_result", t0: m.t0, t1: m.t1, t2: m.t2, t3: t3}));
      state.syncs++; if (syncLeft > 0) { syncLeft--; ws.send(JSON.stringify({type: "sync", t0: nowS()})); } }
    else if (m.type === "ack") { inflight = Math.max(0, inflight - 1); state.acked++; if (m.people !== null && m.people !== undefined) state.people = m.people; showPeople(); }
  };
  ws.onclose = (ev) => {
    if (timer) clearInterval(timer);
    if (syncTimer) clearInterval(syncTimer);
    // retry by itself: the server may be restarting (the token lasts the whole capture); back off
    if (ev.code === 4403 || ev.code === 4429) {
      setStatus("refused", (ev.reason || "invalid join token") + ", retrying in 30 s");
      setTimeout(() => connect(video), 30000); return;
    }
    retryMs = Math.min(10000, retryMs * 2);
    setStatus("disconnected", (ev.reason || "connection lost") + ", retrying in " + Math.round(retryMs / 1000) + " s");
    setTimeout(() => connect(video), retryMs);
  };
  function tick() {
    if (busy || inflight >= 2 || ws.readyState !== WebSocket.OPEN || !video.videoWidth) return;
    busy = true;
    const w = Math.min(maxWidth, video.videoWidth), h = Math.round(video.videoHeight * w / video.videoWidth);
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
    ctx.drawImage(video, 0, 0, w, h);
    const t = lastCaptureS || nowS();
    const focal = fovDeg ? (w / 2) / Math.tan(fovDeg * Math.PI / 360) : null;
    canvas.toBlob(async (blob) => {
      try {
        if (!blob || ws.readyState !== WebSocket.OPEN) return;
        const jpg = new Uint8Array(await blob.arrayBuffer());
        const hdr = new TextEncoder().encode(JSON.stringify({seq: seq, t: t, width: w, height: h, focal_px: focal}));
        const buf = new Uint8Array(4 + hdr.length + jpg.length);
        new DataView(buf.buffer).setUint32(0, hdr.length, true);
        buf.set(hdr, 4); buf.set(jpg, 4 + hdr.length);
        ws.send(buf); seq++; inflight++; state.sent++; state.width = w; state.height = h;
      } finally { busy = false; }
    }, "image/jpeg", 0.75);
  }
}
start();
</script>
</body></html>
""".replace("__SYNC_BURST__", str(BURST))

__all__ = ["PhoneServer", "make_phone_app", "router", "PAGE_HTML"]
