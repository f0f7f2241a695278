"""``GET /viewer``: the live 3D viewer (static page in ``services/viewer/``) and its LiDAR feed.

Mounted by the gateway's app factory. The page (plain canvas code, no CDN, no network beyond
this gateway; see ``docs/viewer.md``) follows ``WebSocket /ws/poses`` and polls ``GET /cameras``
(the gateway's) and ``GET /viewer/points.bin`` (here). ``GET /viewer/config`` (here) tells the page
whether the gateway has an SMPL model: then it fetches ``GET /mesh/faces`` once and each person's
``GET /persons/{id}/mesh`` at most ``mesh_hz`` times a second (one request per person in flight,
latest wins) and draws shaded meshes instead of skeletons.

``/viewer/points.bin`` is the latest LiDAR sweep downsampled to at most ``max_points`` points
on a 10 cm voxel grid, as little-endian float32 ``x y z`` triples (metres, world = LiDAR frame;
header ``X-FreeCap-T``: the sweep's LiDAR time). The gateway does not subscribe to point clouds
itself; this router subscribes to ``freecap/<site>/lidar/*/points`` on the gateway's session at
the first request (so a gateway nobody views never receives point clouds). The callback only
keeps the newest payload (latest-wins); decoding and downsampling happen per request, cached
per sweep.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from pathlib import Path

import numpy as np
from fastapi import APIRouter, HTTPException, Request
from fastapi.responses import FileResponse, Response

from ..bus import keys, schema

log = logging.getLogger("freecap.gateway.viewer")

VIEWER_DIR = Path(__file__).resolve().parent / "static"
STATIC = {"viewer.js": "text/javascript; charset=utf-8", "viewer.css": "text/css; charset=utf-8"}
#: Points sent to the browser per sweep, at most.
MAX_POINTS = 6000
VOXEL_M = 0.10
#: Mesh fetches per person per second, at most (the page never queues them).
MESH_HZ = 5.0


def downsample_points(points: np.ndarray, *, max_points: int = MAX_POINTS, voxel_m: float = VOXEL_M) -> np.ndarray:
    """(N, >=3) points -> (M, 3) float32, M <= max_points: one point per ``voxel_m`` voxel, then a stride.

    Deterministic (the first point of each voxel in sweep order); non-finite points are dropped.
    """
    p = np.asarray(points, dtype=np.float32)[:, :3]
    p = p[np.all(np.isfinite(p), axis=1)]
    if len(p) == 0:
        return np.zeros((0, 3), np.float32)
    vox = np.floor(p / voxel_m).astype(np.int64)
    _, first = np.unique(vox, axis=0, return_index=True)
    p = p[np.sort(first)]
    if len(p) > max_points:
        p = p[:: int(np.ceil(len(p) / max_points))]
    return np.ascontiguousarray(p, dtype=np.float32)


#: LiDAR sensors whose newest sweep the viewer keeps (the most recently heard first; others forgotten).
MAX_SWEEP_SOURCES = 8
#: A sensor silent this long is forgotten by the viewer, s.
SWEEP_FORGET_S = 10.0


class LatestPoints:
    """Latest-wins holder of raw LiDAR sweep payloads (per sensor), decoded lazily and cached.

    Bounded: at most ``max_sources`` sensors (the least recently heard is forgotten) and none silent
    for :data:`SWEEP_FORGET_S`."""

    def __init__(self, max_points: int = MAX_POINTS, max_sources: int = MAX_SWEEP_SOURCES):
        self.max_points = max_points
        self.max_sources = max_sources
        self._heard: dict[str, float] = {}
        self._lock = threading.Lock()
        self._raw: dict[str, bytes] = {}
        self._cache: dict[str, tuple[int, float, bytes]] = {}  # sensor -> (id(raw), t, downsampled bytes)
        self.received = 0
        self.bad = 0
        self.subscriber = None

    def offer(self, source: str, payload: bytes) -> None:
        """Keep ``payload`` as the newest sweep of ``source`` (called from a Zenoh callback: cheap)."""
        with self._lock:
            self._raw.pop(source, None)
            self._raw[source] = payload  # most recently heard last
            self._heard[source] = time.monotonic()
            self.received += 1
            while len(self._raw) > self.max_sources:
                old = next(iter(self._raw))
                del self._raw[old]
                self._heard.pop(old, None)
                self._cache.pop(old, None)

    def put_sweep(self, sweep) -> None:
        """Offer an already-decoded :class:`~freecap_core.frames.LidarSweep` (tests, replays)."""
        self.offer(sweep.sensor_id, schema.encode(sweep))

    def latest(self) -> tuple[float | None, bytes]:
        """(LiDAR time of the newest sweep or None, float32 xyz bytes of every sensor's newest sweep)."""
        with self._lock:
            now = time.monotonic()
            for src in [s for s, t in self._heard.items() if now - t > SWEEP_FORGET_S]:
                self._raw.pop(src, None)
                self._heard.pop(src, None)
                self._cache.pop(src, None)
            raw = dict(self._raw)
            for src in [s for s in self._cache if s not in raw]:
                del self._cache[src]
        parts, t_max = [], None
        for src, payload in sorted(raw.items()):
            hit = self._cache.get(src)
            if hit is None or hit[0] != id(payload):
                try:
                    sweep = schema.decode(payload)
                    pts = downsample_points(sweep.points, max_points=self.max_points).tobytes()
                    hit = (id(payload), float(sweep.t), pts)
                except Exception as exc:  # a bad sweep is dropped and counted, never served
                    self.bad += 1
                    log.debug("viewer: bad LiDAR sweep from %s: %s", src, exc)
                    with self._lock:
                        if self._raw.get(src) is payload:
                            del self._raw[src]
                    continue
                self._cache[src] = hit
            parts.append(hit[2])
            t_max = hit[1] if t_max is None else max(t_max, hit[1])
        return t_max, b"".join(parts)


def _ensure_subscribed(app) -> LatestPoints:
    pts: LatestPoints | None = getattr(app.state, "viewer_points", None)
    if pts is None:
        pts = app.state.viewer_points = LatestPoints()
    state = getattr(app.state, "gateway", None)
    if pts.subscriber is None and state is not None and getattr(state, "session", None) is not None:
        def on_sweep(sample):
            with contextlib.suppress(Exception):
                pts.offer(str(sample.key_expr), sample.payload.to_bytes())
        with contextlib.suppress(Exception):
            pts.subscriber = state.session.declare_subscriber(keys.lidar_points(state.site), on_sweep)
    return pts


@contextlib.asynccontextmanager
async def _lifespan(app):
    try:
        yield
    finally:
        pts = getattr(app.state, "viewer_points", None)
        if pts is not None and pts.subscriber is not None:
            with contextlib.suppress(Exception):
                pts.subscriber.undeclare()
            pts.subscriber = None


router = APIRouter(tags=["viewer"], lifespan=_lifespan)


@router.get("/viewer", summary="The live 3D viewer (open in a browser)", response_class=FileResponse)
def viewer_page() -> FileResponse:
    return FileResponse(VIEWER_DIR / "index.html", media_type="text/html; charset=utf-8",
                        headers={"Cache-Control": "no-cache"})


@router.get("/viewer/points.bin", summary="Latest LiDAR sweep, downsampled: float32 x y z (metres, world)",
            response_class=Response, responses={200: {"content": {"application/octet-stream": {}}}})
def viewer_points(request: Request) -> Response:
    t, data = _ensure_subscribed(request.app).latest()
    headers = {"Cache-Control": "no-store", "X-FreeCap-Points": str(len(data) // 12)}
    if t is not None:
        headers["X-FreeCap-T"] = f"{t:.6f}"
    return Response(content=data, media_type="application/octet-stream", headers=headers)


@router.get("/viewer/config", summary="What the viewer can draw: mesh availability and rates")
def viewer_config(request: Request) -> dict:
    state = getattr(request.app.state, "gateway", None)
    mesh = state.mesh_info() if state is not None and hasattr(state, "mesh_info") else {"loaded": False}
    return {"mesh": bool(mesh.get("loaded")), "mesh_vertices": int(mesh.get("vertices", 0)),
            "mesh_faces": int(mesh.get("faces", 0)), "mesh_hz": MESH_HZ, "points_hz": 2.0, "cameras_hz": 1.0}


@router.get("/viewer/{name}", include_in_schema=False)
def viewer_static(name: str) -> FileResponse:
    if name not in STATIC:
        raise HTTPException(status_code=404, detail=f"no viewer file {name!r}")
    return FileResponse(VIEWER_DIR / name, media_type=STATIC[name], headers={"Cache-Control": "no-cache"})


__all__ = ["router", "downsample_points", "LatestPoints"]
