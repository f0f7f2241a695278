"""Accepted results are never lost silently: a numbered outbox at their producer, gap recovery at the gateway.

Zenoh delivers a put only to the subscribers its routers know of at that moment. Across a router restart
there are windows where a result is accepted (the merger published it, clients of its router received it)
but never reaches the gateway: published while the producer's router was down, taken by a router that was
stopped before it forwarded it, or published after the producer's clients reconnected to a restarted router
but before the gateway's router had (its link retries every second: ``services.bus.session.CONNECT_RETRY``).
Blocking congestion control cannot help there: no link is full, there is simply no route yet.

**Producer** (whoever publishes ``results/smpl``: the merger, or the unsharded solver; :class:`ResultsOutbox`,
wired in :meth:`services.bus.service.Service.publish`): every result gets the next number ``n`` (1, 2, ...) of
its producer (the service instance id), travels with the Zenoh *attachment* ``b"<producer> <n>"`` (the payload
stays the plain ``freecap.pose_results`` frame: recordings and other readers are unchanged) and is kept in a
ring of the last :data:`RESULTS_KEPT` results (about 100 s at 10 Hz). The ring answers queries on
``keys.results_outbox(site, producer)`` with parameters ``from=A;to=B`` (one reply per kept result, same
attachment). The producer's status map (1 Hz) carries ``results_outbox = {"producer", "last", "kept_from"}``:
the heartbeat that reveals results missing at the tail (no later result to show the gap).

**Consumer** (the gateway; :class:`OutboxTracker`, pure bookkeeping, no Zenoh): per producer it records the
numbers received. A number is *missing* when a later one arrived (a gap) or the producer's heartbeat says it
was published. Missing numbers are fetched from the producer's ring at the producer's following heartbeats,
at most :data:`FETCH_MAX` a heartbeat, oldest first (a number is fetched from the heartbeat after the one, or
the gap, that revealed it: a result still in flight is not fetched); at a heartbeat after :data:`FETCH_TRIES`
fetches without it, or once the ring no longer holds it (``kept_from``), it is counted ``lost``. A fetched
result is ``recovered``; one that arrives twice (live and fetched) is a counted ``duplicate`` and kept once.
Everything counts heartbeats and numbers, never wall time. A consumer's first live result of a producer is its
baseline: what came before is not claimed, unless the consumer resumes from the marks it
kept (:meth:`OutboxTracker.marks`, :meth:`OutboxTracker.resume`: the gateway keeps them beside its results
recording, so a restarted gateway fetches what it missed while down). A heartbeat heard first sets a provisional
baseline at its ``last`` (nothing earlier claimed, nothing fetched), moved back to the first live result received
after it: a heartbeat travels on another key and can overtake the results published before it, and the live
stream of one producer comes in order, so that result and every number after it were published while the
consumer listened; those up to the heartbeat's ``last`` that have not come are missing like any other.

**A producer that ends.** A producer's heartbeats stop with it, and a restarted one is a new producer (a new
instance id): without more, the numbers missing when it stopped would stay missing for ever. When its liveliness
token ends (:meth:`OutboxTracker.token_ended`; the gateway watches ``alive/service/*/<instance>``) they are
counted ``lost_ended`` (apart from ``lost``: given up after fetches) and no longer missing; numbers its late
results or heartbeats reveal after that go the same way. Its token can also end for a while only (a link cut, a
router restarting between it and the consumer): when the token returns (:meth:`OutboxTracker.token_back`) those
numbers are missing again, ``lost_ended`` less by as many, and fetched at its next heartbeats as before. A result
counted ``lost_ended`` that arrives after all is taken and uncounted.

**Bounded.** At most :data:`MAX_PRODUCERS` producers are tracked; beyond, the least recently used (a result or a
heartbeat of it, its token ending or returning) is forgotten and its missing numbers counted ``lost``.
"""

from __future__ import annotations

import collections
import threading

from . import keys

#: Results a producer keeps for consumers to fetch (about 100 s at 10 Hz; a result is a few kB per person).
RESULTS_KEPT = 1024
#: Fetches of one missing number (at most one per producer heartbeat, 1 Hz) before it is counted lost.
FETCH_TRIES = 3
#: Numbers fetched in one query at most (the gateway's results lane holds 256).
FETCH_MAX = 128
#: Producers a consumer tracks at most (the least recently used forgotten beyond; its missing numbers counted lost).
MAX_PRODUCERS = 64
#: Numbers received remembered per producer (to recognise duplicates).
SEEN_KEPT = 4096
#: The status map field of a producer's heartbeat.
STATUS_FIELD = "results_outbox"


def mark(producer: str, n: int) -> bytes:
    """The attachment of result ``n`` of ``producer``: ``b"<producer> <n>"``."""
    return f"{producer} {int(n)}".encode()


def parse_mark(attachment: bytes | None) -> tuple[str, int] | None:
    """``(producer, n)`` of an attachment made by :func:`mark`, or None (none, or not one of ours)."""
    if not attachment:
        return None
    try:
        producer, n = attachment.decode("ascii").split(" ")
        keys._check("producer", producer)
        n = int(n)
    except (UnicodeDecodeError, ValueError):
        return None
    return (producer, n) if n >= 1 else None


def parse_range(parameters: str) -> tuple[int, int] | None:
    """``from=A;to=B`` (a query's parameters) -> ``(A, B)``, or None when malformed."""
    try:
        d = dict(p.split("=", 1) for p in str(parameters).split(";") if p)
        a, b = int(d["from"]), int(d["to"])
    except (KeyError, ValueError):
        return None
    return (a, b) if 1 <= a <= b else None


class ResultsOutbox:
    """The producer's numbered ring of accepted results (see the module docstring). Thread-safe: ``add`` runs
    on the service's worker, queries on Zenoh's threads."""

    def __init__(self, producer: str, capacity: int = RESULTS_KEPT):
        self.producer = keys._check("producer", producer)
        self._ring: collections.deque = collections.deque(maxlen=int(capacity))  # (n, payload)
        self._last = 0
        self._lock = threading.Lock()
        self.served = 0  # results sent to fetches

    def add(self, payload: bytes) -> bytes:
        """Number ``payload`` and keep it; returns the attachment to put it with (:func:`mark`)."""
        with self._lock:
            self._last += 1
            self._ring.append((self._last, payload))
            return mark(self.producer, self._last)

    def kept(self, first: int, last: int) -> list[tuple[int, bytes]]:
        """The kept results numbered ``first`` .. ``last`` (inclusive), oldest first."""
        with self._lock:
            if not self._ring:
                return []
            lo = self._ring[0][0]
            return [self._ring[n - lo] for n in range(max(first, lo), min(last, self._last) + 1)]

    def heartbeat(self) -> dict:
        """``{"producer", "last", "kept_from"}`` for the status map (:data:`STATUS_FIELD`)."""
        with self._lock:
            return {"producer": self.producer, "last": self._last,
                    "kept_from": self._ring[0][0] if self._ring else self._last + 1}

    def serve(self, session, site: str):
        """Declare the queryable answering fetches (``keys.results_outbox``); returns it (keep it)."""
        key = keys.results_outbox(site, self.producer)

        def on_query(query):
            rng = parse_range(query.parameters)
            if rng is None:
                return
            try:
                for n, payload in self.kept(*rng):
                    query.reply(key, payload, attachment=mark(self.producer, n))
                    self.served += 1
            except Exception:  # never raise into Zenoh's thread (a consumer gone mid-reply)
                pass

        return session.declare_queryable(key, on_query)


class _Producer:
    __slots__ = ("high", "seen", "order", "missing", "given_up", "ended", "parked", "provisional")

    def __init__(self):
        self.high = 0  # the highest number claimed (received, or announced by a heartbeat)
        self.seen: set[int] = set()
        self.order: collections.deque = collections.deque()  # the numbers of `seen`, oldest first
        self.missing: dict[int, int] = {}  # number -> fetches of it so far (-1: found since the last heartbeat)
        self.given_up: collections.OrderedDict[int, None] = collections.OrderedDict()  # counted lost lately
        self.ended = False  # its liveliness token ended (and has not returned)
        #: numbers missing since its token ended, counted ``lost_ended`` (missing again if the token returns)
        self.parked: collections.OrderedDict[int, None] = collections.OrderedDict()
        #: first heard by a heartbeat, no live result yet: ``high`` is the heartbeat's (module docstring)
        self.provisional = False


class OutboxTracker:
    """The consumer's bookkeeping of numbered results (see the module docstring). Not thread-safe: one worker.

    Counters: ``recovered`` (fetched results that were missing), ``lost`` (given up, or forgotten with their
    producer), ``lost_ended`` (missing when their producer's token ended), ``duplicates``.
    """

    def __init__(self, *, fetch_tries: int = FETCH_TRIES, max_producers: int = MAX_PRODUCERS):
        self.fetch_tries, self.max_producers = int(fetch_tries), int(max_producers)
        self.producers: collections.OrderedDict[str, _Producer] = collections.OrderedDict()
        self.recovered = 0
        self.lost = 0
        self.lost_ended = 0
        self.duplicates = 0

    def _get(self, producer: str, *, base: int) -> _Producer:
        """The producer's record, the most recently used from now (a new one claims from ``base + 1``); beyond
        ``max_producers`` the least recently used is forgotten, its missing numbers counted lost."""
        p = self.producers.get(producer)
        if p is not None:
            self.producers.move_to_end(producer)
            return p
        p = self.producers[producer] = _Producer()
        p.high = base
        while len(self.producers) > self.max_producers:
            _, old = self.producers.popitem(last=False)
            self.lost += len(old.missing)
        return p

    def token_ended(self, producer: str) -> None:
        """``producer``'s liveliness token ended: its missing numbers are counted ``lost_ended`` and no longer
        missing (module docstring, "A producer that ends"). A producer never seen is ignored."""
        p = self.producers.get(producer)
        if p is None or p.ended:
            return
        self.producers.move_to_end(producer)
        p.ended = True
        for k in sorted(p.missing):
            self._park(p, k)
        p.missing.clear()

    def token_back(self, producer: str) -> None:
        """``producer``'s token returned (it was cut off for a while, not stopped): what was counted
        ``lost_ended`` is missing again, fetched from its next heartbeats. No-op unless its token had ended."""
        p = self.producers.get(producer)
        if p is None or not p.ended:
            return
        self.producers.move_to_end(producer)
        p.ended = False
        for k in p.parked:
            p.missing[k] = -1  # due from its next heartbeat but one, as a newly noted gap
        self.lost_ended -= len(p.parked)
        p.parked.clear()

    def _park(self, p: _Producer, k: int) -> None:
        """Number ``k`` of an ended producer: counted ``lost_ended``, remembered (at most :data:`SEEN_KEPT`; one
        forgotten beyond it moves to ``lost``: a returning token cannot make it missing again)."""
        p.parked[k] = None
        self.lost_ended += 1
        while len(p.parked) > SEEN_KEPT:
            p.parked.popitem(last=False)
            self.lost_ended -= 1
            self.lost += 1

    def see(self, producer: str, n: int, *, fetched: bool = False, held: bool = False) -> str:
        """Result ``n`` of ``producer`` arrived, live or ``fetched`` from its outbox: ``"new"`` (take it: live),
        ``"recovered"`` (take it: fetched) or ``"duplicate"`` (drop it: taken already, or ``held``: the consumer
        holds it by other means, e.g. restored from its recording after a restart)."""
        p = self._get(producer, base=n - 1)
        if n in p.seen or held:
            if n not in p.seen:
                self._got(p, n)
            self.duplicates += 1
            return "duplicate"
        if p.provisional and not fetched:  # the first live result after a heartbeat heard first: the baseline
            p.provisional = False
            if n < p.high and not p.ended:  # (an ended producer's would be counted lost_ended at once: claimed nothing)
                high, p.high = p.high, n
                self._note(p, high)  # published after it, up to what the heartbeat announced: missing until come
                p.high = high
        self._got(p, n)
        if fetched:
            self.recovered += 1
            return "recovered"
        return "new"  # live (a number a heartbeat announced while it was in flight, too)

    def _got(self, p: _Producer, n: int) -> None:
        """Number ``n`` of ``p`` is received: remembered, no longer missing; a later one shows a gap before it."""
        p.seen.add(n)
        p.order.append(n)
        while len(p.order) > SEEN_KEPT:
            p.seen.discard(p.order.popleft())
        if n > p.high:
            self._note(p, n - 1)  # a gap: the live stream of one producer comes in order
            p.high = n
        elif p.parked.pop(n, "no") is None:
            self.lost_ended -= 1  # counted lost with its ended producer, then came after all
        elif p.missing.pop(n, None) is None and p.given_up.pop(n, "no") is None:
            self.lost -= 1  # counted lost, then came after all (a slow fetch)

    def heartbeat(self, producer: str, last: int, kept_from: int) -> None:
        """A producer's status says it published up to ``last`` and keeps ``kept_from`` .. ``last``."""
        first_heard = producer not in self.producers
        p = self._get(producer, base=last)
        p.provisional |= first_heard  # first heard here: a provisional baseline
        for k, fetches in list(p.missing.items()):
            if k < kept_from or fetches >= self.fetch_tries:
                del p.missing[k]
                self.lost += 1
                p.given_up[k] = None
                while len(p.given_up) > FETCH_MAX:
                    p.given_up.popitem(last=False)
            elif fetches < 0:
                p.missing[k] = 0  # due now
        if last > p.high:
            self._note(p, last)  # announced: fetched at the next heartbeat if still missing
            p.high = last

    def _note(self, p: _Producer, upto: int) -> None:
        """Note ``p.high + 1`` .. ``upto`` missing (an ended producer's: counted ``lost_ended`` at once); beyond
        :data:`SEEN_KEPT` missing numbers the oldest are lost at once (a gap longer than anyone keeps)."""
        first = max(p.high + 1, upto - SEEN_KEPT + 1)
        self.lost += first - (p.high + 1)
        for k in range(first, upto + 1):
            if p.ended:
                self._park(p, k)
            else:
                p.missing.setdefault(k, -1)  # one noted already keeps its fetch count
        over = len(p.missing) - SEEN_KEPT
        if over > 0:
            for k in sorted(p.missing)[:over]:
                del p.missing[k]
            self.lost += over

    def due(self, producer: str) -> list[tuple[int, int]]:
        """Ranges ``(first, last)`` of ``producer``'s missing numbers to fetch now (after its heartbeat), the
        oldest first, at most :data:`FETCH_MAX` numbers in all: those still missing at a heartbeat after the one
        (or the gap) that revealed them. The fetches are counted: call it once per heartbeat and fetch them."""
        p = self.producers.get(producer)
        if p is None:
            return []
        ns = sorted(k for k, fetches in p.missing.items() if fetches >= 0)[:FETCH_MAX]
        out: list[tuple[int, int]] = []
        for k in ns:
            p.missing[k] += 1
            if out and out[-1][1] == k - 1:
                out[-1] = (out[-1][0], k)
            else:
                out.append((k, k))
        return out

    def marks(self) -> dict[str, int]:
        """``{producer: n}`` with every number up to ``n`` received or given up (the highest claimed, less what is
        still missing or missing since its token ended): what a consumer that restarts resumes from (:meth:`resume`).
        A producer with a provisional baseline (heard by its heartbeat only) gives the heartbeat's ``last``: a
        consumer restarted then claims nothing before it, as at a first contact."""
        return {name: min(min(p.missing, default=p.high + 1), min(p.parked, default=p.high + 1)) - 1
                for name, p in self.producers.items()}

    def resume(self, producer: str, high: int) -> None:
        """Take ``producer`` up again from ``high`` (a restarted consumer's :meth:`marks`): what the producer
        announces beyond it is missing, so what was published while the consumer was down is fetched too."""
        p = self._get(keys._check("producer", producer), base=int(high))
        p.high = max(p.high, int(high))
        p.provisional = False  # the marks say what was received

    def missing(self) -> int:
        return sum(len(p.missing) for p in self.producers.values())

    def summary(self) -> dict:
        return {"producers": len(self.producers), "recovered": self.recovered, "lost": self.lost,
                "lost_ended": self.lost_ended, "duplicates": self.duplicates, "missing": self.missing()}
