"""The gateway app in-process (TestClient runs its lifespan) against a real Zenoh session on loopback."""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import msgpack
import numpy as np
from fastapi import APIRouter
from fastapi.testclient import TestClient

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
import livekit as lk  # noqa: E402

from freecap_core.frames import CameraEstimate, PersonResult, PoseResults  # noqa: E402
from services.bus import keys, schema  # noqa: E402
from services.bus.outbox import ResultsOutbox, mark  # noqa: E402
from services.bus.session import BusConfig, declare_alive  # noqa: E402
from services.gateway.app import GatewayConfig, create_app  # noqa: E402


def _results(rng, t, seq, ids):
    persons = tuple(PersonResult(int(i), rng.normal(size=(24, 3)), rng.normal(0, 0.3, size=(24, 3)),
                                 rng.normal(size=3), 1.7, np.ones(23), None, ("lidar0", "cam0"), 0.01) for i in ids)
    return PoseResults(t, seq, persons)


def _gateway(hub):
    extra = APIRouter()

    @extra.get("/extra-ping")
    def ping():
        return {"pong": True}

    return create_app(GatewayConfig(bus=BusConfig(hub=hub)), extra_routers=[extra])


def test_rest_endpoints_serve_what_was_published():
    rng = np.random.default_rng(3)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(_gateway(hub), base_url="http://127.0.0.1") as client:
            assert client.get("/health").json()["ok"] is True
            assert client.get("/poses/latest").json()["persons"] == []
            time.sleep(0.3)
            # time base as the LiDAR ingestor publishes it: LiDAR t maps to wall epoch + t
            epoch = time.time() - 5.0
            s.put(keys.status("default", "lidar-ingest", "1-a"), msgpack.packb(
                {"service": "lidar-ingest", "lidar_time_base": {"epoch_wall": epoch, "t0": 0.0}, "counters": {}}))
            R = np.array([[1.0, 0, 0], [0, 0, -1], [0, 1, 0]])
            est = CameraEstimate("cam0", 4.9, 5.0, 7, np.array([[3, 0]]), np.array([0.8]), np.array([0]), R,
                                 np.array([0.0, 1.0, 2.0]), np.eye(3) * 800 + np.diag([0, 0, -799]), (640, 480), 0.1,
                                 2.5, 30, "ok")
            s.put(keys.camera_estimate("default", "cam0"), schema.encode(est))
            # a camera whose clock the matcher's offset search cannot reach (issue 20)
            far = CameraEstimate("cam1", 4.9, 4.9, 3, np.zeros((0, 2), np.int64), np.zeros(0), np.zeros(0, np.int64),
                                 None, None, np.eye(3), (640, 480), status="clock_out_of_range",
                                 clock_residual_s=-5.02, clock_residual_sigma_s=0.03, clock_in_range=False)
            s.put(keys.camera_estimate("default", "cam1"), schema.encode(far))
            time.sleep(0.2)
            res = _results(rng, 5.0, 50, [3, 8])
            s.put(keys.smpl_results("default"), schema.encode(res))
            lk.wait_for(lambda: client.get("/poses/latest").json()["seq"] == 50, 5, what="results at the gateway")
            latest = client.get("/poses/latest").json()
            assert [p["id"] for p in latest["persons"]] == [3, 8]
            # float32 on the wire: values within 1e-6 relative
            np.testing.assert_allclose(latest["persons"][1]["theta"], res.persons[1].theta, rtol=1e-6, atol=1e-6)
            np.testing.assert_allclose(latest["persons"][0]["joints"], res.persons[0].joints, rtol=1e-6, atol=1e-6)
            assert latest["persons"][0]["sensors"] == ["lidar0", "cam0"]
            pose = client.get("/persons/8/pose").json()
            np.testing.assert_allclose(pose["trans"], res.persons[1].trans, rtol=1e-12)  # trans travels float64
            assert [p["id"] for p in client.get("/persons").json()] == [3, 8]
            r404 = client.get("/persons/99/pose")
            assert r404.status_code == 404 and "GET /persons" in r404.json()["detail"]
            assert client.get("/persons/abc/pose").status_code == 422
            assert client.get("/persons/-1/pose").status_code == 422
            cams = client.get("/cameras").json()
            assert cams[0]["camera_id"] == "cam0" and cams[0]["clock_offset_s"] == 0.1 and cams[0]["clock_in_range"]
            assert cams[0]["clock_residual_s"] is None  # not known (the estimate's NaN)
            assert {k: cams[1][k] for k in ("camera_id", "status", "clock_residual_s", "clock_residual_sigma_s",
                                             "clock_in_range")} == {
                "camera_id": "cam1", "status": "clock_out_of_range", "clock_residual_s": -5.02,
                "clock_residual_sigma_s": 0.03, "clock_in_range": False}
            np.testing.assert_allclose(cams[0]["centre_world_m"], -R.T @ np.array([0.0, 1.0, 2.0]))
            assert client.get("/cameras/nope").status_code == 404
            st = client.get("/status").json()
            # latency = arrival - (epoch + t): the result of t=5.0 arrived right after epoch + 5 s (< 2 s late
            # on this loaded machine); the first sample is exact enough to pin the time-base mapping
            assert st["latency"]["n"] == 1 and 0.0 <= st["latency"]["p50_ms"] < 2000.0
            assert st["persons_tracked"] == 2 and st["results_received"] == 1
            assert client.get("/extra-ping").json() == {"pong": True}
            assert "/poses/latest" in client.get("/openapi.json").json()["paths"]
            page = client.get("/docs")
            assert page.status_code == 200 and "cdn" not in page.text.lower()  # no network at a venue
            assert "/docs/static/swagger-ui-bundle.js" in page.text
            js = client.get("/docs/static/swagger-ui-bundle.js")
            assert js.status_code == 200 and len(js.content) > 100_000
            assert "cdn" not in page.headers["content-security-policy"]
    finally:
        s.close()


def test_websocket_pushes_new_results_and_bad_frames_are_counted():
    rng = np.random.default_rng(4)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(_gateway(hub), base_url="http://127.0.0.1") as client, client.websocket_connect("ws://127.0.0.1/ws/poses") as ws:
            time.sleep(0.4)
            s.put(keys.smpl_results("default"), b"\x00not msgpack")
            s.put(keys.camera_estimate("default", "cam1"), msgpack.packb({"schema": "freecap.camera_estimate",
                                                                          "v": [1, 0]}))
            for seq in (1, 2):
                s.put(keys.smpl_results("default"), schema.encode(_results(rng, 0.1 * seq, seq, [seq])))
                msg = ws.receive_json()
                assert msg["seq"] == seq and msg["persons"][0]["id"] == seq
            st = client.get("/status").json()
            bad = st["gateway"]["counters"]["bad"]
            assert bad["results"] == 1 and bad["camera/cam1"] == 1
    finally:
        s.close()


def test_results_listeners_see_every_accepted_result():
    rng = np.random.default_rng(5)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    seen: list = []
    try:
        app = _gateway(hub)
        with TestClient(app, base_url="http://127.0.0.1") as client:
            app.state.gateway.add_results_listener(lambda res, t: seen.append((res.seq, t)))
            app.state.gateway.add_results_listener(lambda res, t: 1 / 0)  # a broken listener changes nothing
            time.sleep(0.3)
            for seq in (3, 4, 5):
                s.put(keys.smpl_results("default"), schema.encode(_results(rng, 0.1 * seq, seq, [1])))
            lk.wait_for(lambda: len(seen) == 3, 5, what="three results")
            assert [q for q, _ in seen] == [3, 4, 5] and client.get("/poses/latest").json()["seq"] == 5
    finally:
        s.close()


def test_a_restarted_gateway_restores_the_results_it_had_accepted(tmp_path):
    """Kill the gateway (here: close its app) and start a new one on the same results directory:
    every accepted result is back (latest pose, persons, the export history), and new ones append."""
    rng = np.random.default_rng(11)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    cfg = GatewayConfig(bus=BusConfig(hub=hub), results_dir=str(tmp_path / "results"))
    published = [_results(rng, 1.0 + 0.1 * k, k, [2, 5]) for k in range(12)]
    try:
        with TestClient(create_app(cfg), base_url="http://127.0.0.1") as client:
            time.sleep(0.3)
            for res in published:
                s.put(keys.smpl_results("default"), schema.encode(res))
            lk.wait_for(lambda: client.get("/poses/latest").json()["seq"] == 11, 5, what="results at the gateway")
        with TestClient(create_app(cfg), base_url="http://127.0.0.1") as client:  # a new gateway process would do the same
            latest = client.get("/poses/latest").json()
            assert latest["seq"] == 11
            got = {p["id"]: np.array(p["joints"]) for p in latest["persons"]}
            want = {p.person_id: p.joints for p in published[-1].persons}
            assert set(got) == {2, 5}
            for pid in want:  # float32 on the wire
                np.testing.assert_allclose(got[pid], want[pid], atol=1e-5)
            persons = {p["id"]: p for p in client.get("/persons").json()}
            assert persons[2]["frames"] == 12 and persons[5]["frames"] == 12
            # the export history of the session includes the restored results
            bvh = client.get("/export/2.bvh")
            assert bvh.status_code == 200 and "Frames: 12" in bvh.text
            hum = client.get("/export/2.bvh?skeleton=humanoid")  # Mixamo/Unity joint names, same motion
            assert hum.status_code == 200 and "ROOT mixamorig:Hips" in hum.text and "MOTION" in hum.text
            assert hum.text.split("MOTION")[1] == bvh.text.split("MOTION")[1]
            s.put(keys.smpl_results("default"), schema.encode(_results(rng, 2.2, 12, [2])))
            lk.wait_for(lambda: client.get("/poses/latest").json()["seq"] == 12, 5, what="a new result")
        from services.bus.recording import Recording
        assert [f.seq for f in Recording(tmp_path / "results").iter_frames("results.smpl")] == list(range(13))
    finally:
        s.close()


def test_result_json_carries_the_joint_confidence():
    """Each person's fused-joint confidence (24,) reaches /poses/latest, /persons/{id}/pose and /ws/poses
    through the real bus (float32 on the wire); a result without one gives null."""
    rng = np.random.default_rng(6)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    conf = np.linspace(0.0, 1.0, 24)  # joint 0 no sensor saw (0), the last one fully seen (1)
    seen_by_no_one = PersonResult(4, rng.normal(size=(24, 3)), rng.normal(0, 0.3, size=(24, 3)), rng.normal(size=3),
                                  1.7, np.ones(23), None, ("lidar0",), 0.01, confidence=conf)
    without = PersonResult(9, rng.normal(size=(24, 3)), rng.normal(0, 0.3, size=(24, 3)), rng.normal(size=3),
                           1.7, np.ones(23), None, ("lidar0",), 0.01)
    try:
        with TestClient(_gateway(hub), base_url="http://127.0.0.1") as client, \
                client.websocket_connect("ws://127.0.0.1/ws/poses") as ws:
            time.sleep(0.4)
            s.put(keys.smpl_results("default"), schema.encode(PoseResults(1.0, 10, (seen_by_no_one, without))))
            pushed = ws.receive_json()
            latest = client.get("/poses/latest").json()
            one = client.get("/persons/4/pose").json()
            for person in (pushed["persons"][0], latest["persons"][0], one):
                assert len(person["confidence"]) == 24 and person["confidence"][0] == 0.0
                np.testing.assert_allclose(person["confidence"], conf, rtol=1e-6, atol=1e-7)
            assert latest["persons"][1]["confidence"] is None and pushed["persons"][1]["confidence"] is None
            assert "confidence" in client.get("/openapi.json").json()["components"]["schemas"]["PersonPose"]["properties"]
    finally:
        s.close()


def test_accepted_results_the_gateway_missed_are_fetched_from_their_producer(tmp_path):
    """A producer numbers its results and keeps them (services.bus.outbox); results it accepted but the
    gateway never received (here: kept, never put, as a put while no route to the gateway exists) are fetched
    at the producer's heartbeats: a gap, a missing tail, and what the ring no longer keeps (counted lost)."""
    rng = np.random.default_rng(12)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    producer = "4242-abcdef"
    ob = ResultsOutbox(producer, capacity=6)
    queryable = ob.serve(s, "default")
    pub = s.declare_publisher(keys.smpl_results("default"))
    cfg = GatewayConfig(bus=BusConfig(hub=hub), results_dir=str(tmp_path / "results"))

    def accept(seq: int, put: bool = True) -> None:
        payload = schema.encode(_results(rng, 0.1 * seq, seq, [1]))
        att = ob.add(payload)  # result number == seq here
        if put:
            pub.put(payload, attachment=att)

    def recovery(client):  # the producer's status heartbeat (1 Hz in a service), then the gateway's count
        s.put(keys.status("default", "merger", producer),
              msgpack.packb({"service": "merger", "results_outbox": ob.heartbeat()}))
        return client.get("/status").json()["gateway"]["results_recovery"]

    try:
        with TestClient(create_app(cfg), base_url="http://127.0.0.1") as client:
            # the first result must reach the gateway (its baseline): wait for its subscriber, not for a time
            lk.wait_for(lambda: pub.matching_status.matching, 10, what="the gateway's subscriber")
            for seq in range(1, 9):
                accept(seq, put=seq not in (4, 5))  # a gap: 4 and 5
            lk.wait_for(lambda: recovery(client)["recovered"] == 2, 30, every=0.2, what="the gap fetched")
            accept(9, put=False)  # a missing tail: nothing after it shows the gap, the heartbeat does
            lk.wait_for(lambda: recovery(client)["recovered"] == 3, 30, every=0.2, what="the tail fetched")
            pub.put(ob.kept(8, 8)[0][1], attachment=mark(producer, 8))  # a duplicate is taken once
            for seq in range(10, 19):
                accept(seq, put=seq == 18)  # 10..17 missing, the ring (6) keeps 13..18: 10, 11, 12 lost
            got = lk.wait_for(lambda: (r := recovery(client))["recovered"] == 8 and r["lost"] == 3 and r, 30,
                              every=0.2, what="what the ring keeps fetched, the rest counted lost")
            assert got["duplicates"] == 1 and got["missing"] == 0
            assert client.get("/poses/latest").json()["seq"] == 18  # the live pose never goes back to a fetched one
            assert client.get("/status").json()["results_received"] == 15
        from services.bus.recording import Recording
        recorded = sorted(f.seq for f in Recording(tmp_path / "results").iter_frames("results.smpl"))
        assert recorded == [k for k in range(1, 19) if k not in (10, 11, 12)]
    finally:
        queryable.undeclare()
        s.close()


def test_a_producer_whose_token_ends_leaves_nothing_missing_and_one_whose_token_returns_is_fetched_again():
    """The gateway clears what a results producer left missing when its liveliness token ends (stopped, or
    restarted under a new instance id: its heartbeats never come again), counted lost_ended; a token that comes
    back (a link cut) makes those numbers missing again, fetched at its heartbeats (services.bus.outbox)."""
    rng = np.random.default_rng(14)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    producer = "4444-abcdef"
    ob = ResultsOutbox(producer)
    queryable = ob.serve(s, "default")
    pub = s.declare_publisher(keys.smpl_results("default"))
    token = declare_alive(s, "default", "service", "merger", producer)

    def accept(seq: int, put: bool = True) -> None:
        payload = schema.encode(_results(rng, 0.1 * seq, seq, [1]))
        att = ob.add(payload)
        if put:
            pub.put(payload, attachment=att)

    def recovery(client, beat: bool = False):
        if beat:
            s.put(keys.status("default", "merger", producer),
                  msgpack.packb({"service": "merger", "results_outbox": ob.heartbeat()}))
        return client.get("/status").json()["gateway"]["results_recovery"]

    try:
        with TestClient(create_app(GatewayConfig(bus=BusConfig(hub=hub))), base_url="http://127.0.0.1") as client:
            lk.wait_for(lambda: pub.matching_status.matching, 10, what="the gateway's subscriber")
            for seq in range(1, 6):
                accept(seq, put=seq not in (3, 4))  # 3 and 4 never reach the gateway
            lk.wait_for(lambda: recovery(client)["missing"] == 2, 10, every=0.2, what="the gap noted")
            token.undeclare()  # the producer stops before any heartbeat of it fetched them
            got = lk.wait_for(lambda: (r := recovery(client))["missing"] == 0 and r, 10, every=0.2,
                              what="the ended producer's gap cleared")
            assert got["lost_ended"] == 2 and got["lost"] == 0 and got["recovered"] == 0
            token = declare_alive(s, "default", "service", "merger", producer)  # it was cut off, not stopped
            got = lk.wait_for(lambda: (r := recovery(client, beat=True))["recovered"] == 2 and r, 10, every=0.2,
                              what="the gap fetched once the token returned")
            assert got["lost_ended"] == 0 and got["missing"] == 0 and got["lost"] == 0
    finally:
        token.undeclare()
        queryable.undeclare()
        s.close()


def test_a_restarted_gateway_fetches_what_was_accepted_while_it_was_down(tmp_path):
    """The gateway keeps its outbox marks beside its results recording: a new gateway on the same directory
    fetches what the producer accepted while none ran, and a result it had recorded after the marks were last
    written, fetched again, is kept once."""
    rng = np.random.default_rng(13)
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    producer = "4343-abcdef"
    ob = ResultsOutbox(producer)
    queryable = ob.serve(s, "default")
    pub = s.declare_publisher(keys.smpl_results("default"))
    results = tmp_path / "results"
    cfg = GatewayConfig(bus=BusConfig(hub=hub), results_dir=str(results))

    def accept(seq: int) -> None:
        payload = schema.encode(_results(rng, 0.1 * seq, seq, [1]))
        pub.put(payload, attachment=ob.add(payload))  # with no gateway running: into the void

    def beat() -> None:
        s.put(keys.status("default", "merger", producer),
              msgpack.packb({"service": "merger", "results_outbox": ob.heartbeat()}))

    def received(client) -> int:
        return client.get("/status").json()["results_received"]

    try:
        with TestClient(create_app(cfg), base_url="http://127.0.0.1") as client:
            lk.wait_for(lambda: pub.matching_status.matching, 10, what="the gateway's subscriber")
            accept(1)
            accept(2)
            marks = results / "outbox-marks.json"
            lk.wait_for(lambda: (beat(), marks.exists() and json.loads(marks.read_text()) == {producer: 2})[1], 10,
                        every=0.2, what="the marks of two results")
            accept(3)  # recorded; the marks still say 2
            lk.wait_for(lambda: received(client) == 3, 10, what="the third result")
        # the gateway died before a heartbeat moved its marks past 2 (a heartbeat it took in late could have moved
        # them to 3 as it closed): a restart then fetches 3 again, as a duplicate
        marks.write_text(json.dumps({producer: 2}))
        for seq in (4, 5, 6):
            accept(seq)
        with TestClient(create_app(cfg), base_url="http://127.0.0.1") as client:
            # the fetch's replies are handled one by one: wait until 3 (again) and 4-6 have all come back
            got = lk.wait_for(lambda: (beat(), (r := client.get("/status").json()["gateway"]["results_recovery"])
                                       ["recovered"] == 3 and r["duplicates"] >= 1 and r)[1], 10, every=0.2,
                              what="4, 5 and 6 fetched, and 3 again")
            assert got["duplicates"] == 1 and got["lost"] == 0 and got["missing"] == 0  # 3, fetched again
        from services.bus.recording import Recording
        assert [f.seq for f in Recording(results).iter_frames("results.smpl")] == [1, 2, 3, 4, 5, 6]
    finally:
        queryable.undeclare()
        s.close()
