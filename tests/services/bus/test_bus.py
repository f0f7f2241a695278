"""services.bus (session, inbox, service): bounded inboxes, hub/peer sessions, liveliness, the thin-service base over real Zenoh."""

from __future__ import annotations

import logging
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import LidarPersons  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.inbox import Counters, Inbox
from services.bus.service import LIDAR_TIME_BASE, RateLimitedLog, Service, lidar_time_base, source_of_key
from services.bus.session import BusConfig, declare_alive, open_session, parse_alive


def _persons(rng, t, seq, n=2):
    j = rng.normal(size=(n, 24, 3))
    return LidarPersons("lidar0", t, seq, np.arange(n) + 1, j, np.ones((n, 24)), j.mean(1))


def test_fifo_lane_keeps_newest_and_counts_drops():
    c = Counters()
    box = Inbox(c, source_of_key)
    box.add_lane("lidar", policy="fifo", maxlen=3)
    key = keys.lidar_persons("default", "lidar0")
    for i in range(5):
        box.put("lidar", key, bytes([i]))
    got = [box.get(timeout=0).payload for _ in range(3)]
    assert got == [b"\x02", b"\x03", b"\x04"]  # the two oldest were dropped
    assert box.get(timeout=0) is None
    assert c.get("dropped", "lidar/lidar0") == 2 and c.get("in", "lidar/lidar0") == 5


def test_a_source_forgotten_into_a_total_keeps_its_counts():
    # a camera that left: its own counts go (its id came from outside), what it sent and had dropped stays counted
    c = Counters()
    c.add("in", "camera/cam0", 5)
    c.add("dropped", "camera/cam0", 2)
    c.add("in", "camera/cam1", 3)
    c.forget("camera/cam0", into="camera/(left)")
    c.forget("camera/cam1")
    snap = c.snapshot()
    assert "camera/cam0" not in snap["in"] and "camera/cam1" not in snap["in"]
    assert c.get("in", "camera/(left)") == 5 and c.get("dropped", "camera/(left)") == 2
    assert c.sources() == {"camera/(left)"}


def test_oldest_arrival_is_the_head_of_the_named_lanes():
    box = Inbox(Counters(), source_of_key)
    box.add_lane("estimate", policy="fifo", maxlen=8)
    box.add_lane("keypoints", policy="keyed", maxlen=8)
    box.add_lane("lidar", policy="fifo", maxlen=8, priority=-1)
    assert box.oldest_arrival(("estimate", "keypoints")) is None
    box.put("lidar", keys.lidar_persons("default", "lidar0"), b"L")
    assert box.oldest_arrival(("estimate", "keypoints")) is None  # other lanes do not count
    box.put("keypoints", keys.camera_keypoints("default", "cam0"), b"k0")
    box.put("estimate", keys.camera_estimate("default", "cam0"), b"e0")
    first = box.oldest_arrival(("estimate", "keypoints"))
    assert first is not None and first <= box.oldest_arrival(("estimate",))
    assert box.get(timeout=0).payload == b"L"
    assert box.get(timeout=0).payload == b"k0"  # the oldest camera item gone: the next one's arrival
    assert box.oldest_arrival(("estimate", "keypoints")) == box.oldest_arrival(("estimate",)) >= first
    box.get(timeout=0)
    assert box.oldest_arrival(("estimate", "keypoints")) is None


def test_latest_lane_is_latest_wins_per_source_and_priorities_order_lanes():
    c = Counters()
    box = Inbox(c, source_of_key)
    box.add_lane("lidar", policy="fifo", maxlen=8, priority=0)
    box.add_lane("camera", policy="latest", maxlen=8, priority=1)
    k0, k1 = keys.camera_keypoints("default", "cam0"), keys.camera_keypoints("default", "cam1")
    for i in range(3):
        box.put("camera", k0, b"c0-%d" % i)
    box.put("camera", k1, b"c1-0")
    box.put("lidar", keys.lidar_persons("default", "lidar0"), b"L")
    assert box.get(timeout=0).payload == b"L"  # higher-priority lane first, though it arrived last
    assert [box.get(timeout=0).payload for _ in range(2)] == [b"c0-2", b"c1-0"]
    assert c.get("dropped", "camera/cam0") == 2 and c.get("dropped", "camera/cam1") == 0


def test_keyed_lane_with_stale_s_sheds_a_backlog_for_the_newest_frame_of_each_key():
    # a matcher that fell behind: a camera's older frames with a newer one queued are shed (counted `shed`, not
    # `dropped`), its newest is taken; a camera with one frame queued keeps it however long it waited
    c = Counters()
    box = Inbox(c, source_of_key)
    box.add_lane("camera", policy="keyed", maxlen=4, stale_s=0.0)
    k0, k1 = keys.camera_keypoints("default", "cam0"), keys.camera_keypoints("default", "cam1")
    for i in range(3):
        box.put("camera", k0, b"c0-%d" % i)
    box.put("camera", k1, b"c1-0")
    time.sleep(0.01)
    assert [box.get(timeout=0).payload for _ in range(2)] == [b"c0-2", b"c1-0"]
    assert box.get(timeout=0) is None
    assert c.get("shed", "camera/cam0") == 2 and c.get("dropped", "camera/cam0") == 0
    assert c.get("shed", "camera/cam1") == 0
    # a longer stale_s keeps a backlog younger than it, in order
    box.add_lane("slow", policy="keyed", maxlen=4, stale_s=60.0)
    for i in range(3):
        box.put("slow", k0, b"s-%d" % i)
    assert [box.get(timeout=0).payload for _ in range(3)] == [b"s-0", b"s-1", b"s-2"]
    with pytest.raises(ValueError, match="stale_s"):
        box.add_lane("bad", policy="fifo", stale_s=0.0)


def test_rate_limited_log_suppresses_floods(caplog):
    rl = RateLimitedLog(logging.getLogger("t.rl"), period_s=10.0)
    with caplog.at_level(logging.WARNING, logger="t.rl"):
        logged = [rl.warning("bad:x", "bad %d", i) for i in range(100)]
    assert sum(logged) == 1 and len(caplog.records) == 1


def test_hub_then_peer_sessions_exchange_and_liveliness_tracks_instances():
    hub = lk.hub_endpoint()
    a = open_session(BusConfig(hub=hub))  # takes the hub endpoint
    b = open_session(BusConfig(hub=hub))  # port in use: listens elsewhere and joins the hub
    try:
        got, alive = [], []
        sub = a.declare_subscriber("freecap/default/fused/joints", lambda s: got.append(s.payload.to_bytes()))
        lsub = a.liveliness().declare_subscriber(keys.alive("default", "*", "*", "*"),
                                                 lambda s: alive.append((parse_alive(str(s.key_expr)), str(s.kind))),
                                                 history=True)
        time.sleep(0.3)
        b.put("freecap/default/fused/joints", b"x")
        tok = declare_alive(b, "default", "camera", "cam7", "123-abc")
        lk.wait_for(lambda: got and alive, 5, what="sample and token")
        assert got == [b"x"]
        assert alive[0] == (("camera", "cam7", "123-abc"), "SampleKind.PUT")
        tok.undeclare()
        lk.wait_for(lambda: len(alive) == 2, 5, what="token delete")
        assert alive[1][1] == "SampleKind.DELETE"
        del sub, lsub
    finally:
        b.close()
        a.close()


class EchoService(Service):
    """A minimal service for the base-class test: LiDAR persons in -> the same frame out on fused/joints."""

    name = "echo"

    def setup(self):
        self.lane("in", policy="fifo", maxlen=64)
        self.subscribe(keys.lidar_persons(self.site), "in")

    def handle(self, item):
        fr = self.decode(item, LidarPersons)
        if fr is not None:
            self.publish(keys.fused_joints(self.site), schema.encode(fr))


def test_service_base_drops_and_counts_bad_frames_and_keeps_serving():
    rng = np.random.default_rng(0)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    svc = EchoService(BusConfig(hub=hub))
    th = threading.Thread(target=svc.run, kwargs={"install_signals": False}, daemon=True)
    th.start()
    try:
        out = lk.Collector(s, keys.fused_joints("default"))
        lk.wait_for(lambda: svc.session is not None and svc._subs, 10, what="service up")
        time.sleep(0.3)
        key = keys.lidar_persons("default", "lidar0")
        good = _persons(rng, 1.0, 1)
        d = schema.frame_to_dict(good)
        bad_version = dict(d, v=[9, 0])
        import msgpack

        for payload in (b"\xc1garbage", msgpack.packb(bad_version), schema.encode(good).replace(b"lidar0", b"lidar1"),
                        msgpack.packb({**d, "joints": {"nd": "<f4", "shape": [2, 24, 3], "data": b"\x00" * 7}})):
            s.put(key, payload)
        nan = _persons(rng, 2.0, 2)
        dn = schema.frame_to_dict(nan)
        arr = np.full((2, 24, 3), np.inf, np.float32)  # inf joints (NaN = a joint not given, valid since 1.1)
        dn["joints"] = schema.encode_array(arr)
        s.put(key, msgpack.packb(dn))
        s.put(key, schema.encode(good))
        lk.wait_for(lambda: len(out) >= 1, 10, what="the good frame")
        time.sleep(0.2)
        assert len(out) == 1  # only the valid frame came out, unchanged (float32 on the wire)
        np.testing.assert_allclose(out.frames()[0].joints, good.joints, atol=1e-6)
        st = lk.latest_status(s, "default", "echo")
        assert st["counters"]["bad"]["lidar/lidar0"] == 5  # garbage, version, sensor mismatch, size, inf
        assert st["counters"]["in"]["lidar/lidar0"] == 6 and st["counters"]["out"]["fused"] == 1
        assert th.is_alive()
    finally:
        svc.stop()
        th.join(10)
        s.close()
    assert not th.is_alive()


def test_bus_config_rejects_bad_values():
    with pytest.raises(ValueError, match="site"):
        BusConfig(site="bad site")
    with pytest.raises(ValueError, match="tcp/HOST:PORT"):
        BusConfig(connect=("localhost",))


def test_connect_joins_a_zenoh_router_as_clients(tmp_path):
    import json

    import zenoh

    from services.bus.secrets import ensure_secret
    from services.bus.session import free_port

    port = free_port()
    sec = ensure_secret("default", tmp_path / "secret")
    conf = Path(__file__).resolve().parents[3] / "deploy" / "zenoh-router.json5"
    text = conf.read_text().replace("tls/0.0.0.0:7447", f"tls/127.0.0.1:{port}").replace("/etc/freecap/secret", str(sec.path))
    router = zenoh.open(zenoh.Config.from_json5(json.dumps(json.loads(
        "\n".join(ln for ln in text.splitlines() if not ln.startswith("//"))))))  # deploy/'s router, a free port
    try:
        ep = f"tls/127.0.0.1:{port}"
        a = open_session(BusConfig(connect=(ep,), user="solver", secret=str(sec.path)))
        b = open_session(BusConfig(connect=(ep,), user="gateway", secret=str(sec.path)))
        got = []
        sub = b.declare_subscriber("freecap/default/results/smpl", lambda s: got.append(s.payload.to_bytes()))
        time.sleep(0.3)
        a.put("freecap/default/results/smpl", b"via router")
        lk.wait_for(lambda: got, 5, what="a sample through the router")
        assert got == [b"via router"]
        del sub
        a.close()
        b.close()
    finally:
        router.close()


def test_keyed_lane_bounds_each_source_separately():
    c = Counters()
    box = Inbox(c, source_of_key)
    box.add_lane("camera", policy="keyed", maxlen=2)
    k0, k1 = keys.camera_keypoints("default", "cam0"), keys.camera_keypoints("default", "cam1")
    for i in range(4):
        box.put("camera", k0, b"a%d" % i)
    box.put("camera", k1, b"b0")
    # cam0 keeps its 2 newest (a2, a3), cam1 loses nothing; served in arrival order across cameras
    assert [box.get(timeout=0).payload for _ in range(3)] == [b"a2", b"a3", b"b0"]
    assert c.get("dropped", "camera/cam0") == 2 and c.get("dropped", "camera/cam1") == 0


def test_the_lidar_time_base_is_a_declared_status_field_whoever_declares_it():
    tb = {"epoch_wall": 1700000000.5, "t0": 2.0}
    assert LIDAR_TIME_BASE == "lidar_time_base"
    assert lidar_time_base({"service": "lidar-live", LIDAR_TIME_BASE: tb}) == (1700000000.5, 2.0)
    assert lidar_time_base({"service": "lidar-ingest", LIDAR_TIME_BASE: tb, "stopped": True}) is None
    assert lidar_time_base({"service": "camera-ingest", "time_base": tb}) is None  # pacing, not the LiDAR clock
    assert lidar_time_base({"service": "lidar-ingest", LIDAR_TIME_BASE: "garbage"}) is None
