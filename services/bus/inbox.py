"""Bounded inboxes: what Zenoh callbacks fill and one worker drains, with per-source counters.

A subscriber callback only copies the payload into an :class:`Inbox` lane (bounded FIFO,
latest-wins or per-key FIFO) and returns: a slow callback would stall every subscription on the
link, liveliness included. Every drop is counted per source in :class:`Counters`.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

#: Sources a :class:`Counters` tracks one by one; beyond, the rest are summed under :data:`OTHER_SOURCES`.
MAX_SOURCES = 512
OTHER_SOURCES = "(others)"


class Counters:
    """Per-source counters (thread-safe): frames in/out, drops (queue full / superseded), frames shed (taken out
unprocessed because a newer one of the same source made them stale: work declined under load, not lost in
transport; ``Inbox.add_lane``'s ``stale_s``), bad frames.

    Bounded: :meth:`forget` drops a source that left (a camera whose liveliness ended); at most
    ``max_sources`` sources are tracked, newcomers beyond are summed under :data:`OTHER_SOURCES`."""

    KINDS = ("in", "out", "dropped", "shed", "bad")

    def __init__(self, max_sources: int = MAX_SOURCES):
        self._lock = threading.Lock()
        self._c = {k: collections.Counter() for k in self.KINDS}
        self.last_error: dict[str, str] = {}
        self.max_sources = max_sources
        self._sources: set[str] = set()

    def _bucket(self, source: str) -> str:  # under the lock
        if source in self._sources:
            return source
        if len(self._sources) >= self.max_sources:
            return OTHER_SOURCES
        self._sources.add(source)
        return source

    def add(self, kind: str, source: str, n: int = 1) -> None:
        with self._lock:
            self._c[kind][self._bucket(source)] += n

    def bad(self, source: str, reason: str) -> None:
        with self._lock:
            b = self._bucket(source)
            self._c["bad"][b] += 1
            self.last_error[b] = reason[:200]

    def forget(self, source: str, into: str | None = None) -> None:
        """Drop every count of ``source`` (it left: a camera's last liveliness token ended); with ``into``, its
        counts are added to that source's first (one bounded total of everything that left, so that what a
        source dropped before it left stays counted)."""
        with self._lock:
            self._sources.discard(source)
            total = None if into is None else self._bucket(into)
            for c in self._c.values():
                n = c.pop(source, 0)
                if total is not None and n:
                    c[total] += n
            self.last_error.pop(source, None)

    def sources(self) -> set[str]:
        with self._lock:
            return set(self._sources)

    def get(self, kind: str, source: str) -> int:
        with self._lock:
            return self._c[kind][source]

    def snapshot(self) -> dict:
        with self._lock:
            d = {k: dict(v) for k, v in self._c.items()}
            d["last_error"] = dict(self.last_error)
        return d


@dataclass
class Item:
    """One received sample: ``lane`` name, concrete ``key``, raw ``payload`` bytes, wall receive time, and what
    the receiver noted beside it (``meta``: e.g. an accepted result's outbox number, ``services.bus.outbox``)."""

    lane: str
    key: str
    payload: bytes
    t_recv: float
    order: int = 0
    meta: object = None


@dataclass
class _Lane:
    name: str
    policy: str  # "fifo" | "latest" | "keyed"
    maxlen: int
    priority: int
    stale_s: float | None = None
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
    another camera's). At most 256 keys with items waiting per lane (``latest``: ``maxlen`` keys); a key
    whose items are all taken leaves no entry. Every drop is
    counted in ``counters`` as ``dropped`` for the sample's source. ``get`` returns the oldest item of
    the highest-priority non-empty lanes (lower number = first; equal priorities in arrival order).

    A ``keyed`` lane with ``stale_s`` sheds, when ``get`` looks at it, every item that has a newer item of its key
    queued behind it and arrived more than ``stale_s`` ago (wall s): a consumer with a deadline (the matcher,
    whose estimates the fuser waits for a bounded time) takes the newest frame of a source instead of a backlog
    whose results would come too late to be used. Shed items are counted ``shed`` for their source (not
    ``dropped``: declined work, not a full queue). An item with nothing newer behind it is never shed: a
    source's newest frame is always taken.
    """

    def __init__(self, counters: Counters, source_of: Callable[[str], str]):
        self._cv = threading.Condition()
        self._lanes: dict[str, _Lane] = {}
        self._order = 0
        self.counters = counters
        self.source_of = source_of
        self.closed = False

    def add_lane(self, name: str, *, policy: str = "fifo", maxlen: int = 64, priority: int = 10,
                 stale_s: float | None = None) -> None:
        """``stale_s`` (``keyed`` lanes only; s >= 0, None: never): an item with a newer one of its key behind it is
        shed once it has waited this long (class docstring)."""
        if policy not in ("fifo", "latest", "keyed"):
            raise ValueError(f"lane {name}: policy must be fifo, latest or keyed")
        if maxlen < 1:
            raise ValueError(f"lane {name}: maxlen must be >= 1")
        if stale_s is not None and (policy != "keyed" or not stale_s >= 0):
            raise ValueError(f"lane {name}: stale_s needs a keyed lane and a value >= 0, got {policy}, {stale_s}")
        self._lanes[name] = _Lane(name, policy, int(maxlen), int(priority),
                                  None if stale_s is None else float(stale_s))

    def put(self, lane: str, key: str, payload: bytes, meta: object = None) -> None:
        """Called from Zenoh callbacks: O(1), never blocks on work. ``meta`` travels with the item."""
        src = self.source_of(key)
        self.counters.add("in", src)
        with self._cv:
            ln = self._lanes[lane]
            self._order += 1
            item = Item(lane, key, payload, time.time(), self._order, meta)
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

    def _shed_stale(self, ln: _Lane, now: float) -> None:  # under the lock
        """Shed the items of a ``stale_s`` lane that have a newer one of their key behind them and waited longer."""
        for d in ln.latest.values():
            while len(d) > 1 and now - d[0].t_recv > ln.stale_s:
                old = d.popleft()
                self.counters.add("shed", self.source_of(old.key))

    def get(self, timeout: float | None = None) -> Item | None:
        with self._cv:
            end = None if timeout is None else time.monotonic() + timeout
            while not self.closed:
                now = time.time()
                for ln in self._lanes.values():
                    if ln.stale_s is not None and ln.latest:
                        self._shed_stale(ln, now)
                full = [ln for ln in self._lanes.values() if len(ln)]
                if full:
                    top = min(ln.priority for ln in full)
                    ln = min((ln for ln in full if ln.priority == top), key=self._head_order)
                    if ln.policy == "fifo":
                        return ln.fifo.popleft()
                    if ln.policy == "keyed":
                        k = min((k for k, d in ln.latest.items() if d), key=lambda k: ln.latest[k][0].order)
                        d = ln.latest[k]
                        item = d.popleft()
                        if not d:  # an emptied source leaves no entry behind (the 257th camera is not refused)
                            del ln.latest[k]
                        return item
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

    def keys_of(self, lane: str) -> list[str]:
        """Source keys with items waiting in ``lane`` (``keyed``/``latest`` lanes)."""
        with self._cv:
            return list(self._lanes[lane].latest)

    def oldest_arrival(self, lanes) -> float | None:
        """The receive time (wall s) of the oldest item waiting in any of ``lanes``, or None when they are empty."""
        with self._cv:
            heads = []
            for name in lanes:
                ln = self._lanes[name]
                if ln.policy == "fifo":
                    if ln.fifo:
                        heads.append(ln.fifo[0].t_recv)
                elif ln.policy == "keyed":
                    heads += [d[0].t_recv for d in ln.latest.values() if d]
                else:
                    heads += [i.t_recv for i in ln.latest.values()]
            return min(heads) if heads else None

    def sizes(self) -> dict[str, int]:
        with self._cv:
            return {n: len(ln) for n, ln in self._lanes.items()}

    def close(self) -> None:
        with self._cv:
            self.closed = True
            self._cv.notify_all()
