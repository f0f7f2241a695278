"""services.bus.outbox: the producer's numbered ring and the consumer's gap bookkeeping (no Zenoh here; the
gateway fetching over real Zenoh: tests/services/gateway/test_gateway.py, across routers:
tests/services/test_multihost.py)."""

from __future__ import annotations

from services.bus.outbox import FETCH_TRIES, OutboxTracker, ResultsOutbox, mark, parse_mark, parse_range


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
    assert tr.summary() == {"producers": 1, "recovered": 2, "lost": 0, "duplicates": 1, "missing": 0}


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
    assert tr2.summary() == {"producers": 2, "recovered": 0, "lost": 2, "duplicates": 0, "missing": 4}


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
