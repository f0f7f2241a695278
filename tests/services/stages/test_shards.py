"""Fuser and solver shards by person over real processes: 2 fuser + 2 solver shards and the merger give
every LiDAR frame's persons exactly once, as one fuser and one solver do (the pass-through doubles carry the
LiDAR joints unchanged: exact answers); every stage counts the LiDAR seq numbers it never received; a burst
the shards cannot keep up with is shed by seq, each shard answering what it shed, so the merger finishes
every frame by counted answers (no timeout); a shard killed mid-run loses only the frames in flight.

The test publishes the LiDAR frames itself and waits for conditions (results, statuses), never for a time."""

from __future__ import annotations

import contextlib
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.shards import ShardSet, owner_of  # noqa: E402

PERSONS = 8


def test_rendezvous_owner_is_stable_and_moves_only_the_leavers_tracks():
    ids = range(1, 201)
    three = {t: owner_of(t, (0, 1, 2)) for t in ids}
    assert set(three.values()) == {0, 1, 2}
    assert all(40 <= list(three.values()).count(s) <= 95 for s in (0, 1, 2))  # roughly even
    two = {t: owner_of(t, (0, 2)) for t in ids}
    assert all(two[t] == three[t] for t in ids if three[t] != 1)  # only shard 1's tracks moved
    assert {t: owner_of(t, (2, 0, 1)) for t in ids} == three  # order of the live set does not matter


def test_shard_set_follows_liveliness():
    s0, s1 = ShardSet("fuser", 0, 2), ShardSet("fuser", 1, 2)
    ids = np.arange(1, 50)
    assert s0.mine(ids).all()  # alone: owns everyone (never no one)
    for s in (s0, s1):
        s.on_alive(keys.alive("default", "shard", "fuser-0", "a"), True)
        s.on_alive(keys.alive("default", "shard", "fuser-1", "b"), True)
        s.on_alive(keys.alive("default", "shard", "solver-1", "c"), True)  # another stage: ignored
    m0, m1 = s0.mine(ids), s1.mine(ids)
    assert not (m0 & m1).any() and (m0 | m1).all() and m0.any() and m1.any()
    s0.on_alive(keys.alive("default", "shard", "fuser-1", "b"), False)
    assert s0.mine(ids).all()


def test_the_real_fuser_and_solver_split_by_person_give_the_whole_frames_persons():
    """The real core on 6 people, LiDAR only: two shards' persons match one process's (people are
    independent once matched; the damped solve's joint stopping test moves them by well under a millimetre)."""
    from freecap_core.frames import LidarPersons
    from freecap_core.fusion import Fuser
    from freecap_core.smpl_solver import SmplSolver
    from services.stages.fuser import lidar_subset

    t = np.arange(0.0, 2.0, 0.1)
    J = lk.person_joints(t, 6, seed=2)
    ids = np.arange(1, 7)
    whole, parts = (Fuser(), SmplSolver()), [(Fuser(), SmplSolver()) for _ in range(2)]
    for k, tk in enumerate(t):
        fr = LidarPersons("lidar0", tk, k, ids, J[k], np.ones((6, 24)), J[k].mean(axis=1))
        ref = whole[1].process(whole[0].process(fr))
        got = {}
        for s, (f, sv) in enumerate(parts):
            mask = np.array([owner_of(int(i), (0, 1)) == s for i in ids])
            got.update({p.person_id: p for p in sv.process(f.process(lidar_subset(fr, mask))).persons})
        assert sorted(got) == [p.person_id for p in ref.persons]
        for p in ref.persons:
            np.testing.assert_allclose(got[p.person_id].joints, p.joints, atol=1e-3)
            np.testing.assert_allclose(got[p.person_id].theta, p.theta, atol=1e-2)


def test_the_merger_finishes_frames_by_counted_answers_never_by_a_clock():
    """A frame is published once complete, dropped (``shed``/``incomplete``) once every live (fuser, solver)
    pair has answered it or a later frame; a frame some pair has not answered waits, however long; a part of a
    frame already finished is counted ``late`` and ignored."""
    from freecap_core.frames import LidarPersons, PersonResult, PoseResults
    from services.bus import schema
    from services.bus.inbox import Item
    from services.bus.session import BusConfig
    from services.bus.shards import ShardAnswer, encode_answer
    from services.stages.merger import MergerService

    m = MergerService(BusConfig(site="default"))
    out: list = []
    m.publish = lambda key, payload, source=None: out.append(schema.decode(payload))
    for ident in ("fuser-0", "fuser-1", "solver-0"):
        m.stages.on_alive(keys.alive("default", "shard", ident, "x"), True)
    J = np.zeros((24, 3))

    def lidar(k):
        fr = LidarPersons("lidar0", 0.1 * k, k, np.array([1, 2]), np.zeros((2, 24, 3)), np.ones((2, 24)), None)
        m.handle(Item("lidar", keys.lidar_persons("default", "lidar0"), schema.encode(fr), time.time()))

    def answer(k, fuser, pids, shed=False):
        res = PoseResults(0.1 * k, k, tuple(PersonResult(pid, J, np.zeros((24, 3)), J[0], 1.75, np.ones(23))
                                            for pid in pids))
        payload = encode_answer(res, ShardAnswer(fuser, "solver-0", shed))
        m.handle(Item("parts", keys.smpl_shard_results("default"), payload, time.time()))

    for k in range(3):
        lidar(k)
        answer(k, "fuser-0", [1])
        answer(k, "fuser-1", [2])
    lidar(3)
    answer(3, "fuser-0", [], shed=True)
    answer(3, "fuser-1", [2])  # every pair answered, person 1 shed: dropped at once, counted shed
    lidar(4)
    answer(4, "fuser-0", [1])
    time.sleep(0.05)
    m.tick()
    assert [fr.seq for fr in out] == [0, 1, 2] and m.frames  # frame 4 waits for fuser-1's answer: no clock
    lidar(5)
    answer(5, "fuser-0", [1])
    answer(5, "fuser-1", [2])  # fuser-1 answered a later frame: frame 4 is finished, incomplete
    answer(4, "fuser-1", [2])  # too late
    m.stages.on_alive(keys.alive("default", "shard", "fuser-1", "x"), False)
    lidar(6)
    answer(6, "fuser-0", [1])  # the only live pair answered, person 2 (of the shard that left) missing
    assert [fr.seq for fr in out] == [0, 1, 2, 5] and all(len(fr.persons) == 2 for fr in out)
    assert (m.merged, m.shed, m.incomplete, m.late, len(m.frames)) == (4, 1, 2, 1, 0)
    assert m.status_extra()["results_seq_gaps"] == 2


BURST = 14  # LiDAR frames published at once: more than the thinner's backlog (12), fewer than the queue (16)
GAP = (6, 9)  # seqs 6, 7, 8 never published
AFTER_KILL = 6  # frames published one at a time after each kill
LOST_PER_KILL = 2  # frames in flight when a shard is killed (one at a time: the one put, and the next at most)
CALM_MAX = 20  # frames one at a time after the burst, at most, until no fuser thins (so the kills lose only in flight)


@pytest.fixture(scope="module")
def answered(tmp_path_factory):
    """2 fuser + 2 solver shards (doubles) and the merger; the test publishes the LiDAR frames itself:
    seqs 0-11 one at a time without 6-8; a burst of :data:`BURST` while the fusers are stopped (SIGSTOP), so
    both find it queued when they resume; then :data:`AFTER_KILL` frames one at a time after fuser-1 is
    killed (-9), and as many after solver-1 is."""
    import os
    import signal

    from freecap_core.frames import LidarPersons
    from services.bus import schema

    d = tmp_path_factory.mktemp("answers")
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    results = lk.Collector(s, keys.smpl_results("default"))
    status: dict = {}
    sub = s.declare_subscriber(keys.status("default"), lambda x: status.__setitem__(
        str(x.key_expr), msgpack.unpackb(x.payload.to_bytes(), raw=False)))
    b = ["--hub", hub]
    procs = {f"fuser-{i}": lk.Proc(["fuser", *b, "--shard", f"{i}/2", "--recover-frames", "2"], name=f"fuser-{i}",
                                   double=True, logdir=d) for i in range(2)}
    procs.update({f"solver-{i}": lk.Proc(["solver", *b, "--shard", f"{i}/2"], name=f"solver-{i}", double=True,
                                         logdir=d) for i in range(2)})
    procs["merger"] = lk.Proc(["merger", *b], name="merger", logdir=d)
    ids = np.arange(1, PERSONS + 1)
    n_frames = 12 + BURST + CALM_MAX + 2 * AFTER_KILL
    J = lk.person_joints(0.1 * np.arange(n_frames), PERSONS, seed=5)
    sent: list[int] = []

    def of(service):
        return [st for st in list(status.values()) if st.get("service") == service and st["pid"] in alive_pids()]

    def alive_pids():
        return {p.pid for p in procs.values() if p.alive()}

    def put(seq):
        fr = LidarPersons("lidar0", 0.1 * seq, seq, ids, J[seq], np.ones((PERSONS, 24)), J[seq].mean(axis=1))
        s.put(keys.lidar_persons("default", "lidar0"), schema.encode(fr))
        sent.append(seq)

    def finished():
        m = of("merger")
        return m[0]["merged"] + m[0]["shed"] + m[0]["incomplete"] + m[0]["overflow"] if m else -1

    def published(seq):
        return any(fr.seq == seq for fr in results.frames())

    def fresh_statuses():
        since = time.time()  # every stage's next status counts all the frames so far
        lk.wait_for(lambda: all(st["t_wall"] > since for st in of("fuser") + of("solver") + of("merger")), 60,
                    what="fresh statuses")

    def one_at_a_time(seqs):
        for k in seqs:
            put(k)  # published, or (in flight at a kill) finished at the merger, counted
            lk.wait_for(lambda k=k: published(k) or finished() >= len(sent), 60, what=f"frame {k} finished")

    try:
        lk.wait_services(s, "default", ["fuser", "solver", "merger"], timeout=60)
        lk.wait_for(lambda: len(of("fuser")) == 2 and all(st.get("live_shards") == [0, 1] for st in of("fuser"))
                    and len(of("solver")) == 2 and all(st.get("live_shards") == [0, 1] for st in of("solver")),
                    60, what="the shards seeing each other")
        paced = [k for k in range(12) if not GAP[0] <= k < GAP[1]]
        one_at_a_time(paced)
        lk.wait_for(lambda: finished() == len(sent), 60, what="the merger's status after the paced frames")
        fresh_statuses()
        after_paced = {"merger": of("merger")[0], "fuser": of("fuser"), "solver": of("solver")}
        for name in ("fuser-0", "fuser-1"):
            os.kill(procs[name].pid, signal.SIGSTOP)
        burst = range(12, 12 + BURST)
        try:
            for k in burst:
                put(k)
        finally:
            for name in ("fuser-0", "fuser-1"):
                os.kill(procs[name].pid, signal.SIGCONT)
        lk.wait_for(lambda: finished() == len(sent) and of("merger")[0]["waiting"] == 0, 60,
                    what="every frame of the burst finished at the merger")
        fresh_statuses()
        after_burst = {"merger": of("merger")[0], "fuser": of("fuser"), "solver": of("solver")}
        # calm frames until no fuser or solver shard thins (its level comes down after calm frames, a count): a frame
        # lost after a kill is then one in flight, not one thinned
        nxt = 12 + BURST
        while any(st.get("thin_level") for st in of("fuser") + of("solver")):
            assert nxt < 12 + BURST + CALM_MAX, f"still thinning after {CALM_MAX} calm frames: {of('fuser')}"
            one_at_a_time([nxt])
            nxt += 1
            fresh_statuses()
        kills = {}
        for name, first in (("fuser-1", nxt), ("solver-1", nxt + AFTER_KILL)):
            procs[name].kill9()
            one_at_a_time(range(first, first + AFTER_KILL))
            kills[name] = list(range(first, first + AFTER_KILL))
        lk.wait_for(lambda: finished() == len(sent) and of("merger")[0]["waiting"] == 0, 60,
                    what="every frame finished at the merger")
        fresh_statuses()
        yield {"results": results.frames(), "paced": paced, "burst": list(burst), "kills": kills, "sent": sent,
               "after_paced": after_paced, "after_burst": after_burst, "merger": of("merger")[0], "J": J, "ids": ids,
               "logs": {n: p.output() for n, p in procs.items()}}
    finally:
        sub.undeclare()
        for p in procs.values():
            if p.alive():
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGCONT)
            p.stop()
        s.close()


def test_every_published_frame_once_with_every_person_unchanged(answered):
    seqs = [fr.seq for fr in answered["results"]]
    assert len(seqs) == len(set(seqs)), "a LiDAR frame published twice"
    assert seqs == sorted(seqs), "frames out of LiDAR order"
    for fr in answered["results"]:
        assert [p.person_id for p in fr.persons] == list(answered["ids"])  # complete, once each, LiDAR order
        np.testing.assert_allclose(np.stack([p.joints for p in fr.persons]), answered["J"][fr.seq], atol=1e-5)


def test_every_stage_counts_the_lidar_seq_gap(answered):
    a = answered["after_paced"]
    assert [st["lidar_seq_gaps"] for st in a["fuser"]] == [{"lidar0": 3}] * 2
    assert [st["lidar_seq_gaps"] for st in a["solver"]] == [{"fuser-0": 3, "fuser-1": 3}] * 2
    assert a["merger"]["lidar_seq_gaps"] == {"lidar0": 3} and a["merger"]["results_seq_gaps"] == 3
    assert sorted(fr.seq for fr in answered["results"] if fr.seq < 12) == answered["paced"]


def test_a_burst_is_shed_by_seq_and_every_frame_finishes_without_a_timeout(answered):
    """The shards thin the burst by seq (each answers what it sheds), so the merger finishes every frame by
    counted answers: each is published complete or dropped as shed, none incomplete (nothing accepted lost)."""
    m, fusers = answered["after_burst"]["merger"], answered["after_burst"]["fuser"]
    assert m["incomplete"] == 0 and m["overflow"] == 0 and m["late"] == 0, answered["logs"]["merger"]
    shed = [st["lidar_frames_shed"] for st in fusers]
    # how far each shard's backlog climbs depends on how the resumed bus delivers the burst (a shard that keeps
    # up sheds nothing): at least one sheds
    assert max(shed) > 0, fusers
    out = [fr.seq for fr in answered["results"] if fr.seq in answered["burst"]]
    assert m["shed"] > 0 and len(out) + m["shed"] == BURST
    # the shards shed the same seqs (freecap_core.shedding.keeps_seq): the frames lost are not their sum (the
    # solver shards thin by the same rule when their own backlog climbs)
    every = shed + [st.get("lidar_frames_shed", 0) for st in answered["after_burst"]["solver"]]
    assert m["shed"] <= sum(every) and (min(shed) == 0 or m["shed"] < sum(every)), (m, every)
    assert all(st["lidar_seq_gaps"] == {"lidar0": 3} for st in fusers)  # shed frames are no gap downstream


def test_a_killed_shard_loses_only_the_frames_in_flight_and_nothing_waits(answered):
    m, got = answered["merger"], {fr.seq for fr in answered["results"]}
    assert len(answered["sent"]) == m["merged"] + m["shed"] + m["incomplete"] and m["waiting"] == 0
    assert m["overflow"] == 0
    for name, seqs in answered["kills"].items():
        lost = [k for k in seqs if k not in got]
        assert len(lost) <= LOST_PER_KILL and set(seqs[LOST_PER_KILL:]) <= got, (name, lost)
