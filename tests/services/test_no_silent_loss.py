"""No silent loss: big frames arrive (blocking congestion control), Zenoh's reassembly limit is the schema's,
a restarted gateway restores a bounded tail after subscribing, a replay restarted long after its epoch
seeks to now, and kill -9 of `freecap up` leaves no process and no temporary file behind."""

from __future__ import annotations

import argparse
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent))
import livekit as lk  # noqa: E402

from freecap_core.frames import PersonResult, PoseResults  # noqa: E402
from services.bus import schema  # noqa: E402
from services.bus.recording import Recording, RecordingWriter  # noqa: E402
from services.bus.service import Service  # noqa: E402
from services.bus.session import BusConfig, free_port  # noqa: E402


def test_big_frames_arrive_and_the_reassembly_limit_is_the_schemas():
    conf = BusConfig().zenoh_json(listen=[], connect=[], mode="peer")
    assert conf["transport"]["link"]["rx"]["max_message_size"] == schema.MAX_FRAME_BYTES + (1 << 20)
    hub = lk.hub_endpoint()
    a = lk.open_hub_session(hub)
    b = lk.open_hub_session(hub)  # joins a
    try:
        got: list[int] = []
        sub = b.declare_subscriber("freecap/default/lidar/l0/points", lambda s: got.append(len(s.payload.to_bytes())))
        time.sleep(0.3)
        svc = Service(BusConfig(hub=hub))
        svc.session = a
        payload = os.urandom(32 << 20)  # 32 MiB, docs/formats.md: within limits
        for _ in range(4):
            svc.publish("freecap/default/lidar/l0/points", payload)
        lk.wait_for(lambda: len(got) == 4, 30, what="four 32 MiB sweeps")
        assert got == [32 << 20] * 4
        sub.undeclare()
    finally:
        b.close()
        a.close()


def _results(t, seq):
    p = PersonResult(1, np.zeros((24, 3)), np.zeros((24, 3)), np.zeros(3), 1.7, np.ones(23), None, ("l",), 0.0)
    return PoseResults(t, seq, (p,))


def test_a_restarted_gateway_restores_a_bounded_tail(tmp_path, monkeypatch):
    from fastapi.testclient import TestClient

    import services.gateway.state as state_mod
    from services.gateway.app import GatewayConfig, create_app

    monkeypatch.setattr(state_mod, "RESTORED_MAX_FRAMES", 50)
    d = tmp_path / "results"
    w = RecordingWriter(d, metadata={"written_by": "test"})
    for k in range(500):
        w.append_bytes("results.smpl", schema.encode(_results(0.1 * k, k)))
    w.close()
    assert [schema.decode(p).seq for p in Recording(d).tail_bytes("results.smpl", 3)] == [497, 498, 499]
    hub = lk.hub_endpoint()
    s = lk.open_hub_session(hub)
    try:
        with TestClient(create_app(GatewayConfig(bus=BusConfig(hub=hub), results_dir=str(d))),
                        base_url="http://127.0.0.1") as client:
            st = client.get("/status").json()
            assert st["results_received"] == 50 and client.get("/poses/latest").json()["seq"] == 499
            assert client.get("/persons").json()[0]["frames"] == 50
    finally:
        s.close()


def test_a_replay_restarted_long_after_its_epoch_seeks_to_now():
    from services.sources.replay import paced
    from services.stages.lidar_ingest import LidarIngest, add_arguments

    p = argparse.ArgumentParser()
    add_arguments(p)
    epoch = time.time() - 39 * 60  # 39 minutes of uptime, a 4-s scene looped ~585 times
    args = p.parse_args(["--scene", "single_walker", "--seconds", "4", "--loop", "--epoch", repr(epoch)])
    ing = LidarIngest(BusConfig(), args)
    ing.setup()
    t0 = time.monotonic()
    fr = next(paced(ing.frames, epoch=ing.epoch, t0=ing.t0, stop=lambda: False, camera_offsets=ing.offsets))
    assert time.monotonic() - t0 < 2.0  # was: ~30 s walking the past loops frame by frame
    assert abs(epoch + fr.t - ing.t0 - time.time()) < 1.0


def _pid_alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[1].split()[0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.slow
def test_kill_9_of_up_leaves_no_process_and_no_temporary_file_and_a_new_up_takes_over(tmp_path):
    tmp = tmp_path / "tmp"
    tmp.mkdir()
    hub, port = lk.hub_endpoint(), free_port()
    env = {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": str(lk.ROOT), "FREECAP_CONFIG_DIR": str(tmp_path / "cfg")}
    env.pop("FREECAP_GATEWAY_RESULTS", None)
    argv = [sys.executable, "-m", "services.cli", "up", "--scene", "single_walker", "--seconds", "4",
            "--hub", hub, "--port", str(port)]
    log = open(tmp_path / "up.log", "w")
    p = subprocess.Popen(argv, cwd=lk.ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
    url = f"http://127.0.0.1:{port}"

    def children():
        try:
            st = httpx.get(url + "/status", timeout=2).json()
        except (httpx.HTTPError, ValueError):
            return None
        sup = [x for x in st["services"] if x["name"] == "supervisor" and x["alive"]]
        if not sup:
            return None
        return {n: c["pid"] for n, c in sup[0]["extra"]["children"].items()}
    try:
        pids = lk.wait_for(children, 60, every=0.5, what="the system up (its gateway and supervisor)")
        assert list(tmp.glob("freecap-up-results-*"))  # the temporary results exist ...
        p.send_signal(signal.SIGKILL)
        p.wait(5)
        lk.wait_for(lambda: not any(_pid_alive(x) for x in pids.values()), 10, what="every child gone")
        lk.wait_for(lambda: not list(tmp.glob("freecap-up-*")), 5, what="the temporary results removed")
        # a new `up` can take over: the hub and the gateway port are free again (`up` waits up to 10 s)
        from services.commands.up import _port_in_use
        hub_port = int(hub.rsplit(":", 1)[1])
        assert not _port_in_use("127.0.0.1", port) and not _port_in_use("127.0.0.1", hub_port)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(10)


def test_a_clean_stop_and_the_next_up_remove_temporary_results(tmp_path, monkeypatch):
    from services.commands.up import RESULTS_PREFIX, remove_stale_results_dirs

    monkeypatch.setenv("TMPDIR", str(tmp_path))
    import tempfile
    monkeypatch.setattr(tempfile, "tempdir", str(tmp_path))
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    stale = tmp_path / f"{RESULTS_PREFIX}{dead.pid}-abc"  # left by an up that died with its gateway
    live = tmp_path / f"{RESULTS_PREFIX}{os.getpid()}-def"  # a running up's
    stale.mkdir()
    live.mkdir()
    assert remove_stale_results_dirs() == [str(stale)]
    assert not stale.exists() and live.exists()
