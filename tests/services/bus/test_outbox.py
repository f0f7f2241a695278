"""services.bus.outbox: the producer's numbered ring and the consumer's gap bookkeeping, and a service's accepted
results numbered, kept and served over real Zenoh (the gateway fetching: tests/services/gateway/test_gateway.py;
across routers: tests/services/test_multihost.py)."""

from __future__ import annotations

import sys
import threading
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import LidarPersons, PoseResults  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.outbox import FETCH_TRIES, OutboxTracker, ResultsOutbox, mark, parse_mark, parse_range  # noqa: E402
from services.bus.service import Service  # noqa: E402
from services.bus.session import BusConfig  # noqa: E402


def test_the_ring_numbers_keeps_and_forgets_the_oldest():
    ob = ResultsOutbox("123-abcdef", capacity=3)
    marks = [ob.add(b"r%d" % k) for k in range(1, 6)]
    assert [parse_mark(m) for m in marks] == [("123-abcdef", k) for k in range(1, 6)]
    assert ob.heartbeat() == {"producer": "123-abcdef", "last": 5, "kept_from": 3}
    assert ob.kept(1, 4) == [(3, b"r3"), (4, b"r4")] and ob.kept(5, 9) == [(5, b"r5")] and ob.kept(6, 9) == []


def test_marks_and_ranges_refuse_what_is_not_theirs():
    assert parse_mark(mark("p-1", 7)) == ("p-1", 7)
    for bad in (None, b"", b"p-1", b"p-1 x", b"p/1 3", b"p-1 0", b"\xff 1", b"a b c"):
        assert parse_mark(bad) is None, bad
    assert parse_range("from=3;to=9") == (3, 9)
    for bad in ("", "from=3", "from=9;to=3", "from=0;to=2", "from=a;to=2"):
        assert parse_range(bad) is None, bad


def test_a_gap_is_fetched_at_the_next_heartbeat_and_counted_recovered():
    tr = OutboxTracker()
    assert [tr.see("p", n) for n in (1, 2, 5)] == ["new"] * 3  # 3 and 4 missing
    assert tr.summary()["missing"] == 2 and tr.due("p") == []  # fetched only after the producer's heartbeat
    tr.heartbeat("p", 5, 1)
    assert tr.due("p") == [(3, 4)]
    assert tr.see("p", 4, fetched=True) == "recovered" and tr.see("p", 4) == "duplicate"
    assert tr.see("p", 3, fetched=True) == "recovered"
    assert tr.summary() == {"producers": 1, "recovered": 2, "lost": 0, "lost_ended": 0, "duplicates": 1,
                            "missing": 0}


def test_a_missing_tail_waits_one_heartbeat_more_then_is_fetched_then_given_up():
    tr = OutboxTracker()
    tr.see("p", 1)
    tr.heartbeat("p", 3, 1)  # 2 and 3 published, not received: perhaps still in flight
    assert tr.due("p") == []
    assert tr.see("p", 2) == "new"  # it was in flight
    for _ in range(FETCH_TRIES):
        tr.heartbeat("p", 3, 1)
        assert tr.due("p") == [(3, 3)]
    tr.heartbeat("p", 3, 1)  # three fetches brought nothing
    assert tr.due("p") == [] and tr.summary()["lost"] == 1 and tr.summary()["missing"] == 0
    assert tr.see("p", 3, fetched=True) == "recovered"  # a slow fetch's answer after all: not lost
    assert tr.summary()["lost"] == 0 and tr.summary()["recovered"] == 1


def test_what_the_ring_no_longer_keeps_is_lost_at_once_and_first_contact_is_the_baseline():
    tr = OutboxTracker()
    tr.heartbeat("p", 100, 60)  # first contact: nothing before it is claimed
    assert tr.summary()["missing"] == 0 and tr.see("p", 100) == "new"
    tr.see("p", 110)  # 101..109 missing
    tr.heartbeat("p", 110, 105)  # the ring keeps 105.. only
    assert tr.summary()["lost"] == 4 and tr.due("p") == [(105, 109)]
    assert OutboxTracker().see("q", 50) == "new"  # a first result is a baseline too


def test_a_heartbeat_that_overtakes_the_first_results_leaves_their_gap_found():
    """The status heartbeat travels on another key and can arrive before results published earlier: the first
    live result after it is the baseline, so a gap among those results is still fetched."""
    tr = OutboxTracker()
    tr.heartbeat("p", 8, 1)  # heard first: a provisional baseline at 8
    assert tr.summary()["missing"] == 0
    assert [tr.see("p", n) for n in (1, 2, 3, 6, 7, 8)] == ["new"] * 6  # in flight behind it; 4 and 5 never came
    assert tr.summary()["missing"] == 2 and tr.due("p") == []  # noted, not yet due
    tr.heartbeat("p", 8, 1)
    assert tr.due("p") == [(4, 5)]
    assert tr.see("p", 4, fetched=True) == "recovered" and tr.see("p", 5, fetched=True) == "recovered"
    assert tr.summary()["missing"] == 0 and tr.summary()["lost"] == 0
    later = OutboxTracker()  # a heartbeat that came first and a first live result after it: nothing claimed
    later.heartbeat("q", 8, 1)
    assert later.see("q", 9) == "new" and later.summary()["missing"] == 0
    ended = OutboxTracker()  # heard by its heartbeat, its token ended before any live result: nothing claimed
    ended.heartbeat("e", 8, 1)
    ended.token_ended("e")
    assert ended.see("e", 3) == "new" and ended.summary()["lost_ended"] == 0 and ended.summary()["missing"] == 0
    resumed = OutboxTracker()  # marks resumed are not provisional: an old result in flight claims nothing
    resumed.resume("r", 8)
    resumed.heartbeat("r", 8, 1)
    assert resumed.see("r", 7) == "new" and resumed.summary()["missing"] == 0


def test_a_gap_longer_than_anyone_keeps_is_bounded_and_counted():
    tr = OutboxTracker()
    tr.see("p", 1)
    tr.see("p", 10**15)  # a producer's number is taken as it comes: the gap costs no more than a long one
    s = tr.summary()
    assert s["missing"] + s["lost"] == 10**15 - 2 and s["missing"] <= 4096
    tr2 = OutboxTracker(max_producers=2)
    for name in ("a", "b", "c"):
        tr2.see(name, 1)
        tr2.see(name, 4)
    assert tr2.summary() == {"producers": 2, "recovered": 0, "lost": 2, "lost_ended": 0, "duplicates": 0,
                             "missing": 4}


def test_a_long_gap_is_fetched_in_parts_oldest_first():
    tr = OutboxTracker()
    tr.see("p", 1)
    tr.see("p", 302)  # 300 missing: more than one fetch takes
    tr.heartbeat("p", 302, 1)
    assert tr.due("p") == [(2, 129)]
    for n in range(2, 130):
        tr.see("p", n, fetched=True)
    tr.heartbeat("p", 302, 1)
    assert tr.due("p") == [(130, 257)]
    tr.heartbeat("p", 302, 1)  # nothing came: the same part again (its second fetch), the rest waits
    assert tr.due("p") == [(130, 257)]
    for n in range(130, 258):
        tr.see("p", n, fetched=True)
    tr.heartbeat("p", 302, 1)
    assert tr.due("p") == [(258, 301)] and tr.summary()["lost"] == 0 and tr.summary()["recovered"] == 256


class ResultsService(Service):
    """A minimal producer of accepted results: each LiDAR frame in -> an empty ``PoseResults`` on results/smpl."""

    name = "merger"

    def setup(self):
        self.lane("in", policy="fifo", maxlen=64)
        self.subscribe(keys.lidar_persons(self.site), "in")

    def handle(self, item):
        fr = self.decode(item, LidarPersons)
        if fr is not None:
            self.publish(keys.smpl_results(self.site), schema.encode(PoseResults(fr.t, fr.seq, ())))


def test_a_services_results_are_numbered_kept_and_served():
    import zenoh

    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = ResultsService(BusConfig(hub=hub))
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
    got: list = []
    sub = s.declare_subscriber(keys.smpl_results("default"), lambda smp: got.append(
        (smp.payload.to_bytes(), parse_mark(smp.attachment.to_bytes() if smp.attachment is not None else None))))
    th.start()
    try:
        lk.wait_for(lambda: svc.session is not None and svc._subs, 10, what="service up")
        pub = s.declare_publisher(keys.lidar_persons("default", "lidar0"))
        lk.wait_for(lambda: pub.matching_status.matching, 10, what="the service's subscriber")
        for seq in range(3):
            pub.put(schema.encode(LidarPersons("lidar0", 0.1 * seq, seq, np.zeros(0, np.int64),
                                               np.zeros((0, 24, 3)), np.zeros((0, 24)), np.zeros((0, 3)))))
        lk.wait_for(lambda: len(got) == 3, 10, what="three results")
        assert [m for _, m in got] == [(svc.instance, n) for n in (1, 2, 3)]
        replies: list = []
        done = threading.Event()
        s.get(f"{keys.results_outbox('default', svc.instance)}?from=2;to=9", zenoh.handlers.Callback(
            lambda r: replies.append((r.ok.payload.to_bytes(), parse_mark(r.ok.attachment.to_bytes())))
            if r.ok is not None else None, done.set), consolidation=zenoh.ConsolidationMode.NONE, timeout=10.0)
        assert done.wait(15)
        assert replies == got[1:]  # the kept results, byte for byte, with their numbers
        st = lk.wait_for(lambda: (x := lk.latest_status(s, "default", "merger"))["results_outbox"]["last"] == 3 and x,
                         10, what="the heartbeat")
        assert st["results_outbox"] == {"producer": svc.instance, "last": 3, "kept_from": 1}
    finally:
        sub.undeclare()
        svc.stop()
        th.join(10)
        s.close()


def test_marks_resume_a_restarted_consumer_without_forgetting_what_was_missing():
    tr = OutboxTracker()
    for n in (1, 2, 5):
        tr.see("p", n)
    assert tr.marks() == {"p": 2}  # 3 and 4 still missing: a restart must claim them again
    again = OutboxTracker()
    again.resume("p", 2)
    again.heartbeat("p", 7, 1)  # published 3..7 meanwhile
    again.heartbeat("p", 7, 1)
    assert again.due("p") == [(3, 7)]


def test_a_producer_whose_token_ends_has_its_missing_numbers_counted_lost_ended_and_cleared():
    tr = OutboxTracker()
    for n in (1, 2, 5):
        tr.see("old", n)  # 3 and 4 missing, then the producer stops before any heartbeat fetched them
    assert tr.missing() == 2
    tr.token_ended("old")
    assert tr.summary()["missing"] == 0 and tr.summary()["lost_ended"] == 2 and tr.summary()["lost"] == 0
    tr.see("old", 7)  # one in flight when it stopped: taken, and the number it skipped is lost with it
    assert tr.missing() == 0 and tr.lost_ended == 3
    tr.see("old", 4)  # late after all: taken and uncounted
    assert tr.lost_ended == 2
    tr.see("new", 1)  # the restarted producer: a new instance id, its own numbering
    tr.heartbeat("new", 1, 1)
    assert tr.summary() == {"producers": 2, "recovered": 0, "lost": 0, "lost_ended": 2, "duplicates": 0,
                            "missing": 0}
    tr.token_ended("never-seen")  # ignored
    assert tr.summary()["producers"] == 2


def test_a_token_that_returns_makes_its_numbers_missing_again_and_they_are_fetched():
    tr = OutboxTracker()
    for n in (1, 4):
        tr.see("p", n)
    tr.token_ended("p")  # a link cut: the token ends for a while
    tr.heartbeat("p", 6, 1)  # a heartbeat that was in flight: 5, 6 announced while it is away
    assert tr.missing() == 0 and tr.lost_ended == 4 and tr.marks() == {"p": 1}
    tr.token_back("p")
    assert tr.lost_ended == 0 and tr.missing() == 4
    tr.heartbeat("p", 6, 1)
    assert tr.due("p") == [(2, 3), (5, 6)]


def test_a_full_table_forgets_the_least_recently_used_producer():
    tr = OutboxTracker(max_producers=2)
    tr.see("a", 1)
    tr.see("a", 3)  # 2 missing
    tr.see("b", 1)
    tr.heartbeat("a", 3, 1)  # a is used again: b is now the least recently used
    tr.see("c", 1)
    assert list(tr.producers) == ["a", "c"] and tr.missing() == 1 and tr.lost == 0
    tr.see("d", 1)  # now a is the least recently used: forgotten, its missing number lost
    assert list(tr.producers) == ["c", "d"] and tr.missing() == 0 and tr.lost == 1
