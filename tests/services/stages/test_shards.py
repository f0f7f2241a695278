"""Fuser and solver shards by person over real processes: 2 fuser + 2 solver shards and the merger give
every LiDAR frame's persons exactly once, as one fuser and one solver do (the pass-through doubles carry the
recorded joints unchanged: exact answers); a shard killed mid-run loses only the frames in flight."""

from __future__ import annotations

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

SECONDS = 12.0
PERSONS = 8
FUSER_KILL_T = 4.0
SOLVER_KILL_T = 8.0
IN_FLIGHT_S = 0.5  # LiDAR time after a kill within which frames may be lost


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


@pytest.fixture(scope="module")
def sharded(tmp_path_factory):
    d = tmp_path_factory.mktemp("shards")
    truth = lk.make_recording(d / "rec", seconds=SECONDS, persons=PERSONS, cameras=(), seed=3)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    results = lk.Collector(s, keys.smpl_results("default"))
    statuses: list = []
    sub = s.declare_subscriber(keys.status("default"), lambda x: statuses.append(
        msgpack.unpackb(x.payload.to_bytes(), raw=False)))
    b = ["--hub", hub]
    procs = {f"fuser-{i}": lk.Proc(["fuser", *b, "--shard", f"{i}/2"], name=f"fuser-{i}", double=True, logdir=d)
             for i in range(2)}
    procs.update({f"solver-{i}": lk.Proc(["solver", *b, "--shard", f"{i}/2"], name=f"solver-{i}", double=True,
                                         logdir=d) for i in range(2)})
    procs["merger"] = lk.Proc(["merger", *b], name="merger", logdir=d)
    try:
        lk.wait_services(s, "default", ["fuser", "solver", "merger"], timeout=60)
        lk.wait_for(lambda: sum(st.get("service") in ("fuser", "solver") for st in statuses) >= 6, 20,
                    what="all four shards")
        gate = lk.StartGate(d)
        procs["lidar"] = lk.Proc(["lidar-ingest", *b, "--replay", str(d / "rec"), *gate.argv], name="lidar", logdir=d)
        epoch = gate.open(s, instances={"lidar-ingest": 1})
        while time.time() < epoch + FUSER_KILL_T:
            time.sleep(0.02)
        both = [st for st in statuses if st.get("service") == "fuser" and st.get("live_shards") == [0, 1]]
        procs["fuser-1"].kill9()
        while time.time() < epoch + SOLVER_KILL_T:
            time.sleep(0.02)
        procs["solver-1"].kill9()
        while time.time() < epoch + SECONDS + 1.0:
            time.sleep(0.05)
        yield {"truth": truth, "frames": results.frames(), "both": both, "statuses": list(statuses),
               "logs": {n: p.output() for n, p in procs.items()}}
    finally:
        sub.undeclare()
        for p in procs.values():
            p.stop()
        s.close()


def test_every_frame_once_with_every_person_unchanged(sharded):
    truth, frames = sharded["truth"], sharded["frames"]
    assert sharded["both"], "the fuser shards never saw each other"
    ts = [fr.t for fr in frames]
    assert len(ts) == len(set(ts)), "a LiDAR frame published twice"
    assert ts == sorted(ts), "frames out of LiDAR-time order"
    for fr in frames:
        k = int(np.argmin(np.abs(truth["t"] - fr.t)))
        assert abs(truth["t"][k] - fr.t) < 1e-9
        assert [p.person_id for p in fr.persons] == list(truth["ids"])  # complete, once each, LiDAR order
        got = np.stack([p.joints for p in fr.persons])
        np.testing.assert_allclose(got, truth["joints"][k], atol=2e-6 * max(1.0, np.abs(truth["joints"][k]).max()))


def test_a_killed_shard_loses_only_frames_in_flight(sharded):
    got = {round(fr.t, 6) for fr in sharded["frames"]}
    missing = [t for t in sharded["truth"]["t"] if round(t, 6) not in got]
    assert len(got) >= len(sharded["truth"]["t"]) - 12, sharded["logs"]["merger"]
    for t in missing:
        near_kill = any(kill - 0.05 <= t <= kill + IN_FLIGHT_S for kill in (FUSER_KILL_T, SOLVER_KILL_T))
        assert near_kill or t < 0.3, f"frame t={t:.1f} lost away from any kill (missing {missing})"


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


def test_the_merger_counts_a_late_part_once_and_never_reopens_its_frame():
    """Parts of a frame already released, or already dropped incomplete, are counted ``late`` and ignored (they
    reopened the frame, which was then dropped and counted a second time)."""
    from freecap_core.frames import LidarPersons, PersonResult, PoseResults
    from services.bus import schema
    from services.bus.inbox import Item
    from services.bus.session import BusConfig
    from services.stages.merger import MergerService

    m = MergerService(BusConfig(site="default"), timeout_s=0.05)
    out: list = []
    m.publish = lambda key, payload, source=None: out.append(schema.decode(payload))
    J = np.zeros((24, 3))

    def lidar(k):
        fr = LidarPersons("lidar0", 0.1 * k, k, np.array([1, 2]), np.zeros((2, 24, 3)), np.ones((2, 24)), None)
        m.handle(Item("lidar", keys.lidar_persons("default", "lidar0"), schema.encode(fr), time.time()))

    def part(k, pid):
        res = PoseResults(0.1 * k, k, (PersonResult(pid, J, np.zeros((24, 3)), J[0], 1.75, np.ones(23), None,
                                                    ("lidar0",), 0.0),))
        m.handle(Item("parts", keys.smpl_shard_results("default"), schema.encode(res), time.time()))

    for k in range(3):
        lidar(k)
        part(k, 1)
        part(k, 2)
    assert [fr.seq for fr in out] == [0, 1, 2] and all(len(fr.persons) == 2 for fr in out)
    part(1, 2)  # a duplicate of a released frame
    lidar(3)
    part(3, 1)
    time.sleep(0.1)
    m.tick()  # frame 3 waited past the timeout: dropped incomplete
    part(3, 2)  # its missing part, too late
    time.sleep(0.1)
    m.tick()
    assert (m.merged, m.incomplete, m.late, len(out)) == (3, 1, 2, 3)
