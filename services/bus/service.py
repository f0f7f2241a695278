"""The thin-service base: subscribe -> bounded inbox -> ``handle`` -> publish, with status and counters.

A :class:`Service` subclass declares lanes (``self.lane(...)``), subscribes keys into them and
implements ``handle(item)``: decode with :mod:`services.bus.schema`, call :mod:`freecap_core`, encode,
publish. The base counts frames in/out, drops and bad frames per source, publishes its status on
``keys.status(site, name, instance)`` once a second and rate-limits its logs. Status maps are
advisory msgpack maps (``docs/bus.md``); :data:`LIDAR_TIME_BASE` is the one field other processes
read from them. See ``docs/bus.md``.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import os
import signal
import socket
import threading
import time
from collections.abc import Callable

import msgpack
import numpy as np

from . import keys, schema
from .hoptrace import hop_trace_from_env
from .inbox import Counters, Inbox, Item
from .outbox import STATUS_FIELD as OUTBOX_STATUS
from .outbox import ResultsOutbox
from .session import BusConfig, declare_alive, import_zenoh, new_instance_id, open_session

#: How often a service publishes its status, seconds.
STATUS_PERIOD_S = 1.0
#: The worker's housekeeping period (:meth:`Service.tick`), seconds; a :meth:`Service.next_deadline` wakes it sooner.
TICK_S = 0.05
#: Frames this large or larger are published with blocking congestion control (:meth:`Service.publish`).
BIG_FRAME_BYTES = 1 << 20
#: Status field declared by the service that owns the LiDAR clock (the LiDAR ingestor):
#: ``{"epoch_wall", "t0"}``, LiDAR time ``t`` was captured at wall time ``epoch_wall + t - t0`` (s).
#: Readers (gateway latency, recorder manifest) take it from whichever status declares it.
LIDAR_TIME_BASE = "lidar_time_base"


class RateLimitedLog:
    """Log at most one line per ``period_s`` per topic; the lines skipped in between are counted."""

    def __init__(self, logger: logging.Logger, period_s: float = 5.0):
        self.logger, self.period_s = logger, period_s
        self._last: dict[str, float] = {}
        self._skipped: collections.Counter = collections.Counter()
        self._lock = threading.Lock()

    def warning(self, topic: str, msg: str, *args) -> bool:
        now = time.monotonic()
        with self._lock:
            if now - self._last.get(topic, -1e9) < self.period_s:
                self._skipped[topic] += 1
                return False
            skipped = self._skipped.pop(topic, 0)
            self._last[topic] = now
        self.logger.warning(msg + (f" (+{skipped} similar suppressed)" if skipped else ""), *args)
        return True


class LatencyWindow:
    """The last ``n`` latencies (seconds) of one stage; p50/p99 in milliseconds."""

    def __init__(self, n: int = 1000):
        self._d = collections.deque(maxlen=n)
        self._lock = threading.Lock()

    def add(self, seconds: float) -> None:
        if np.isfinite(seconds):
            with self._lock:
                self._d.append(float(seconds))

    def summary(self) -> dict:
        with self._lock:
            a = np.array(self._d, dtype=float)
        if len(a) == 0:
            return {"n": 0, "p50_ms": None, "p99_ms": None}
        return {"n": int(len(a)), "p50_ms": float(np.percentile(a, 50) * 1e3), "p99_ms": float(np.percentile(a, 99) * 1e3)}


def source_of_key(key: str) -> str:
    """Counter bucket of a key: ``camera/cam0``, ``lidar/lidar0``, ``fused``, ``results`` ..."""
    try:
        p = keys.parse(key)
    except ValueError:
        return "unknown"
    return f"{p['domain']}/{p['sensor']}" if p["sensor"] else p["domain"]


class Service:
    """Base of one FreeCap process: subscribe -> bounded inbox -> ``handle`` -> publish.

    Subclasses set ``name`` and implement :meth:`setup` (declare lanes and subscriptions) and
    :meth:`handle` (one item). :meth:`decode` turns a payload into a validated frame or counts it as
    bad (malformed msgpack, unknown schema/version, wrong dtype/shape, NaN/inf, absurd sizes) and
    returns None, so a bad frame never reaches ``freecap_core``. Exceptions inside ``handle`` are
    counted as bad for the item's source and logged rate-limited; the service carries on.
    """

    name = "service"
    kind = "service"

    def __init__(self, bus: BusConfig):
        self.bus = bus
        self.site = bus.site
        self.instance = new_instance_id()
        self._results_key = keys.smpl_results(self.site)  # accepted results: numbered, kept, sent blocking
        self.counters = Counters()
        self.inbox = Inbox(self.counters, source_of_key)
        self.latency = LatencyWindow()
        self.rlog = RateLimitedLog(logging.getLogger(f"freecap.{self.name}"))
        self.log = logging.getLogger(f"freecap.{self.name}")
        self.session = None
        self._subs: list = []
        self._tokens: list = []
        self._stop = threading.Event()
        self.started_wall = time.time()
        self._publishers: dict[tuple[str, bool], object] = {}
        #: the numbered ring of the accepted results this service published (``services.bus.outbox``), or None
        self.outbox: ResultsOutbox | None = None
        #: per-hop marks for ``freecap bench live --hops`` (None unless the benchmark asked: ``services.bus.hoptrace``)
        self.hops = hop_trace_from_env(self.name, self.instance)

    # -- wiring helpers used in setup()
    def lane(self, name: str, *, policy: str = "fifo", maxlen: int = 64, priority: int = 10,
             stale_s: float | None = None) -> None:
        self.inbox.add_lane(name, policy=policy, maxlen=maxlen, priority=priority, stale_s=stale_s)

    def subscribe(self, key_expr: str, lane: str) -> None:
        """Subscribe ``key_expr`` into inbox lane ``lane`` (the callback only copies bytes)."""
        inbox = self.inbox

        def cb(sample, _lane=lane):
            try:
                inbox.put(_lane, str(sample.key_expr), sample.payload.to_bytes())
            except Exception:  # never raise into zenoh's thread
                pass

        self._subs.append(self.session.declare_subscriber(key_expr, cb))

    def subscribe_liveliness(self, key_expr: str, callback: Callable[[str, bool], None]) -> None:
        """``callback(key, alive)`` for every liveliness PUT/DELETE (history included)."""
        zenoh = import_zenoh()

        def cb(sample):
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                pass

        self._subs.append(self.session.liveliness().declare_subscriber(key_expr, cb, history=True))

    def publish(self, key: str, payload: bytes, source: str | None = None) -> None:
        """Put ``payload`` on ``key`` (one declared publisher per key). Frames of :data:`BIG_FRAME_BYTES` or
        more, and LiDAR sweeps, go with *blocking* congestion control: under Zenoh's default (drop) a
        fragment that meets a full queue is dropped and the whole frame vanishes uncounted (16 MiB sweeps
        arrived 2 times in 3, 48 MiB never); blocking waits for the link instead. So do the accepted results
        (``results/smpl``): never shed, they wait in the routers' queues while a link to the gateway is down
        (a 5-s cut lost 44 of them with dropping congestion control; ``tests/services/test_multihost.py``).
        Accepted results are also numbered and kept in this service's :class:`~services.bus.outbox.ResultsOutbox`
        (their attachment carries the number), so a consumer that missed one fetches it."""
        attachment = None
        is_results = key == self._results_key
        if is_results:
            if self.outbox is None:
                self.outbox = ResultsOutbox(self.instance)
                self._subs.append(self.outbox.serve(self.session, self.site))
            attachment = self.outbox.add(payload)
        big = len(payload) >= BIG_FRAME_BYTES or key.endswith("/points") or is_results
        pub = self._publishers.get((key, big))
        if pub is None:
            if big:
                zenoh = import_zenoh()
                pub = self.session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
            else:
                pub = self.session.declare_publisher(key)
            self._publishers[(key, big)] = pub
        pub.put(payload, attachment=attachment)
        self.counters.add("out", source or source_of_key(key))

    def decode(self, item: Item, expect: type | tuple[type, ...]):
        """Payload -> validated frame of type ``expect``, or None (counted as bad, logged rate-limited)."""
        src = source_of_key(item.key)
        try:
            frame = schema.decode(item.payload)
            if not isinstance(frame, expect):
                raise schema.WireError(f"expected {getattr(expect, '__name__', expect)}, got {type(frame).__name__}")
            sensor = keys.parse(item.key)["sensor"]
            fid = getattr(frame, "sensor_id", None) or getattr(frame, "camera_id", None)
            if sensor and fid is not None and fid != sensor:
                raise schema.WireError(f"frame sensor {fid!r} published on the key of {sensor!r}")
            return frame
        except Exception as exc:
            self._drop_bad(src, exc)
            return None

    def decode_answered(self, item: Item, expect: type):
        """A shard stage's payload -> ``(frame of type expect, ShardAnswer | None)``
        (:func:`services.bus.shards.decode_answer`; None: an unsharded stage's frame), or ``(None, None)``
        counted as bad, logged rate-limited."""
        from .shards import decode_answer

        try:
            frame, answer = decode_answer(item.payload)
            if not isinstance(frame, expect):
                raise schema.WireError(f"expected {expect.__name__}, got {type(frame).__name__}")
            return frame, answer
        except Exception as exc:
            self._drop_bad(source_of_key(item.key), exc)
            return None, None

    def _drop_bad(self, src: str, exc: Exception) -> None:
        self.counters.bad(src, str(exc))
        self.rlog.warning(f"bad:{src}", "%s: bad frame from %s dropped: %s", self.name, src, exc)

    # -- to override
    def setup(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def handle(self, item: Item) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def tick(self) -> None:
        """Called about every :data:`TICK_S` from the worker (timeouts, housekeeping), and at :meth:`next_deadline`."""

    def next_deadline(self) -> float | None:
        """Wall time (s, ``time.time()``) at which :meth:`tick` has work due — a wait that ends then — or None.
        The worker wakes for it instead of at its next :data:`TICK_S` poll (a polling interval would add up to
        ``TICK_S`` to every wait that ends while no frame arrives)."""
        return None

    def status_extra(self) -> dict:
        return {}

    def status(self) -> dict:
        c = self.counters.snapshot()
        return {
            "service": self.name, "instance": self.instance, "pid": os.getpid(), "host": socket.gethostname(),
            "started_wall": self.started_wall, "t_wall": time.time(), "counters": c,
            "queues": self.inbox.sizes(), "latency": self.latency.summary(), **self.status_extra(),
            **({OUTBOX_STATUS: self.outbox.heartbeat()} if self.outbox is not None else {}),
        }

    # -- lifecycle
    def stop(self, *_args) -> None:
        self._stop.set()
        self.inbox.close()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def _status_loop(self) -> None:
        key = keys.status(self.site, self.name, self.instance)
        while not self._stop.wait(STATUS_PERIOD_S):
            try:
                self.session.put(key, msgpack.packb(jsonable(self.status()), use_bin_type=True))
            except Exception as exc:
                self.rlog.warning("status", "%s: status publish failed: %s", self.name, exc)

    def run(self, *, install_signals: bool = True, session=None) -> int:
        """Open the session, set up, then process items until SIGINT/SIGTERM or :meth:`stop`."""
        if install_signals and threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self.stop)
            signal.signal(signal.SIGINT, self.stop)
        own = session is None
        self.session = open_session(self.bus) if own else session
        try:
            self._tokens.append(declare_alive(self.session, self.site, "service", self.name, self.instance))
            self.setup()
            self.log.info("%s %s up on site %r", self.name, self.instance, self.site)
            st = threading.Thread(target=self._status_loop, name=f"{self.name}-status", daemon=True)
            st.start()
            self.main_loop()
        finally:
            self.stop()
            with contextlib.suppress(Exception):
                self.session.put(keys.status(self.site, self.name, self.instance),
                                 msgpack.packb(jsonable({**self.status(), "stopped": True}), use_bin_type=True))
            for s in self._subs:
                with contextlib.suppress(Exception):
                    s.undeclare()
            for t in self._tokens:
                with contextlib.suppress(Exception):
                    t.undeclare()
            self._subs.clear()
            self._tokens.clear()
            if own:
                with contextlib.suppress(Exception):
                    self.session.close()
            if self.hops is not None:
                try:
                    self.hops.dump()
                except OSError as exc:
                    self.log.warning("%s: hop marks not written: %s", self.name, exc)
        return 0

    def main_loop(self) -> None:
        """Drain the inbox; subclasses that are sources (ingestors) override this."""
        last_tick = 0.0
        while not self._stop.is_set():
            due = self.next_deadline()
            timeout = TICK_S if due is None else min(TICK_S, max(1e-3, due - time.time()))
            item = self.inbox.get(timeout=timeout)
            if item is not None:
                try:
                    self.handle(item)
                except Exception as exc:
                    src = source_of_key(item.key)
                    self.counters.bad(src, f"{type(exc).__name__}: {exc}")
                    self.rlog.warning(f"err:{src}", "%s: frame from %s failed: %s: %s", self.name, src,
                                      type(exc).__name__, exc)
            now = time.monotonic()
            if now - last_tick >= TICK_S or (due is not None and time.time() >= due):
                last_tick = now
                try:
                    self.tick()
                except Exception as exc:
                    self.rlog.warning("tick", "%s: tick failed: %s: %s", self.name, type(exc).__name__, exc)


def jsonable(obj):
    """Make a status map msgpack/JSON friendly (numpy scalars, tuples, non-finite floats -> None)."""
    if isinstance(obj, dict):
        return {str(k): jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return jsonable(obj.tolist())
    if isinstance(obj, (np.floating, float)):
        f = float(obj)
        return f if np.isfinite(f) else None
    if isinstance(obj, np.integer):
        return int(obj)
    return obj


def decode_status(payload: bytes) -> dict | None:
    """A status payload -> map, or None when malformed (status is advisory: never raise)."""
    try:
        d = msgpack.unpackb(payload, raw=False, max_bin_len=1 << 20, max_str_len=1 << 20)
    except Exception:
        return None
    return d if isinstance(d, dict) else None


def time_base_map(time_base: tuple[float, float] | None) -> dict | None:
    """The status map of a time base ``(epoch_wall, t0)`` (s): ``{"epoch_wall", "t0"}``, None for None;
    :func:`lidar_time_base` reads it back."""
    return None if time_base is None else {"epoch_wall": float(time_base[0]), "t0": float(time_base[1])}


def lidar_time_base(status: dict) -> tuple[float, float] | None:
    """``(epoch_wall, t0)`` a status map declares in :data:`LIDAR_TIME_BASE`, or None when it declares
    none or its service has stopped."""
    tb = status.get(LIDAR_TIME_BASE)
    if not isinstance(tb, dict) or status.get("stopped"):
        return None
    return float(tb.get("epoch_wall") or 0.0), float(tb.get("t0") or 0.0)
