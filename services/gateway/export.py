"""``GET /export/{person_id}.bvh|.npz|.json``: the session so far of one person, from the live gateway.

Mounted by the gateway's app factory (``services.gateway.app.routers``). The router's
lifespan runs inside the gateway's (FastAPI merges router lifespans), after
``app.state.gateway`` exists, and attaches a :class:`SessionHistory` to it
(``GatewayState.add_results_listener``): every :class:`~freecap_core.frames.PoseResults` the gateway accepts is appended to a bounded history
(``max_frames``, oldest dropped and counted), from which the exports are built with
:mod:`freecap_core.export` (same bytes as ``freecap export``; formats in ``docs/exports.md``).

An export is built at most once per history version (:class:`ExportCache`: asking again before a new
result arrives is free) and at most ``GatewayConfig.export_concurrency`` are built at once: more get
429 with ``Retry-After`` (building one holds the GIL for seconds after a long capture; unbounded, they
starved the gateway's worker and results were dropped).
"""

from __future__ import annotations

import collections
import contextlib
import logging
import threading
from collections.abc import Iterable
from typing import Annotated

from fastapi import APIRouter, HTTPException, Path, Query, Request
from fastapi.responses import Response

from freecap_core.export import collect_tracks, export_bytes
from freecap_core.frames import PoseResults

from .state import GatewayConfig

log = logging.getLogger("freecap.gateway.export")

#: Results kept per session by default: 20 minutes at 10 Hz. A PoseResults of 10 people holds
#: ~14 kB of float64 arrays (~20 kB with Python overhead), so the default is ~250 MB at most;
#: set FREECAP_EXPORT_MAX_FRAMES for longer captures (or record and use ``freecap export``).
DEFAULT_MAX_FRAMES = 12_000

MEDIA_TYPES = {"bvh": "text/plain; charset=us-ascii", "npz": "application/octet-stream",
               "json": "application/json"}
_FORMAT_OF_EXT = {"bvh": "bvh", "npz": "smpl", "json": "json"}


class SessionHistory:
    """A bounded, thread-safe history of the PoseResults of this session (oldest dropped, counted)."""

    def __init__(self, max_frames: int = DEFAULT_MAX_FRAMES):
        self._d: collections.deque[PoseResults] = collections.deque(maxlen=max_frames)
        self._lock = threading.Lock()
        self.dropped = 0
        #: results added so far (an export of the same version is the same bytes)
        self.version = 0

    def add(self, res: PoseResults, t_recv: float | None = None) -> None:
        if not isinstance(res, PoseResults):
            return
        with self._lock:
            if len(self._d) == self._d.maxlen:
                self.dropped += 1
            self._d.append(res)
            self.version += 1

    def snapshot(self) -> list[PoseResults]:
        with self._lock:
            return list(self._d)

    def versioned_snapshot(self) -> tuple[int, list[PoseResults]]:
        with self._lock:
            return self.version, list(self._d)


class ExportCache:
    """The last ``size`` exports built, by (person, format, units), each valid for one history version."""

    def __init__(self, size: int = 32):
        self.size = size
        self._d: collections.OrderedDict = collections.OrderedDict()
        self._lock = threading.Lock()
        self.hits = self.builds = 0

    def get(self, key, version: int) -> bytes | None:
        with self._lock:
            hit = self._d.get(key)
            if hit is None or hit[0] != version:
                return None
            self._d.move_to_end(key)
            self.hits += 1
            return hit[1]

    def put(self, key, version: int, data: bytes) -> None:
        with self._lock:
            self._d[key] = (version, data)
            self._d.move_to_end(key)
            self.builds += 1
            while len(self._d) > self.size:
                self._d.popitem(last=False)

    def __len__(self) -> int:
        with self._lock:
            return len(self._d)


def export_person(results: Iterable[PoseResults], person_id: int, fmt: str, *, units: str = "cm",
                  fps: float | None = None, skeleton: str = "smpl") -> bytes:
    """One person's motion over ``results`` as the bytes of a .bvh ("bvh"), .npz ("smpl") or .json file.

    Raises KeyError when the person is in none of the results.
    """
    tracks = collect_tracks(results, fps=fps)
    if person_id not in tracks:
        raise KeyError(person_id)
    return export_bytes(tracks[person_id], fmt, units=units, skeleton=skeleton)


def history_of(app) -> SessionHistory | None:
    return getattr(app.state, "export_history", None)


@contextlib.asynccontextmanager
async def _lifespan(app):
    import os

    state = getattr(app.state, "gateway", None)
    if state is not None and history_of(app) is None:
        hist = SessionHistory(int(os.environ.get("FREECAP_EXPORT_MAX_FRAMES", DEFAULT_MAX_FRAMES)))
        state.add_results_listener(hist.add)
        app.state.export_history = hist
        cfg: GatewayConfig = state.config
        app.state.export_cache = ExportCache()
        app.state.export_slots = threading.BoundedSemaphore(max(1, cfg.export_concurrency))
    try:
        yield
    finally:
        app.state.export_history = None


router = APIRouter(tags=["export"], lifespan=_lifespan)


@router.get(
    "/export/{person_id}.{ext}",
    summary="One person's motion this session: BVH (.bvh), AMASS-style SMPL (.npz) or JSON (.json)",
    responses={200: {"content": {"text/plain": {}, "application/octet-stream": {}, "application/json": {}}},
               404: {"description": "person not seen this session"}, 422: {"description": "unknown extension"},
               429: {"description": "too many exports being built: retry after Retry-After s"},
               503: {"description": "gateway not started"}},
    response_class=Response,
)
def export_route(
    request: Request,
    person_id: Annotated[int, Path(ge=0, description="LiDAR track id (GET /persons)")],
    ext: Annotated[str, Path(description="bvh, npz or json")],
    units: Annotated[str, Query(pattern="^(cm|m)$", description="BVH length unit")] = "cm",
    skeleton: Annotated[str, Query(pattern="^(smpl|humanoid)$",
                                   description="BVH joint names: smpl or humanoid (Mixamo/Unity)")] = "smpl",
) -> Response:
    if ext not in _FORMAT_OF_EXT:
        raise HTTPException(status_code=422, detail=f"unknown export extension {ext!r}: use .bvh, .npz or .json")
    hist = history_of(request.app)
    if hist is None:
        raise HTTPException(status_code=503, detail="gateway is starting: no session history yet")
    cache: ExportCache = request.app.state.export_cache
    key = (person_id, ext, units, skeleton)
    version, results = hist.versioned_snapshot()
    data = cache.get(key, version)
    if data is None:
        slots: threading.BoundedSemaphore = request.app.state.export_slots
        if not slots.acquire(blocking=False):
            raise HTTPException(status_code=429, detail="too many exports being built at once: retry shortly",
                                headers={"Retry-After": "1"})
        try:
            data = export_person(results, person_id, _FORMAT_OF_EXT[ext], units=units, skeleton=skeleton)
        except KeyError:
            raise HTTPException(status_code=404, detail=f"person {person_id} has no results this session "
                                                        "(GET /persons lists the ids)") from None
        finally:
            slots.release()
        cache.put(key, version, data)
    return Response(content=data, media_type=MEDIA_TYPES[ext],
                    headers={"Content-Disposition": f'attachment; filename="person_{person_id}.{ext}"'})


__all__ = ["router", "export_person", "SessionHistory", "ExportCache"]
