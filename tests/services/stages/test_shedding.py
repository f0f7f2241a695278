"""Graceful degradation: the fuser sheds camera work (refinement, then cameras) by counted backlog, never
LiDAR frames; ``/status`` says ``degraded``; it recovers when the load falls. The live test runs a
CPU-burning fuser double beside CPU hogs on the same core (a machine loaded by others may keep it degraded
for longer: the recovery check asks for one status without shedding after the hogs)."""

from __future__ import annotations

import os
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
import livekit as lk  # noqa: E402

from freecap_core.shedding import MAX_LEVEL, LoadShedder  # noqa: E402
from services.bus import keys  # noqa: E402
from services.bus.session import free_port  # noqa: E402

SECONDS = 16.0
HOG_FROM, HOG_TO = 3.0, 8.0  # LiDAR time of the CPU hogs
HOGS = 3


def test_levels_follow_counted_backlog_up_and_down():
    s = LoadShedder(high=3, step_frames=2, recover_frames=5)
    assert [s.observe(0) for _ in range(10)] == [0] * 10
    levels = [s.observe(5) for _ in range(12)]
    assert levels[0] == 1 and levels[-1] == MAX_LEVEL and levels == sorted(levels)  # one step per 2 frames
    assert s.describe() == ["LiDAR only: no camera fused"] and s.camera_cap(8) == 0
    assert [s.observe(1) for _ in range(20)] == [MAX_LEVEL] * 20  # some backlog: hold, no recovery
    down = [s.observe(0) for _ in range(5 * MAX_LEVEL)]
    assert down[-1] == 0 and down == sorted(down, reverse=True) and s.describe() == []
    assert (s.camera_cap(8), LoadShedder().camera_cap(8)) == (8, 8)


@pytest.fixture(scope="module")
def overloaded(tmp_path_factory):
    if not hasattr(os, "sched_setaffinity"):
        pytest.skip("needs os.sched_setaffinity to put the hogs on the fuser's core")
    d = tmp_path_factory.mktemp("shed")
    truth = lk.make_recording(d / "rec", seconds=SECONDS, persons=3, cameras=("cam0", "cam1", "cam2", "cam3"), seed=4)
    hub, port = lk.hub_endpoint(), free_port()
    s = lk.open_hub_session(hub)
    results = lk.Collector(s, keys.smpl_results("default"))
    b = ["--hub", hub]
    cost = {"LIVEKIT_FUSER_COST_MS": "6,10"}  # 4 cameras: ~35 ms of CPU per LiDAR frame, 100 ms apart
    procs = {
        "matcher": lk.Proc(["matcher", *b], name="matcher", double=True, logdir=d),
        "fuser": lk.Proc(["fuser", *b, "--recover-frames", "8", "--settle-s", "0"], name="fuser", double=True,
                         logdir=d, env=cost),
        "solver": lk.Proc(["solver", *b], name="solver", double=True, logdir=d),
        "gateway": lk.Proc(["gateway", *b, "--port", str(port)], name="gateway", logdir=d),
    }
    core = min(os.sched_getaffinity(0))
    os.sched_setaffinity(procs["fuser"].pid, {core})
    hogs: list = []
    url = f"http://127.0.0.1:{port}"
    try:
        lk.wait_services(s, "default", ["matcher", "fuser", "solver", "gateway"], timeout=60)
        gate = lk.StartGate(d)
        src = ["--replay", str(d / "rec"), *gate.argv]
        procs["lidar"] = lk.Proc(["lidar-ingest", *b, *src], name="lidar", logdir=d)
        procs["cams"] = lk.Proc(["camera-ingest", *b, *src], name="cams", logdir=d)
        epoch = gate.open(s, instances={"lidar-ingest": 1, "camera-ingest": 1})
        seen: list = []  # (LiDAR time, degraded)
        hogging = False
        while time.time() < epoch + SECONDS + 1.5:
            now = time.time() - epoch
            if not hogging and HOG_FROM <= now < HOG_TO:
                hogs = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(HOGS)]
                for h in hogs:
                    os.sched_setaffinity(h.pid, {core})
                hogging = True
            if hogging and now >= HOG_TO:
                for h in hogs:
                    h.kill()
                    h.wait()
                hogs, hogging = [], None
            try:
                seen.append((now, httpx.get(url + "/status", timeout=2).json().get("degraded", [])))
            except httpx.HTTPError:
                pass
            time.sleep(0.25)
        yield {"truth": truth, "frames": results.frames(), "seen": seen}
    finally:
        for h in hogs:
            h.kill()
            h.wait()
        for p in procs.values():
            p.stop()
        s.close()


@pytest.mark.slow
def test_under_a_cpu_hog_results_keep_the_lidar_rate_with_fewer_cameras(overloaded):
    frames = overloaded["frames"]
    n_lidar = sum(1 for t in overloaded["truth"]["t"] if t >= 1.0)  # after start-up
    got = len({fr.t for fr in frames if fr.t >= 1.0})
    assert got >= 0.97 * n_lidar, f"{got} results of {n_lidar} LiDAR frames"
    during = [len(fr.persons[0].sensors) - 1 for fr in frames if HOG_FROM + 1.0 <= fr.t <= HOG_TO]
    before = [len(fr.persons[0].sensors) - 1 for fr in frames if 1.0 <= fr.t <= HOG_FROM]
    assert before and min(before) == 4
    assert during and min(during) < 4, "no camera shed under the hog"


@pytest.mark.slow
def test_status_says_degraded_and_recovers(overloaded):
    seen = overloaded["seen"]
    assert any(d and t <= HOG_TO + 0.5 for t, d in seen), seen
    assert any("fuser:" in x for t, d in seen for x in d)
    assert any(not d for t, d in seen if t > HOG_TO + 1.0), "never recovered after the load fell"


def test_the_end_of_the_lidar_stream_ends_shedding():
    s = LoadShedder(high=3, step_frames=1, recover_frames=1000)
    for _ in range(6):
        s.observe(5)
    assert s.level == MAX_LEVEL
    s.stream_ended()  # no fused frame will ever step it down: the stream's end does
    assert s.level == 0 and s.describe() == [] and s.observe(0) == 0
    assert s.shed_frames == 6  # the counts stay


@pytest.mark.slow
def test_status_is_not_degraded_once_the_replay_ended(tmp_path):
    """A fuser that never recovers by itself (``--recover-frames 1000``) and sheds to the last frame: once the
    replay ends (the LiDAR ingestor withdraws its sensor token) ``/status`` no longer says degraded."""
    lk.make_recording(tmp_path / "rec", seconds=4.0, persons=2, cameras=("cam0", "cam1", "cam2", "cam3"), seed=5)
    hub, port = lk.hub_endpoint(), free_port()
    b = ["--hub", hub]
    cost = {"LIVEKIT_FUSER_COST_MS": "40,40"}  # ~200 ms of CPU per LiDAR frame at 4 cameras, 100 ms apart
    procs = {
        "matcher": lk.Proc(["matcher", *b], name="matcher", double=True, logdir=tmp_path),
        "fuser": lk.Proc(["fuser", *b, "--recover-frames", "1000", "--settle-s", "0"], name="fuser", double=True,
                         logdir=tmp_path, env=cost),
        "solver": lk.Proc(["solver", *b], name="solver", double=True, logdir=tmp_path),
        "gateway": lk.Proc(["gateway", *b, "--port", str(port)], name="gateway", logdir=tmp_path),
    }
    s = lk.open_hub_session(hub)
    url = f"http://127.0.0.1:{port}"
    try:
        lk.wait_services(s, "default", ["matcher", "fuser", "solver", "gateway"], timeout=60)
        gate = lk.StartGate(tmp_path)
        src = ["--replay", str(tmp_path / "rec"), *gate.argv]
        procs["lidar"] = lk.Proc(["lidar-ingest", *b, *src], name="lidar", logdir=tmp_path)
        procs["cams"] = lk.Proc(["camera-ingest", *b, *src], name="cams", logdir=tmp_path)
        gate.open(s, instances={"lidar-ingest": 1, "camera-ingest": 1})

        def status():
            try:
                return httpx.get(url + "/status", timeout=2).json()
            except httpx.HTTPError:
                return None

        seen = []  # (wall s mod 100, degraded, replay done, fuser's shed level, its last frame, frames fused)
        end = time.time() + 40
        while time.time() < end:
            st = status()
            if st:
                lidar = [x for x in st["services"] if x["name"] == "lidar-ingest" and x["alive"]]
                fuser = [x for x in st["services"] if x["name"] == "fuser" and x["alive"]]
                done = bool(lidar and lidar[0]["extra"].get("done"))
                seen.append((round(time.time() % 100, 1), st.get("degraded", []), done,
                             fuser[0]["extra"].get("shed_level") if fuser else None, fuser[0]["extra"].get("last") if fuser else None, fuser[0]["extra"].get("fused") if fuser else None))
                if done and seen[-1][1] == [] and any(d for _, d, *_ in seen):
                    break
            time.sleep(0.2)
        assert any(any("fuser:" in x for x in d) for _, d, done, *_ in seen if not done), seen
        assert seen[-1][2] and seen[-1][1] == [] and seen[-1][3] == 0, seen[-5:]
    finally:
        for p in procs.values():
            p.stop()
        s.close()
