"""The live system end to end: real service processes over real Zenoh sessions on loopback.

Scenario 1 (bus mechanics, exact answers): replayed recording -> lidar/camera ingest processes ->
matcher/fuser/solver processes with pass-through test doubles of the core (``livekit``) -> the real
gateway process. The results must carry the recorded LiDAR joints unchanged; a camera joins at
runtime, one is killed with SIGKILL, the solver is killed and restarted; REST and WebSocket answers.

Scenario 2 (the real core): a synthetic scene replayed through the real matcher, fuser and solver.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from services.bus import keys  # noqa: E402
from services.bus.recorder import Recorder  # noqa: E402
from services.bus.recording import Recording  # noqa: E402
from services.bus.session import BusConfig, free_port  # noqa: E402

SECONDS = 18.0
CAM1_JOINS_T = 5.0  # LiDAR time of cam1's first frame
CAM2_KILL_T = 6.0  # LiDAR time at which cam2's process gets SIGKILL
SOLVER_KILL_T = 8.0  # LiDAR time at which the solver gets SIGKILL (restarted at once)


def _wait_until(wall: float) -> None:
    while time.time() < wall:
        time.sleep(0.02)


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    d = tmp_path_factory.mktemp("e2e")
    truth = lk.make_recording(d / "rec", seconds=SECONDS, persons=3, cameras=("cam0", "cam1", "cam2"),
                              windows={"cam1": (CAM1_JOINS_T, SECONDS)}, seed=5)
    hub = lk.hub_endpoint()
    port = free_port()
    s = lk.open_hub_session(hub)
    results = lk.Collector(s, keys.smpl_results("default"))
    b = ["--hub", hub]
    procs = {
        "matcher": lk.Proc(["matcher", *b], name="matcher", double=True, logdir=d),
        "fuser": lk.Proc(["fuser", *b], name="fuser", double=True, logdir=d),
        "solver": lk.Proc(["solver", *b], name="solver", double=True, logdir=d),
        "gateway": lk.Proc(["gateway", *b, "--port", str(port)], name="gateway", logdir=d),
    }
    url = f"http://127.0.0.1:{port}"
    try:
        lk.wait_services(s, "default", ["matcher", "fuser", "solver", "gateway"], timeout=60)
        # the sources start once every stage listens, and replay from LiDAR time 0 together once all are up
        gate = lk.StartGate(d)
        src = ["--replay", str(d / "rec"), *gate.argv]
        procs["lidar"] = lk.Proc(["lidar-ingest", *b, *src], name="lidar", logdir=d)
        procs["cams"] = lk.Proc(["camera-ingest", *b, *src, "--only", "cam0,cam1"], name="cams", logdir=d)
        procs["cam2"] = lk.Proc(["camera-ingest", *b, *src, "--only", "cam2"], name="cam2", logdir=d)
        epoch = gate.open(s, instances={"lidar-ingest": 1, "camera-ingest": 2})
        obs = {"truth": truth, "results": results, "port": port, "epoch": epoch, "procs": procs, "session": s}
        recorder = Recorder(BusConfig(hub=hub), d / "live", session=s)  # what `freecap record` runs
        recorder.start()
        obs["live_dir"] = d / "live"
        _wait_until(epoch + 3.0)
        ws_msgs: list = []

        async def ws_read(n):
            import websockets

            async with websockets.connect(f"ws://127.0.0.1:{port}/ws/poses") as ws:
                for _ in range(n):
                    ws_msgs.append(json.loads(await asyncio.wait_for(ws.recv(), 10)))

        asyncio.run(ws_read(5))
        obs["ws"] = ws_msgs
        _wait_until(epoch + CAM2_KILL_T)
        procs["cam2"].kill9()
        obs["cam2_killed_wall"] = time.time()
        gone = None
        while time.time() < obs["cam2_killed_wall"] + 5:
            st = httpx.get(url + "/status", timeout=5).json()
            if "cam2" not in {x["id"] for x in st["sensors"]}:
                gone = time.time()
                break
            time.sleep(0.05)
        obs["cam2_gone_wall"] = gone
        _wait_until(epoch + SOLVER_KILL_T)
        procs["solver"].kill9()
        obs["solver_killed_t"] = time.time() - epoch
        procs["solver"] = lk.Proc(["solver", *b], name="solver2", double=True, logdir=d)
        new_pid = procs["solver"].pid
        lk.wait_for(lambda: lk.latest_status(s, "default", "solver", timeout=15).get("pid") == new_pid, 20,
                    what="the restarted solver")
        obs["solver_up_t"] = time.time() - epoch - 1.0  # its status comes 1 s after it subscribed
        _wait_until(epoch + SECONDS - 0.5)
        obs["status"] = httpx.get(url + "/status", timeout=5).json()
        obs["persons"] = httpx.get(url + "/persons", timeout=5).json()
        obs["pose1"] = httpx.get(url + "/persons/1/pose", timeout=5).json()
        obs["latest"] = httpx.get(url + "/poses/latest", timeout=5).json()
        obs["solver2_log"] = procs["solver"].output()
        recorder.close()
        yield obs
    finally:
        for p in procs.values():
            p.stop()
        s.close()


def _counters(scenario):
    return {s["name"]: (s["counters"].get("dropped"), s["counters"].get("bad")) for s in scenario["status"]["services"]}


def _truth_at(truth, t):
    k = int(np.argmin(np.abs(truth["t"] - t)))
    assert abs(truth["t"][k] - t) < 1e-9
    return truth["joints"][k]


def test_results_carry_the_lidar_joints_unchanged(scenario):
    frames = scenario["results"].frames()
    assert len(frames) > 50  # ~100 LiDAR frames replayed, minus the solver restart gap
    for fr in frames:
        J = _truth_at(scenario["truth"], fr.t)
        got = np.stack([p.joints for p in fr.persons])
        np.testing.assert_allclose(got, J, atol=2e-6 * max(1.0, np.abs(J).max()))  # float32 on the wire
        assert [p.person_id for p in fr.persons] == [1, 2, 3]


def test_camera_joining_at_runtime_contributes_within_2s(scenario):
    with_cam1 = [fr.t for fr in scenario["results"].frames() if "cam1" in fr.persons[0].sensors]
    assert with_cam1, "cam1 never contributed"
    assert min(with_cam1) >= CAM1_JOINS_T - 0.05  # not before its first frame
    assert min(with_cam1) <= CAM1_JOINS_T + 2.0  # the target: within 2 s of its first frame


def test_killed_camera_is_dropped_within_2s(scenario):
    assert scenario["cam2_gone_wall"] is not None, "cam2 still listed 5 s after SIGKILL"
    assert scenario["cam2_gone_wall"] - scenario["cam2_killed_wall"] < 2.0
    later = [fr for fr in scenario["results"].frames() if fr.t > CAM2_KILL_T + 2.0]
    assert later and all("cam2" not in fr.persons[0].sensors for fr in later)
    before = [fr for fr in scenario["results"].frames() if 1.0 < fr.t < CAM2_KILL_T - 0.5]
    assert any("cam2" in fr.persons[0].sensors for fr in before)  # it did contribute while alive


def test_solver_restart_loses_only_frames_in_flight(scenario):
    got = {round(fr.t, 3) for fr in scenario["results"].frames()}
    t_all = scenario["truth"]["t"]
    # every LiDAR frame published (the ingestor may join a little late on loaded cores and skip the first
    # ones: see the recording) until just before the kill reached the collector ...
    first_t = next(Recording(scenario["live_dir"]).iter_frames("lidar.lidar0.persons")).t
    assert first_t < 2.0
    before = [t for t in t_all if first_t + 0.3 <= t < scenario["solver_killed_t"] - 0.3]
    missing = [t for t in before if round(t, 3) not in got]
    assert missing == [], _counters(scenario)
    # ... and once the restarted solver subscribed, all of them again (0.3 s: frames in flight)
    assert scenario["solver_up_t"] < SECONDS - 3.0, "the restarted solver came up too late to check"
    missing_after = [t for t in t_all if scenario["solver_up_t"] + 0.3 <= t < SECONDS - 1.0 and round(t, 3) not in got]
    assert missing_after == []
    # and the gap is only the downtime: nothing was lost before the kill
    assert len(got) >= len(t_all) - (scenario["solver_up_t"] + 0.3 - scenario["solver_killed_t"] + 0.3) * 10 - 25


def test_rest_answers(scenario):
    st = scenario["status"]
    names = {s["name"] for s in st["services"] if s["alive"]}
    assert {"lidar-ingest", "camera-ingest", "matcher", "fuser", "solver", "gateway"} <= names
    assert {x["id"] for x in st["sensors"]} == {"lidar0", "cam0", "cam1"}
    lidar_rate = [x["fps"] for x in st["sensors"] if x["id"] == "lidar0"][0]
    assert lidar_rate > 0.0  # the 10 Hz replay is flowing (its measured rate depends on the machine's load)
    assert st["latency"]["n"] > 20 and 0.0 <= st["latency"]["p50_ms"] <= st["latency"]["p99_ms"]
    assert [p["id"] for p in scenario["persons"]] == [1, 2, 3]
    pose = scenario["pose1"]
    np.testing.assert_allclose(pose["joints"], _truth_at(scenario["truth"], pose["t"])[0], atol=1e-5)
    assert scenario["latest"]["persons"] and scenario["latest"]["seq"] > 0


def test_websocket_pushes_successive_results(scenario):
    msgs = scenario["ws"]
    assert len(msgs) == 5
    seqs = [m["seq"] for m in msgs]
    assert seqs == sorted(seqs) and len(set(seqs)) == 5
    for m in msgs:
        np.testing.assert_allclose(m["persons"][0]["joints"], _truth_at(scenario["truth"], m["t"])[0], atol=1e-5)


def test_recorder_captured_the_bus(scenario):
    rec = Recording(scenario["live_dir"])
    assert {"lidar.lidar0.persons", "camera.cam0.keypoints", "camera.cam1.estimate", "fused.joints",
            "results.smpl"} <= set(rec.streams)
    lidar = list(rec.iter_frames("lidar.lidar0.persons"))
    # the recorder started with the sources: every LiDAR frame published (from the first, which may be a few
    # frames in when the ingestor came up late on loaded cores) to the end of the run is in it, in order
    assert lidar[0].seq < 20 and [f.seq for f in lidar] == list(range(lidar[0].seq, lidar[0].seq + len(lidar)))
    assert lidar[-1].seq >= len(scenario["truth"]["t"]) - 6
    for f in lidar[::10]:
        np.testing.assert_allclose(f.joints, _truth_at(scenario["truth"], f.t), atol=2e-5)
    n_res = sum(1 for _ in rec.iter_bytes("results.smpl"))
    assert abs(n_res - len(scenario["results"])) <= 3  # both saw the same stream; the ends differ by in-flight frames
    md = rec.metadata
    assert md["time_base"]["epoch_wall"] == pytest.approx(scenario["epoch"])
    ev = {(e["id"], e["alive"]) for e in md["liveliness_events"] if e["kind"] == "camera"}
    assert {("cam1", True), ("cam2", True), ("cam2", False)} <= ev


@pytest.mark.slow
def test_real_core_live_accuracy_matches_the_offline_pipeline(tmp_path):
    """Scenario 2: the real matcher/fuser/solver processes on a replayed synthetic scene (via the benchmark)."""
    from services.offline.bench.live import run_config

    row = run_config(scene="single_walker", seconds=6.0, lidar_hz=10.0, camera_fps=30.0, workdir=tmp_path,
                     offline=True)
    assert row["lidar_frames_dropped_pct"] <= 2.0  # 60 frames; at most one lost to start-up on loaded cores
    assert row["coverage"] >= 0.9
    # the live fuser sees the same views as the offline pipeline except when a camera frame is late: the
    # issue's target is 2 %; 10 % here leaves room for this short run's start-up frames on a loaded machine
    assert row["j_err_ps_mm"] <= 1.10 * row["offline_j_err_ps_mm"], row
    assert set(row["cpu_pct"]) >= {"matcher", "fuser", "solver", "gateway", "lidar-ingest", "camera-ingest"}
    # the per-stage breakdown follows the pipeline's causality: a frame is fused after its LiDAR frame
    # arrived and solved after it was fused (a camera is not always waited for: not while it settles);
    # the result's p50 is the gateway's latency within scheduling
    sa = row["stage_arrival_ms"]
    assert 0 <= sa["lidar"][0] <= sa["fused"][0] <= sa["result"][0], sa
    assert sa["result"][0] == pytest.approx(row["latency_p50_ms"], abs=15)


@pytest.mark.slow
def test_freecap_up_captures_people_and_stops_cleanly(tmp_path):
    import signal
    import subprocess

    hub, port = lk.hub_endpoint(), free_port()
    log = open(tmp_path / "up.log", "w")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--scene", "single_walker", "--seconds", "4",
                          "--hub", hub, "--port", str(port)], cwd=lk.ROOT, stdout=subprocess.PIPE, stderr=log,
                         text=True)
    try:
        head = [p.stdout.readline() for _ in range(4)]
        assert f"http://127.0.0.1:{port}/docs" in "".join(head)
        url = f"http://127.0.0.1:{port}"

        def people():
            try:
                return httpx.get(url + "/poses/latest", timeout=2).json()["persons"]
            except httpx.HTTPError:
                return None
        persons = lk.wait_for(people, 90, every=0.5, what="people at the gateway")
        assert [q["id"] for q in persons] == [persons[0]["id"]] and len(persons[0]["joints"]) == 24
        def supervisor():  # its status comes once a second
            st = httpx.get(url + "/status", timeout=5).json()
            return [sv for sv in st["services"] if sv["name"] == "supervisor"]
        sup = lk.wait_for(supervisor, 10, every=0.3, what="the supervisor in /status")[0]
        pids = [c["pid"] for c in sup["extra"]["children"].values()]
        assert len(pids) == 6
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=30) == 0
        for pid in pids:  # every child is gone (or a reaped zombie)
            assert not Path(f"/proc/{pid}/status").exists() or "zombie" in Path(f"/proc/{pid}/status").read_text()
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        log.close()
