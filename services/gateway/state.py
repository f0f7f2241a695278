"""The gateway's live state: one Zenoh session, a worker thread, the latest results and status.

Zenoh callbacks only copy bytes into a bounded :class:`services.bus.inbox.Inbox`; one worker thread
decodes them (bad frames are counted per source and dropped) and updates this object under a
lock. WebSocket clients get a latest-wins slot each (:class:`PoseFeed`), filled from the worker
through ``loop.call_soon_threadsafe`` — a slow client skips results, it never grows a queue.

Latency: a result's LiDAR time ``t`` maps to wall time ``epoch_wall + t - t0`` with the time
base the LiDAR ingestor declares in its status (field ``lidar_time_base``); without one (a real LiDAR
whose timestamps are wall clock) ``epoch_wall = t0 = 0``. ``latency = arrival wall time - that``.
"""

from __future__ import annotations

import asyncio
import collections
import contextlib
import logging
import os
import socket
import threading
import time
from dataclasses import dataclass

import numpy as np

from ..bus import keys, schema
from ..bus.inbox import Counters, Inbox
from ..bus.outbox import STATUS_FIELD as OUTBOX_STATUS
from ..bus.outbox import OutboxTracker, parse_mark
from ..bus.service import LatencyWindow, RateLimitedLog, decode_status, lidar_time_base, source_of_key
from ..bus.session import BusConfig, declare_alive, new_instance_id, open_session, parse_alive

log = logging.getLogger("freecap.gateway")

#: A status older than this (s) marks its service as not alive.
STATUS_STALE_S = 3.0
#: Status maps and camera entries without a token are forgotten this long after their last update, s.
FORGET_AFTER_S = 60.0
#: People remembered after they were last seen (for /persons/{id}/pose), at most.
MAX_REMEMBERED = 1024
#: Results a restarted gateway restores from ``results_dir`` (the newest; 20 min at 10 Hz), also kept
#: for late listeners (export history).
RESTORED_MAX_FRAMES = 12000
#: How long a fetch of missed results from a producer's outbox may take (s; Zenoh's query timeout). Whether a
#: result is given up is decided by counting its producer's heartbeats (``services.bus.outbox``), not by this.
FETCH_TIMEOUT_S = 5.0
#: The file beside the results recording (in ``results_dir``) keeping the outbox marks a restarted gateway
#: resumes from (``services.bus.outbox.OutboxTracker.marks``): ``{producer: n}``, every number up to ``n``
#: received or given up.
OUTBOX_MARKS_FILE = "outbox-marks.json"


@dataclass(frozen=True)
class GatewayConfig:
    """bus: how to join the bus. host/port: where uvicorn listens. ws_max_clients: WebSocket cap.
    smpl_model_path: the user's licensed SMPL file (.npz/.pkl) for ``GET /persons/{id}/mesh``, or None.
    results_dir: a recording directory where every accepted result is appended (stream
    ``results.smpl``) and from which a restarted gateway restores its results, or None (memory only).
    token: the bearer token every route requires (None: none, only allowed on loopback);
    trusted_hosts / allowed_origins: more ``Host`` names and WebSocket ``Origin`` s accepted
    (:mod:`services.gateway.security`); docs: serve ``/docs`` (None: only when bound to loopback).
    export_concurrency: exports built at once (more get 429)."""

    bus: BusConfig = BusConfig()
    host: str = "127.0.0.1"
    port: int = 8000
    ws_max_clients: int = 64
    smpl_model_path: str | None = None
    results_dir: str | None = None
    token: str | None = None
    trusted_hosts: tuple[str, ...] = ()
    allowed_origins: tuple[str, ...] = ()
    docs: bool | None = None
    export_concurrency: int = 1


def person_to_json(p, t: float) -> dict:
    """A :class:`PersonResult` as plain JSON (lists of floats, metres/radians, LiDAR-clock time).

    ``confidence``: the fused joints' confidence (24,) in [0, 1] (0: no sensor saw the joint), or
    None when the result does not carry it (``pose_results`` 1.0).
    """
    return {
        "id": int(p.person_id), "t": float(t), "theta": p.theta.tolist(), "trans": p.trans.tolist(),
        "joints": p.joints.tolist(), "height_m": float(p.height_m), "bone_scale": p.bone_scale.tolist(),
        "betas": None if p.betas is None else p.betas.tolist(), "sensors": list(p.sensors),
        "fit_err_m": float(p.fit_err_m) if np.isfinite(p.fit_err_m) else None,
        "confidence": None if p.confidence is None else p.confidence.tolist(),
    }


#: Limits of a stored status map (it is advisory: anything beyond is cut, never an error).
STATUS_MAX_DEPTH, STATUS_MAX_ITEMS, STATUS_MAX_STR = 8, 256, 2048


def sanitize_status(st, depth: int = 0):
    """A status map made JSON-safe and bounded before it is stored: ``bytes`` become ``"<N bytes>"``,
    strings are cut at :data:`STATUS_MAX_STR`, maps/lists at :data:`STATUS_MAX_ITEMS` items and nesting at
    :data:`STATUS_MAX_DEPTH`, keys become strings, non-finite floats None. None stays None."""
    if st is None:
        return None
    if isinstance(st, dict):
        if depth >= STATUS_MAX_DEPTH:
            return None
        return {str(k)[:STATUS_MAX_STR] if not isinstance(k, bytes) else f"<{len(k)} bytes>":
                sanitize_status(v, depth + 1) for k, v in list(st.items())[:STATUS_MAX_ITEMS]}
    if isinstance(st, (list, tuple)):
        return None if depth >= STATUS_MAX_DEPTH else [sanitize_status(v, depth + 1) for v in st[:STATUS_MAX_ITEMS]]
    if isinstance(st, (bytes, bytearray, memoryview)):
        return f"<{len(st)} bytes>"
    if isinstance(st, str):
        return st[:STATUS_MAX_STR]
    if isinstance(st, bool) or st is None:
        return st
    if isinstance(st, int):
        return st if -(1 << 63) <= st < (1 << 64) else None
    if isinstance(st, float):
        return st if np.isfinite(st) else None
    return str(st)[:STATUS_MAX_STR]  # msgpack ext types and the like


class RateMeter:
    """Frames per second of each source over the last few seconds."""

    def __init__(self, window_s: float = 3.0):
        self.window_s = window_s
        self._t: dict[str, collections.deque] = collections.defaultdict(collections.deque)
        self._lock = threading.Lock()

    def tick(self, source: str, now: float) -> None:
        with self._lock:
            d = self._t[source]
            d.append(now)
            while d and d[0] < now - self.window_s:
                d.popleft()

    def rates(self, now: float) -> dict[str, float]:
        with self._lock:
            out = {}
            for s, d in list(self._t.items()):
                while d and d[0] < now - self.window_s:
                    d.popleft()
                if d:
                    out[s] = len(d) / self.window_s
                else:  # silent for the whole window: no entry left behind
                    del self._t[s]
            return out

    def forget(self, source: str) -> None:
        with self._lock:
            self._t.pop(source, None)


class PoseFeed:
    """One WebSocket client's latest-wins slot."""

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self.event = asyncio.Event()
        self.latest: dict | None = None
        self.skipped = 0

    def offer(self, msg: dict) -> None:  # called in the event loop thread
        if self.latest is not None:
            self.skipped += 1
        self.latest = msg
        self.event.set()

    async def next(self) -> dict:
        await self.event.wait()
        self.event.clear()
        msg, self.latest = self.latest, None
        return msg


class GatewayState:
    """Everything the routers read. ``start()`` opens the session; ``close()`` closes it."""

    name = "gateway"

    def __init__(self, config: GatewayConfig, *, smpl_model=None):
        self.config = config
        #: the loaded :class:`freecap_core.smpl_model.SmplModel` (meshes) or None
        self.smpl_model = smpl_model
        self.mesh_cache: dict[int, tuple[float, bytes]] = {}  # person id -> (t, float32 vertex bytes)
        self.site = config.bus.site
        self.instance = new_instance_id()
        self.counters = Counters()
        self.inbox = Inbox(self.counters, source_of_key)
        self.inbox.add_lane("results", policy="fifo", maxlen=256, priority=0)
        self.inbox.add_lane("estimate", policy="latest", maxlen=256, priority=1)
        self.inbox.add_lane("status", policy="latest", maxlen=256, priority=2)
        self.rlog = RateLimitedLog(log)
        self.lock = threading.Lock()
        self.latest = None  # PoseResults
        self.latest_wall: float | None = None
        self.results_received = 0
        #: the numbered results of every producer (``services.bus.outbox``): gaps fetched, losses counted
        self.outbox = OutboxTracker()
        self.persons: dict[int, dict] = collections.OrderedDict()
        self.cameras: dict[str, dict] = {}
        self.status_by_key: dict[str, dict] = {}
        self.alive: dict[tuple[str, str], set[str]] = collections.defaultdict(set)
        #: cameras whose last token ended (estimates still in flight for them are ignored)
        self._left: collections.OrderedDict[str, float] = collections.OrderedDict()
        self.latency = LatencyWindow(2000)
        self.rates = RateMeter()
        self.feeds: set[PoseFeed] = set()
        self._listeners: list = []
        self.started_wall = time.time()
        self.session = None
        self._subs: list = []
        self._token = None
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._writer = None  # RecordingWriter of accepted results (config.results_dir)
        #: raw results restored from results_dir, replayed to listeners that attach later (export history)
        self._restored: collections.deque = collections.deque(maxlen=RESTORED_MAX_FRAMES)
        #: (t, seq) of the restored results: one fetched again after a restart is a duplicate
        self._restored_keys: set[tuple[float, int]] = set()
        self._marks_written: dict[str, int] = {}

    # ---------------------------------------------------------------- lifecycle
    def restore(self, directory: str) -> int:
        """Reload the results a previous gateway accepted into ``directory``, then append new ones there.

        Returns the number of results restored. Undecodable records are skipped (logged by the reader).
        """
        from pathlib import Path

        from freecap_core.frames import PoseResults

        from ..bus.recording import Recording, RecordingWriter

        d = Path(directory)
        n = 0
        if (d / "manifest.json").exists():
            rec = Recording(d)
            if "results.smpl" in rec.streams:
                for payload in rec.tail_bytes("results.smpl", RESTORED_MAX_FRAMES):  # a bounded tail
                    try:
                        res = schema.decode(payload)
                    except schema.WireError:
                        continue
                    if isinstance(res, PoseResults):
                        self._on_results(res, None, "restored")
                        self._restored.append(payload)
                        self._restored_keys.add((res.t, res.seq))
                        n += 1
            self._writer = RecordingWriter(d, append=True)
            self._resume_marks(d / OUTBOX_MARKS_FILE)
        else:
            self._writer = RecordingWriter(d, metadata={"written_by": "freecap gateway", "site": self.site})
        if n:
            log.info("gateway: restored %d results from %s", n, d)
        return n

    def _resume_marks(self, path) -> None:
        """Resume each producer's numbering from the marks a previous gateway kept (``OUTBOX_MARKS_FILE``)."""
        import json

        try:
            marks = json.loads(path.read_text()) if path.exists() else {}
            with self.lock:  # the liveliness callbacks (Zenoh's threads) touch the same producer table
                for producer, high in dict(marks).items():
                    self.outbox.resume(str(producer), int(high))
        except (OSError, ValueError, TypeError) as exc:  # a torn or foreign file: start from first contact
            log.warning("gateway: outbox marks %s not resumed: %s", path, exc)
        with self.lock:
            self._marks_written = self.outbox.marks()

    def _persist_marks(self) -> None:
        """Write the outbox marks beside the results recording when they moved (at a producer's heartbeat)."""
        import json
        from pathlib import Path

        if self._writer is None:
            return
        with self.lock:
            marks = self.outbox.marks()
        if marks == self._marks_written:
            return
        path = Path(self._writer.dir) / OUTBOX_MARKS_FILE
        try:
            tmp = path.with_suffix(".tmp")
            tmp.write_text(json.dumps(marks))
            tmp.replace(path)  # whole or not at all
            self._marks_written = marks
        except OSError as exc:
            self.rlog.warning("marks", "gateway: cannot write the outbox marks to %s: %s", path, exc)

    def _persist(self, payload: bytes) -> None:
        if self._writer is not None:
            try:
                self._writer.append_bytes("results.smpl", payload)
                self._writer.flush_streams()
            except OSError as exc:
                self.rlog.warning("persist", "gateway: cannot append a result to %s: %s", self._writer.dir, exc)

    def start(self, session=None) -> None:
        """Join the bus and subscribe *first* (new results wait in the inbox), then restore the bounded
        tail of ``results_dir``, then start the worker: a restart loses only frames in flight."""
        self.session = session or open_session(self.config.bus)
        self._own_session = session is None
        s, site = self.session, self.site
        self._token = declare_alive(s, site, "service", self.name, self.instance)

        def into(lane):
            def cb(sample):
                with contextlib.suppress(Exception):
                    self.inbox.put(lane, str(sample.key_expr), sample.payload.to_bytes())
            return cb

        def results(sample):  # with the producer's number (its attachment) when it has one
            with contextlib.suppress(Exception):
                att = sample.attachment
                mk = parse_mark(att.to_bytes() if att is not None else None)
                self.inbox.put("results", str(sample.key_expr), sample.payload.to_bytes(),
                               None if mk is None else (*mk, False))

        def count(sample):  # sensor rates: count only, never decode here
            with contextlib.suppress(Exception):
                self.rates.tick(source_of_key(str(sample.key_expr)), time.time())

        def on_alive(sample):
            import zenoh

            with contextlib.suppress(Exception):
                p = parse_alive(str(sample.key_expr))
                if p is not None:
                    with self.lock:
                        insts = self.alive[(p[0], p[1])]
                        (insts.add if sample.kind == zenoh.SampleKind.PUT else insts.discard)(p[2])
                        if sample.kind == zenoh.SampleKind.PUT:
                            self._left.pop(p[1], None)
                        if p[0] == "service":  # a results producer is a service instance (services.bus.outbox)
                            (self.outbox.token_back if p[2] in insts else self.outbox.token_ended)(p[2])
                        if not insts:  # its last token ended: nothing of it stays (camera table, rates, counters)
                            del self.alive[(p[0], p[1])]
                            if p[0] == "camera":
                                self.cameras.pop(p[1], None)
                                self._left[p[1]] = time.time()
                                while len(self._left) > 4096:
                                    self._left.popitem(last=False)
                    if not insts:
                        self.rates.forget(f"{p[0]}/{p[1]}")
                        self.counters.forget(f"{p[0]}/{p[1]}")

        self._subs = [
            s.declare_subscriber(keys.smpl_results(site), results),
            s.declare_subscriber(keys.camera_estimate(site), into("estimate")),
            s.declare_subscriber(keys.status(site), into("status")),
            s.declare_subscriber(keys.lidar_persons(site), count),
            s.declare_subscriber(keys.camera_keypoints(site), count),
            s.declare_subscriber(keys.fused_joints(site), count),
            s.liveliness().declare_subscriber(keys.alive(site, "*", "*", "*"), on_alive, history=True),
        ]
        if self.config.results_dir and self._writer is None:
            self.restore(self.config.results_dir)
        for target in (self._worker, self._status_loop):
            t = threading.Thread(target=target, daemon=True, name=f"gateway-{target.__name__}")
            t.start()
            self._threads.append(t)

    def close(self) -> None:
        self._stop.set()
        self.inbox.close()
        for t in self._threads:
            t.join(timeout=2)
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
        if self.session is not None and self._own_session:
            with contextlib.suppress(Exception):
                self.session.close()
        self.session = None
        if self._writer is not None:
            with contextlib.suppress(OSError):
                self._writer.close()
            self._writer = None

    def add_results_listener(self, fn) -> None:
        """Call ``fn(results: PoseResults, t_recv_wall: float)`` in the worker for every accepted result
        (optional routers: export history, metrics). Keep it quick; exceptions are logged, never raised."""
        with self.lock:
            self._listeners = [*self._listeners, fn]
            restored = list(self._restored)
        for payload in restored:  # what a previous gateway accepted comes first
            try:
                fn(schema.decode(payload), None)
            except Exception as exc:
                self.rlog.warning("listener", "gateway: results listener %r failed on a restored result: %s", fn, exc)

    # ---------------------------------------------------------------- worker
    def _worker(self) -> None:
        while not self._stop.is_set():
            item = self.inbox.get(timeout=0.1)
            if item is None:
                continue
            src = source_of_key(item.key)
            try:
                if item.lane == "status":
                    st = sanitize_status(decode_status(item.payload))
                    if st is None:
                        self.counters.bad(src, "status is not a msgpack map")
                        continue
                    with self.lock:
                        self.status_by_key[item.key] = {"received_wall": item.t_recv, **st}
                    self._on_heartbeat(st.get(OUTBOX_STATUS))
                    continue
                frame = schema.decode(item.payload)
                if item.lane == "results":
                    verdict = "new"
                    if item.meta is not None:
                        producer, n, fetched = item.meta
                        # a fetched result the restore brought back already: recorded before a restart, after
                        # the marks were last written
                        held = fetched and (getattr(frame, "t", None), getattr(frame, "seq", None)) in self._restored_keys
                        with self.lock:
                            verdict = self.outbox.see(producer, n, fetched=fetched, held=held)
                    if verdict == "duplicate":
                        continue
                    if verdict == "recovered":
                        self._on_recovered(frame)
                    else:
                        self._on_results(frame, item.t_recv, src)
                    self._persist(item.payload)
                else:
                    self._on_estimate(frame, src, item.key)
            except Exception as exc:
                self.counters.bad(src, str(exc))
                self.rlog.warning(f"bad:{src}", "gateway: bad frame from %s dropped: %s", src, exc)

    def _on_heartbeat(self, hb) -> None:
        """A producer's outbox heartbeat (its status map's ``results_outbox``): note what it published, and
        fetch from its outbox what is due (``services.bus.outbox``)."""
        if not isinstance(hb, dict):
            return
        try:
            producer, last, kept_from = keys._check("producer", hb["producer"]), int(hb["last"]), int(hb["kept_from"])
        except (KeyError, TypeError, ValueError):
            return
        with self.lock:
            self.outbox.heartbeat(producer, last, kept_from)
            due = self.outbox.due(producer)
        for first, last in due:
            self._fetch(producer, first, last)
        self._persist_marks()

    def _fetch(self, producer: str, first: int, last: int) -> None:
        """Ask ``producer``'s outbox for its results ``first`` .. ``last``; the replies join the results lane."""
        import zenoh

        def on_reply(reply):
            with contextlib.suppress(Exception):
                if reply.ok is not None:
                    att = reply.ok.attachment
                    mk = parse_mark(att.to_bytes() if att is not None else None)
                    if mk is not None and mk[0] == producer:
                        self.inbox.put("results", keys.smpl_results(self.site), reply.ok.payload.to_bytes(),
                                       (*mk, True))

        try:
            self.session.get(f"{keys.results_outbox(self.site, producer)}?from={first};to={last}", on_reply,
                             consolidation=zenoh.ConsolidationMode.NONE, timeout=FETCH_TIMEOUT_S)
        except Exception as exc:  # the session closing; the next heartbeat asks again
            self.rlog.warning("fetch", "gateway: fetching results %d-%d of %s failed: %s", first, last, producer, exc)

    def _on_recovered(self, res) -> None:
        """An accepted result that had been missed, fetched from its producer's outbox: it joins what the
        gateway holds (recording, export history, the count) but is not the live pose (it is old)."""
        _check_results(res)
        with self.lock:
            self.results_received += 1
            listeners = self._listeners
        self._notify(listeners, res, None)

    def _notify(self, listeners, res, t_recv: float | None) -> None:
        """Hand an accepted result to the results listeners (recording, export history); one that fails is logged."""
        for fn in listeners:
            try:
                fn(res, t_recv)
            except Exception as exc:
                self.rlog.warning("listener", "gateway: results listener %r failed: %s", fn, exc)

    def time_base(self) -> tuple[float, float] | None:
        """(epoch_wall, t0) of the LiDAR clock, from the status that declares it (``lidar_time_base``, the
        LiDAR ingestor's); (0, 0) (wall-clock LiDAR) when none did within 3 s of start; None while unknown."""
        with self.lock:
            for st in self.status_by_key.values():
                tb = lidar_time_base(st)
                if tb is not None:
                    return tb
        return (0.0, 0.0) if time.time() - self.started_wall > 3.0 else None

    def _on_results(self, res, t_recv: float, src: str) -> None:
        _check_results(res)
        tb = self.time_base() if t_recv is not None else None
        if tb is not None:
            lat = t_recv - (tb[0] + res.t - tb[1])
            if 0.0 <= lat < 30.0:  # outside: the LiDAR clock is not wall time (no time base): no latency
                self.latency.add(lat)
        persons = [person_to_json(p, res.t) for p in res.persons]
        msg = {"t": res.t, "seq": res.seq, "shape_model": res.shape_model, "persons": persons}
        with self.lock:
            self.latest, self.latest_wall = res, t_recv
            self.latest_json = msg
            self.results_received += 1
            for pj in persons:
                rec = self.persons.pop(pj["id"], None) or {"first_seen_t": res.t, "frames": 0}
                rec.update(last_seen_t=res.t, last_seen_wall=0.0 if t_recv is None else t_recv, frames=rec["frames"] + 1, pose=pj)
                self.persons[pj["id"]] = rec
            while len(self.persons) > MAX_REMEMBERED:
                self.persons.popitem(last=False)
            feeds = list(self.feeds)
            listeners = self._listeners
        self._notify(listeners, res, t_recv)
        for f in feeds:
            with contextlib.suppress(RuntimeError):  # loop closed
                f.loop.call_soon_threadsafe(f.offer, msg)

    def _on_estimate(self, est, src: str, key: str) -> None:
        from freecap_core.frames import CameraEstimate

        if not isinstance(est, CameraEstimate) or est.camera_id != keys.parse(key)["sensor"]:
            raise schema.WireError("expected the CameraEstimate of the key's camera")
        centre = None if not est.has_pose else (-est.R_cam_from_world.T @ est.t_cam_from_world).tolist()
        cov = getattr(est, "pose_cov", None)
        rot_sigma = centre_sigma = None
        if cov is not None and np.all(np.isfinite(cov)):  # 1 sigma along the worst direction
            rot_sigma = float(np.degrees(np.sqrt(max(np.linalg.eigvalsh(cov[:3, :3])[-1], 0.0))))
            centre_sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov[3:, 3:])[-1], 0.0)))
        f_sigma = float(getattr(est, "focal_sigma_px", float("nan")))
        with self.lock:
            if est.camera_id in self._left:
                return
            self.cameras[est.camera_id] = {
                "camera_id": est.camera_id, "t": est.t, "t_lidar": est.t_lidar, "status": est.status,
                "R_cam_from_world": None if not est.has_pose else est.R_cam_from_world.tolist(),
                "t_cam_from_world": None if not est.has_pose else est.t_cam_from_world.tolist(),
                "centre_world_m": centre, "K": est.K.tolist(), "image_size": list(est.image_size),
                "matches": int(len(est.matches)),
                "match_confidence": float(est.match_confidence.mean()) if len(est.matches) else 0.0,
                "clock_offset_s": float(est.clock_offset_s),
                "reproj_err_px": float(est.reproj_err_px) if np.isfinite(est.reproj_err_px) else None,
                "inliers": int(est.inliers), "updated_wall": time.time(),
                # issue 18: how sure the matcher is ("ambiguous" cameras are left out of fusion)
                "rotation_sigma_deg": rot_sigma, "centre_sigma_m": centre_sigma,
                "focal_sigma_px": f_sigma if np.isfinite(f_sigma) else None,
                # issue 20: a clock the matcher's offset search cannot reach shows, instead of never matching
                "clock_residual_s": _finite_or_none(getattr(est, "clock_residual_s", float("nan"))),
                "clock_residual_sigma_s": _finite_or_none(getattr(est, "clock_residual_sigma_s", float("nan"))),
                "clock_in_range": bool(getattr(est, "clock_in_range", True)),
            }

    def _status_loop(self) -> None:
        import msgpack

        from ..bus.service import jsonable

        key = keys.status(self.site, self.name, self.instance)
        while not self._stop.wait(1.0):
            with contextlib.suppress(Exception):
                self.prune()
            with contextlib.suppress(Exception):
                self.session.put(key, msgpack.packb(jsonable(self.own_status()), use_bin_type=True))

    def prune(self, now: float | None = None) -> None:
        """Forget what is gone (bounded tables): status maps of services silent for
        :data:`FORGET_AFTER_S` without a token, cameras without a token whose last estimate is that old,
        meshes of people no longer remembered."""
        now = time.time() if now is None else now
        with self.lock:
            alive_svc = {(i, inst) for (k, i), v in self.alive.items() if k == "service" for inst in v}
            for k in [k for k, st in self.status_by_key.items()
                      if now - float(st.get("received_wall") or 0) > FORGET_AFTER_S
                      and tuple(k.split("/")[3:5]) not in alive_svc]:
                del self.status_by_key[k]
            alive_cams = {i for (k, i), v in self.alive.items() if k == "camera" and v}
            for c in [c for c, v in self.cameras.items()
                      if c not in alive_cams and now - float(v.get("updated_wall") or 0) > FORGET_AFTER_S]:
                del self.cameras[c]
            for pid in [pid for pid in self.mesh_cache if pid not in self.persons]:
                del self.mesh_cache[pid]
            gone = {f"camera/{c}" for c in self._left}
        for src in self.counters.sources() & gone:  # estimates that were in flight when it left
            self.counters.forget(src)

    # ---------------------------------------------------------------- views for the routers
    def own_status(self) -> dict:
        return {"service": self.name, "instance": self.instance, "t_wall": time.time(), "pid": os.getpid(),
                "host": socket.gethostname(),
                "started_wall": self.started_wall, "counters": self.counters.snapshot(),
                "latency": self.latency.summary(), "results_received": self.results_received,
                "results_recovery": self._outbox_summary(),
                "ws_clients": len(self.feeds), "mesh": self.mesh_info()}

    def _outbox_summary(self) -> dict:
        with self.lock:
            return self.outbox.summary()

    def mesh_info(self) -> dict:
        """Whether meshes are served: ``{"loaded", "vertices", "faces"}`` (counts; 0 without a model)."""
        m = self.smpl_model
        if m is None:
            return {"loaded": False, "vertices": 0, "faces": 0}
        return {"loaded": True, "vertices": int(m.num_vertices), "faces": 0 if m.faces is None else int(len(m.faces))}

    def alive_ids(self, kind: str) -> dict[str, int]:
        with self.lock:
            return {i: len(v) for (k, i), v in self.alive.items() if k == kind and v}

    def services(self) -> list[dict]:
        now = time.time()
        alive_svc = {(i, inst) for (k, i), v in list(self.alive.items()) if k == "service" for inst in v}
        out = []
        with self.lock:
            items = list(self.status_by_key.items())
        for k, st in items:
            parts = k.split("/")
            name, inst = parts[3], parts[4] if len(parts) > 4 else ""
            age = now - float(st.get("received_wall", 0))
            if age > 60 and (name, inst) not in alive_svc:
                continue  # long gone: forget
            out.append({
                "name": name, "instance": inst, "alive": (name, inst) in alive_svc and age < STATUS_STALE_S
                and not st.get("stopped"), "status_age_s": age, "pid": st.get("pid"), "host": st.get("host"),
                "counters": st.get("counters", {}), "latency": st.get("latency", {}), "queues": st.get("queues", {}),
                "extra": {kk: v for kk, v in st.items() if kk not in (
                    "service", "instance", "pid", "host", "counters", "latency", "queues", "received_wall")},
            })
        out.sort(key=lambda s: (s["name"], not s["alive"], s["instance"]))
        return out

    def starved_cameras(self) -> set[str]:
        """Cameras a live matcher reports as ``starved`` (frames arriving, all dropped)."""
        now = time.time()
        with self.lock:
            sts = list(self.status_by_key.values())
        out: set[str] = set()
        for st in sts:
            if now - float(st.get("received_wall") or 0) < STATUS_STALE_S and isinstance(st.get("starved"), list):
                out |= {str(c) for c in st["starved"]}
        return out

    def cameras_view(self) -> list[dict]:
        alive = self.alive_ids("camera")
        rates = self.rates.rates(time.time())
        starved = self.starved_cameras()
        with self.lock:
            cams = {c: dict(v) for c, v in self.cameras.items()}
        for c in alive:
            cams.setdefault(c, {"camera_id": c, "status": "waiting"})
        for c, v in cams.items():
            v["alive"] = c in alive
            v["fps"] = rates.get(f"camera/{c}", 0.0)
            v["all_frames_dropped"] = c in starved
            if c in starved:
                v["status"] = "starved"
        return sorted(cams.values(), key=lambda v: v["camera_id"])


def _finite_or_none(v: float) -> float | None:
    v = float(v)
    return v if np.isfinite(v) else None


def _check_results(res) -> None:
    """A results payload must decode to :class:`~freecap_core.frames.PoseResults` (else a counted bad frame)."""
    from freecap_core.frames import PoseResults

    if not isinstance(res, PoseResults):
        raise schema.WireError(f"expected PoseResults, got {type(res).__name__}")
