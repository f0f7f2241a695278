"""The Zenoh bus: session configuration, liveliness tokens, bounded inboxes and the thin-service base.

Everything here follows the measured facts of ``/work/shared/notes/zenoh.md``:

- **Sessions.** Multicast scouting is always off. Without ``--connect`` a process is a *peer* on
  loopback: it tries to listen on the *hub* endpoint (``tcp/127.0.0.1:7447`` by default); if another
  process holds it already, it listens on a free loopback port and connects to the hub instead. Zenoh's
  gossip then meshes all peers directly, so the first process to start is the hub and losing it does not
  split the others (they keep retrying the hub and re-attach to whichever process takes it next).
  ``--connect tcp/HOST:PORT`` joins a Zenoh router as a *client* (``deploy/zenoh-router.json5``);
  ``--zenoh-config FILE`` loads any Zenoh config verbatim.
- **Callbacks are tiny.** A subscriber callback only copies the payload into an :class:`Inbox`
  lane (bounded FIFO or latest-wins per source) and returns; a slow callback would stall every
  subscription on the link, liveliness included.
- **Sessions are always closed** (``with``/``finally``/signal handler), or the process hangs at exit.
- **Never fork** with an open session: services are separate processes started with ``spawn`` or
  ``subprocess``.

A :class:`Service` subclass declares lanes (``self.lane(...)``), subscribes keys into them and
implements ``handle(item)``: decode with :mod:`services.schema`, call :mod:`freecap_core`, encode,
publish. The base counts frames in/out, drops and bad frames per source, publishes its status on
``keys.status(site, name, instance)`` once a second and rate-limits its logs. See ``docs/bus.md``.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import logging
import os
import secrets
import signal
import socket
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from . import keys, schema

log = logging.getLogger(__name__)

#: Default hub endpoint of the loopback peer mesh.
DEFAULT_HUB = "tcp/127.0.0.1:7447"
#: How often a service publishes its status, seconds.
STATUS_PERIOD_S = 1.0


def _import_zenoh():
    import zenoh  # imported lazily: freecap_core and the CLI's --help never need it

    return zenoh


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    site: the capture's namespace in every key. mode: ``auto`` (loopback peer mesh through
    ``hub``, or client of ``connect``), ``peer``, ``client`` or ``router``. connect/listen:
    Zenoh endpoints (``tcp/HOST:PORT``). zenoh_config: path of a JSON5 Zenoh config used as is
    (overrides the rest). open_timeout_s: how long a client retries a router that is not up yet.
    """

    site: str = "default"
    mode: str = "auto"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    hub: str = DEFAULT_HUB
    zenoh_config: str | None = None
    open_timeout_s: float = 30.0

    def __post_init__(self):
        keys._check("site", self.site)
        if self.mode not in ("auto", "peer", "client", "router"):
            raise ValueError(f"bus mode {self.mode!r}: use auto, peer, client or router")
        for ep in (*self.connect, *self.listen, self.hub):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r}: write it as tcp/HOST:PORT")

    def zenoh_json(self, *, listen: Iterable[str], connect: Iterable[str], mode: str) -> dict:
        """The Zenoh config map (JSON5-compatible) for one concrete attempt."""
        return {
            "mode": mode,
            "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}},
        }


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The bus options every service and tool shares."""
    g = p.add_argument_group("bus (Zenoh)")
    g.add_argument("--site", default="default", help="capture namespace in every key (default: default)")
    g.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="join a Zenoh router (repeatable); without it: loopback peer mesh via --hub")
    g.add_argument("--listen", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="also listen on this endpoint (repeatable)")
    g.add_argument("--hub", default=os.environ.get("FREECAP_HUB", DEFAULT_HUB), metavar="tcp/HOST:PORT",
                   help=f"loopback mesh hub endpoint (default {DEFAULT_HUB}, or $FREECAP_HUB)")
    g.add_argument("--mode", default="auto", choices=("auto", "peer", "client", "router"),
                   help="Zenoh mode (auto: peer on loopback, client with --connect)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE.json5", help="use this Zenoh config verbatim")


def bus_config_from_args(args) -> BusConfig:
    return BusConfig(site=args.site, mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                     hub=args.hub, zenoh_config=args.zenoh_config)


def bus_argv(cfg: BusConfig) -> list[str]:
    """The command-line options that reproduce ``cfg`` in a child process."""
    out = ["--site", cfg.site, "--hub", cfg.hub, "--mode", cfg.mode]
    for ep in cfg.connect:
        out += ["--connect", ep]
    for ep in cfg.listen:
        out += ["--listen", ep]
    if cfg.zenoh_config:
        out += ["--zenoh-config", cfg.zenoh_config]
    return out


def open_session(cfg: BusConfig):
    """Open a Zenoh session as ``cfg`` says (see the module docstring); the caller must close it."""
    zenoh = _import_zenoh()
    if cfg.zenoh_config:
        return zenoh.open(zenoh.Config.from_json5(Path(cfg.zenoh_config).read_text()))
    if cfg.connect and cfg.mode in ("auto", "client"):
        conf = cfg.zenoh_json(listen=cfg.listen, connect=cfg.connect, mode="client")
        deadline = time.monotonic() + cfg.open_timeout_s
        while True:  # a client fails at once when its router is not up: retry with back-off
            try:
                return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no Zenoh router at {', '.join(cfg.connect)} after "
                                          f"{cfg.open_timeout_s:.0f} s ({exc}); start one (deploy/README.md)") from None
                time.sleep(0.5)
    mode = "peer" if cfg.mode in ("auto", "peer") else cfg.mode
    if cfg.connect:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(
            cfg.zenoh_json(listen=cfg.listen or ["tcp/127.0.0.1:0"], connect=cfg.connect, mode=mode))))
    try:  # become the hub ...
        return zenoh.open(zenoh.Config.from_json5(json.dumps(
            cfg.zenoh_json(listen=[cfg.hub, *cfg.listen], connect=[], mode=mode))))
    except zenoh.ZError as exc:
        if "in use" not in str(exc).lower() and "address" not in str(exc).lower():
            raise
    # ... or join it
    return zenoh.open(zenoh.Config.from_json5(json.dumps(
        cfg.zenoh_json(listen=["tcp/127.0.0.1:0", *cfg.listen], connect=[cfg.hub], mode=mode))))


def free_port() -> int:
    """A free TCP port on loopback (tests pick hubs with it so parallel runs never meet)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_instance_id() -> str:
    """An instance id for liveliness/status keys: ``<pid>-<6 hex>`` (a restart gets a new one)."""
    return f"{os.getpid()}-{secrets.token_hex(3)}"


def declare_alive(session, site: str, kind: str, ident: str, instance: str):
    """Declare the liveliness token ``freecap/<site>/alive/<kind>/<ident>/<instance>``; keep the handle."""
    return session.liveliness().declare_token(keys.alive(site, kind, ident, instance))


def parse_alive(key: str) -> tuple[str, str, str] | None:
    """``freecap/<site>/alive/<kind>/<id>/<instance>`` -> (kind, id, instance), None if not such a key."""
    parts = str(key).split("/")
    if len(parts) != 6 or parts[0] != keys.PREFIX or parts[2] != "alive":
        return None
    return parts[3], parts[4], parts[5]


# ------------------------------------------------------------------ counters and logging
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


class Counters:
    """Per-source counters (thread-safe): frames in/out, drops (queue full / superseded), bad frames."""

    KINDS = ("in", "out", "dropped", "bad")

    def __init__(self):
        self._lock = threading.Lock()
        self._c = {k: collections.Counter() for k in self.KINDS}
        self.last_error: dict[str, str] = {}

    def add(self, kind: str, source: str, n: int = 1) -> None:
        with self._lock:
            self._c[kind][source] += n

    def bad(self, source: str, reason: str) -> None:
        with self._lock:
            self._c["bad"][source] += 1
            self.last_error[source] = reason[:200]

    def get(self, kind: str, source: str) -> int:
        with self._lock:
            return self._c[kind][source]

    def snapshot(self) -> dict:
        with self._lock:
            d = {k: dict(v) for k, v in self._c.items()}
            d["last_error"] = dict(self.last_error)
        return d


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


# ------------------------------------------------------------------ inbox
@dataclass
class Item:
    """One received sample: ``lane`` name, concrete ``key``, raw ``payload`` bytes, wall receive time."""

    lane: str
    key: str
    payload: bytes
    t_recv: float
    order: int = 0


@dataclass
class _Lane:
    name: str
    policy: str  # "fifo" | "latest" | "keyed"
    maxlen: int
    priority: int
    fifo: collections.deque = field(default_factory=collections.deque)
    latest: dict = field(default_factory=dict)

    def __len__(self):
        if self.policy == "fifo":
            return len(self.fifo)
        if self.policy == "keyed":
            return sum(len(d) for d in self.latest.values())
        return len(self.latest)


class Inbox:
    """Bounded lanes of received samples, filled by Zenoh callbacks and drained by one worker.

    ``fifo`` lanes keep up to ``maxlen`` items and drop the *oldest* when full; ``latest`` lanes keep
    one item per source key (a newer sample supersedes an unprocessed older one); ``keyed`` lanes keep
    a FIFO of up to ``maxlen`` items *per source key* (a slow stage skips a camera's oldest frames, never
    another camera's). At most 256 keys per lane (``latest``: ``maxlen`` keys). Every drop is
    counted in ``counters`` as ``dropped`` for the sample's source. ``get`` returns the oldest item of
    the highest-priority non-empty lanes (lower number = first; equal priorities in arrival order).
    """

    def __init__(self, counters: Counters, source_of: Callable[[str], str]):
        self._cv = threading.Condition()
        self._lanes: dict[str, _Lane] = {}
        self._order = 0
        self.counters = counters
        self.source_of = source_of
        self.closed = False

    def add_lane(self, name: str, *, policy: str = "fifo", maxlen: int = 64, priority: int = 10) -> None:
        if policy not in ("fifo", "latest", "keyed"):
            raise ValueError(f"lane {name}: policy must be fifo, latest or keyed")
        if maxlen < 1:
            raise ValueError(f"lane {name}: maxlen must be >= 1")
        self._lanes[name] = _Lane(name, policy, int(maxlen), int(priority))

    def put(self, lane: str, key: str, payload: bytes) -> None:
        """Called from Zenoh callbacks: O(1), never blocks on work."""
        src = self.source_of(key)
        self.counters.add("in", src)
        with self._cv:
            ln = self._lanes[lane]
            self._order += 1
            item = Item(lane, key, payload, time.time(), self._order)
            if ln.policy == "fifo":
                if len(ln.fifo) >= ln.maxlen:
                    old = ln.fifo.popleft()
                    self.counters.add("dropped", self.source_of(old.key))
                ln.fifo.append(item)
            elif ln.policy == "keyed":
                d = ln.latest.get(key)
                if d is None:
                    if len(ln.latest) >= 256:
                        self.counters.add("dropped", src)
                        return
                    d = ln.latest[key] = collections.deque()
                if len(d) >= ln.maxlen:
                    d.popleft()
                    self.counters.add("dropped", src)
                d.append(item)
            else:
                if key in ln.latest:
                    self.counters.add("dropped", src)
                elif len(ln.latest) >= ln.maxlen:  # too many distinct sources: refuse the newcomer
                    self.counters.add("dropped", src)
                    return
                ln.latest[key] = item
            self._cv.notify()

    def get(self, timeout: float | None = None) -> Item | None:
        with self._cv:
            end = None if timeout is None else time.monotonic() + timeout
            while not self.closed:
                full = [ln for ln in self._lanes.values() if len(ln)]
                if full:
                    top = min(ln.priority for ln in full)
                    ln = min((ln for ln in full if ln.priority == top), key=self._head_order)
                    if ln.policy == "fifo":
                        return ln.fifo.popleft()
                    if ln.policy == "keyed":
                        k = min((k for k, d in ln.latest.items() if d), key=lambda k: ln.latest[k][0].order)
                        return ln.latest[k].popleft()
                    k = min(ln.latest, key=lambda k: ln.latest[k].order)
                    return ln.latest.pop(k)
                rem = None if end is None else end - time.monotonic()
                if rem is not None and rem <= 0:
                    return None
                self._cv.wait(rem)
            return None

    @staticmethod
    def _head_order(ln: _Lane) -> int:
        if ln.policy == "fifo":
            return ln.fifo[0].order
        if ln.policy == "keyed":
            return min(d[0].order for d in ln.latest.values() if d)
        return min(i.order for i in ln.latest.values())

    def sizes(self) -> dict[str, int]:
        with self._cv:
            return {n: len(ln) for n, ln in self._lanes.items()}

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()


# ------------------------------------------------------------------ the thin service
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
        self._publishers: dict[str, object] = {}

    # -- wiring helpers used in setup()
    def lane(self, name: str, *, policy: str = "fifo", maxlen: int = 64, priority: int = 10) -> None:
        self.inbox.add_lane(name, policy=policy, maxlen=maxlen, priority=priority)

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
        zenoh = _import_zenoh()

        def cb(sample):
            try:
                callback(str(sample.key_expr), sample.kind == zenoh.SampleKind.PUT)
            except Exception:
                pass

        self._subs.append(self.session.liveliness().declare_subscriber(key_expr, cb, history=True))

    def publish(self, key: str, payload: bytes, source: str | None = None) -> None:
        pub = self._publishers.get(key)
        if pub is None:
            pub = self._publishers[key] = self.session.declare_publisher(key)
        pub.put(payload)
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
            self.counters.bad(src, str(exc))
            self.rlog.warning(f"bad:{src}", "%s: bad frame from %s dropped: %s", self.name, src, exc)
            return None

    # -- to override
    def setup(self) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def handle(self, item: Item) -> None:  # pragma: no cover - abstract
        raise NotImplementedError

    def tick(self) -> None:
        """Called about every 50 ms from the worker (timeouts, housekeeping)."""

    def status_extra(self) -> dict:
        return {}

    def status(self) -> dict:
        c = self.counters.snapshot()
        return {
            "service": self.name, "instance": self.instance, "pid": os.getpid(), "host": socket.gethostname(),
            "started_wall": self.started_wall, "t_wall": time.time(), "counters": c,
            "queues": self.inbox.sizes(), "latency": self.latency.summary(), **self.status_extra(),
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
                self.session.put(key, msgpack.packb(_jsonable(self.status()), use_bin_type=True))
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
                                 msgpack.packb(_jsonable({**self.status(), "stopped": True}), use_bin_type=True))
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
        return 0

    def main_loop(self) -> None:
        """Drain the inbox; subclasses that are sources (ingestors) override this."""
        last_tick = 0.0
        while not self._stop.is_set():
            item = self.inbox.get(timeout=0.05)
            if item is not None:
                try:
                    self.handle(item)
                except Exception as exc:
                    src = source_of_key(item.key)
                    self.counters.bad(src, f"{type(exc).__name__}: {exc}")
                    self.rlog.warning(f"err:{src}", "%s: frame from %s failed: %s: %s", self.name, src,
                                      type(exc).__name__, exc)
            now = time.monotonic()
            if now - last_tick >= 0.05:
                last_tick = now
                try:
                    self.tick()
                except Exception as exc:
                    self.rlog.warning("tick", "%s: tick failed: %s: %s", self.name, type(exc).__name__, exc)


def _jsonable(obj):
    """Make a status map msgpack/JSON friendly (numpy scalars, tuples, non-finite floats -> None)."""
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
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
