"""The recorder of a site: everything on its bus into a recording directory (``freecap record``).

Every data key of the site (``freecap/<site>/**`` minus ``status/`` and liveliness) is written as it
arrives, one stream per key (``camera.cam0.keypoints``, ``results.smpl`` ...), byte for byte: the
bus format is the recording format (:mod:`services.bus.recording`). The LiDAR time base (the status
field :data:`services.bus.service.LIDAR_TIME_BASE`) and the liveliness events (camera joins/leaves,
wall time) go into the manifest's metadata. Zenoh callbacks only enqueue (bounded; drops are counted
and reported); one writer thread appends and flushes every second.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time

from . import keys
from .recording import RecordingWriter, stream_name
from .service import LIDAR_TIME_BASE, decode_status
from .session import BusConfig, open_session, parse_alive


class Recorder:
    """Record a site until :meth:`stop`. ``start()`` subscribes; ``close()`` finishes the files."""

    def __init__(self, bus: BusConfig, directory, *, overwrite: bool = False, metadata: dict | None = None,
                 max_queue: int = 20000, session=None, arrivals: bool = False):
        self.bus, self.dir = bus, directory
        #: with ``arrivals=True``: per stream, the wall time (s) each recorded frame reached this process,
        #: in the order the frames are written (``freecap bench live`` derives per-stage latencies from it)
        self.arrivals: dict[str, list[float]] | None = {} if arrivals else None
        self.q: queue.Queue = queue.Queue(maxsize=max_queue)
        self.writer = RecordingWriter(directory, overwrite=overwrite,
                                      metadata={"site": bus.site, "recorded_by": "freecap record", **(metadata or {})})
        self.dropped = 0
        self.frames = 0
        self.events: list[dict] = []
        self.time_base: dict | None = None
        self._session, self._own = session, session is None
        self._subs: list = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._write_loop, name="recorder", daemon=True)

    def start(self) -> None:
        import zenoh

        if self._session is None:
            self._session = open_session(self.bus)
        status_prefix = f"{keys.PREFIX}/{self.bus.site}/status/"

        def on_data(sample):
            try:
                k = str(sample.key_expr)
                if k.startswith(status_prefix):
                    if self.time_base is None:
                        st = decode_status(sample.payload.to_bytes())
                        if st and isinstance(st.get(LIDAR_TIME_BASE), dict):
                            self.time_base = st[LIDAR_TIME_BASE]
                    return
                self.q.put_nowait((k, sample.payload.to_bytes(), time.time()))
            except queue.Full:
                self.dropped += 1
            except Exception:
                pass

        def on_alive(sample):
            with contextlib.suppress(Exception):
                p = parse_alive(str(sample.key_expr))
                if p:
                    self.events.append({"wall": time.time(), "kind": p[0], "id": p[1], "instance": p[2],
                                        "alive": sample.kind == zenoh.SampleKind.PUT})

        self._subs = [self._session.declare_subscriber(keys.all_site(self.bus.site), on_data),
                      self._session.liveliness().declare_subscriber(keys.alive(self.bus.site, "*", "*", "*"), on_alive,
                                                                     history=True)]
        self._thread.start()

    def _write_loop(self) -> None:
        last_flush = time.monotonic()
        while not (self._stop.is_set() and self.q.empty()):
            try:
                k, payload, wall = self.q.get(timeout=0.1)
                stream = stream_name(k)
                self.writer.append_bytes(stream, payload)
                self.frames += 1
                if self.arrivals is not None:
                    self.arrivals.setdefault(stream, []).append(wall)
            except queue.Empty:
                pass
            if time.monotonic() - last_flush > 1.0:
                self.writer.flush()
                last_flush = time.monotonic()

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()
        self._stop.set()
        self._thread.join(timeout=10)
        self.writer.metadata.update(time_base=self.time_base, liveliness_events=self.events[-10000:],
                                    dropped_while_recording=self.dropped)
        self.writer.close()
        if self._own and self._session is not None:
            with contextlib.suppress(Exception):
                self._session.close()
