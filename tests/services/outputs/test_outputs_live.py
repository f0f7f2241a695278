"""The outputs in the live system: VMC to a real OSC server in another process, and Rerun saved live.

A recording of three upright people (the third leaves at ``LEAVE_T``) is replayed through lidar-ingest
and camera-ingest, matcher and fuser test doubles (pass-through: the results carry the recorded joints),
the **real** SMPL solver (so the bone rotations are a real fit, whose residual the VMC local positions
must absorb), the real gateway, ``vmc-out`` and ``rerun-out``. A python-osc dispatcher in its own process
(``vmc_receiver``) rebuilds each person's joints from the received root and bone transforms with the
humanoid rig; they must equal the gateway's joints of the same frame within 1 cm (float32 on the wire:
~1e-6 m), and the person who leaves must get ``/VMC/Ext/OK 0``. The ``.rrd`` that rerun-out saved is read
back with Rerun's own dataframe reader and must hold the gateway's joints and the recorded LiDAR points.
"""

from __future__ import annotations

import asyncio
import json
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # livekit
sys.path.insert(0, str(Path(__file__).resolve().parent))  # test_rerun_log
import livekit as lk  # noqa: E402

from services.bus.session import free_port, free_udp_base  # noqa: E402

SECONDS = 8.0
LEAVE_T = 4.0  # LiDAR time at which person 3 leaves
LEAVE_AFTER_S = 0.3
K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])


def write_recording(path: Path, seed: int = 4) -> dict:
    """Three people walking upright (FK of a moving pose), person 3 only before LEAVE_T; LiDAR sweeps; one camera."""
    from freecap_core.frames import CameraKeypoints, LidarPersons, LidarSweep
    from freecap_core.kinematics import forward_kinematics, heading_orientation
    from freecap_core.skeleton import template_offsets
    from services.bus.recording import RecordingWriter

    rng = np.random.default_rng(seed)
    t = np.arange(0.0, SECONDS, 0.1)
    amp = rng.uniform(0.1, 0.5, (3, 24, 3))
    phase = rng.uniform(0, 6, (3, 24, 3))
    sweeps = {}
    with RecordingWriter(path, metadata={"seconds": SECONDS}) as w:
        for k, tk in enumerate(t):
            ids = [1, 2, 3] if tk < LEAVE_T else [1, 2]
            joints = []
            for i in ids:
                theta = amp[i - 1] * np.sin(2 * np.pi * 0.4 * tk + phase[i - 1])
                theta[0] = heading_orientation(0.3 * i + 0.2 * tk)
                trans = np.array([3.0 + i, -1.0 + 0.3 * tk, -0.85])
                joints.append(forward_kinematics(theta, trans, template_offsets(1.6 + 0.1 * i)))
            J = np.stack(joints)
            w.append("lidar.lidar0.persons", LidarPersons("lidar0", tk, k, np.array(ids), J, np.ones((len(ids), 24)),
                                                          J.mean(axis=1)))
            pts = rng.normal(0, 2, (300, 4)).astype(np.float32)
            sweeps[round(float(tk), 6)] = pts[:, :3]
            w.append("lidar.lidar0.points", LidarSweep("lidar0", tk, k, pts))
        for s, tc in enumerate(np.arange(0.0, SECONDS, 1 / 30)):
            kp = rng.uniform(100, 500, size=(3, 17, 2))
            w.append("camera.cam0.keypoints", CameraKeypoints("cam0", tc, s, (640, 480), kp, np.full((3, 17), 0.8), K))
    return {"sweeps": sweeps}



def _wait_until(wall: float) -> None:
    while time.time() < wall:
        time.sleep(0.02)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    d = tmp_path_factory.mktemp("outputs")
    truth = write_recording(d / "rec")
    hub, port = lk.hub_endpoint(), free_port()
    base = free_udp_base(4)
    s = lk.open_hub_session(hub)
    b = ["--hub", hub]
    rrd = d / "live.rrd"
    procs = {
        "receiver": lk.Proc(["--base-port", str(base), "--ports", "4", "--out", str(d / "vmc.jsonl")], name="receiver",
                            module="tests.services.outputs.vmc_receiver", logdir=d),
        "matcher": lk.Proc(["matcher", *b], name="matcher", double=True, logdir=d),
        "fuser": lk.Proc(["fuser", *b], name="fuser", double=True, logdir=d),
        "solver": lk.Proc(["solver", *b], name="solver", logdir=d),
        "gateway": lk.Proc(["gateway", *b, "--port", str(port)], name="gateway", logdir=d),
        "vmc-out": lk.Proc(["vmc-out", *b, "--to", f"127.0.0.1:{base}", "--leave-after-s", str(LEAVE_AFTER_S),
                            "--linger-s", "1.0"], name="vmc-out", logdir=d),
        "rerun-out": lk.Proc(["rerun-out", *b, "--sink", f"save {rrd}"], name="rerun-out", logdir=d),
    }
    ws_frames: list = []
    stop = threading.Event()

    def ws_thread():
        import websockets

        async def read():
            async with websockets.connect(f"ws://127.0.0.1:{port}/ws/poses") as ws:
                while not stop.is_set():
                    try:
                        ws_frames.append(json.loads(await asyncio.wait_for(ws.recv(), 0.5)))
                    except TimeoutError:
                        continue

        asyncio.run(read())

    try:
        lk.wait_services(s, "default", ["matcher", "fuser", "solver", "gateway", "vmc-out", "rerun-out"], timeout=90)
        lk.wait_for(lambda: "listening" in procs["receiver"].output(), 30, what="the OSC receiver")
        th = threading.Thread(target=ws_thread, daemon=True)
        th.start()
        time.sleep(1.0)  # the WebSocket is connected
        gate = lk.StartGate(d)
        src = ["--replay", str(d / "rec"), *gate.argv]
        procs["lidar"] = lk.Proc(["lidar-ingest", *b, *src], name="lidar", logdir=d)
        procs["cams"] = lk.Proc(["camera-ingest", *b, *src], name="cams", logdir=d)
        epoch = gate.open(s, instances={"lidar-ingest": 1, "camera-ingest": 1})
        _wait_until(epoch + LEAVE_T - 1.0)
        status_before = lk.latest_status(s, "default", "vmc-out", timeout=5)
        _wait_until(epoch + SECONDS - 0.5)
        status_end = lk.latest_status(s, "default", "vmc-out", timeout=5)
        _wait_until(epoch + SECONDS + 3.0)  # the results stopped 3 s ago: vmc-out's 2-s stale release is done
        stop.set()
        th.join(timeout=5)
        for name in ("lidar", "cams", "vmc-out", "rerun-out", "receiver"):
            procs[name].stop()
        frames = [json.loads(x) for x in (d / "vmc.jsonl").read_text().splitlines()]
        yield {"base": base, "vmc": frames, "ws": ws_frames, "status_before": status_before, "status_end": status_end,
               "rrd": rrd, "truth": truth, "logs": {k: p.output() for k, p in procs.items()}}
    finally:
        stop.set()
        for p in procs.values():
            p.stop()
        s.close()


def _gateway_joints(live) -> dict[tuple[float, int], np.ndarray]:
    return {(round(f["t"], 6), q["id"]): np.array(q["joints"]) for f in live["ws"] for q in f["persons"]}


def test_vmc_rebuilds_the_gateways_joints_within_1cm(live):
    ports = live["status_before"]["ports"]
    base = live["base"]
    assert ports == {"1": base, "2": base + 1, "3": base + 2}, ports  # slots by first appearance, lowest free first
    person_of = {v: int(k) for k, v in ports.items()}
    gw = _gateway_joints(live)
    errs: dict[int, list[float]] = {1: [], 2: [], 3: []}
    for f in live["vmc"]:
        if f["joints"] is None:
            continue
        pid = person_of[f["port"]]
        key = (round(f["t"], 6), pid)
        if key in gw:  # the WebSocket is latest-wins: a frame it skipped has nothing to compare with
            errs[pid].append(float(np.abs(np.array(f["joints"]) - gw[key]).max()))
    assert len(errs[1]) >= 40 and len(errs[2]) >= 40 and len(errs[3]) >= 15, {k: len(v) for k, v in errs.items()}
    worst = max(max(v) for v in errs.values())
    assert worst <= 0.01, f"VMC joints differ from the gateway's by {worst * 100:.2f} cm"
    print(f"VMC rebuild vs gateway: max {worst * 1e6:.1f} um over {sum(map(len, errs.values()))} person-frames",
          file=sys.stderr)


def test_vmc_person_leaving_turns_ok_off(live):
    base = live["base"]
    p3 = [f for f in live["vmc"] if f["port"] == base + 2]
    poses = [f for f in p3 if f["joints"] is not None]
    offs = [f for f in p3 if f["ok"] == [0, 0, 0, 0]]
    assert poses and all(f["ok"] == [1, 3, 0, 1] for f in poses)
    assert max(f["t"] for f in poses) < LEAVE_T
    assert offs, "person 3 left but their port never got /VMC/Ext/OK 0"
    assert min(f["t"] for f in offs) >= LEAVE_T - 0.1 + LEAVE_AFTER_S - 1e-6
    assert min(f["t"] for f in offs) <= LEAVE_T + LEAVE_AFTER_S + 0.2
    # the others never went off while present, and port base + 3 never carried anyone
    assert all(f["ok"] == [1, 3, 0, 1] for f in live["vmc"] if f["port"] in (base, base + 1) and f["t"] < SECONDS - 1)
    assert not [f for f in live["vmc"] if f["port"] == base + 3]
    st = live["status_end"]
    assert st["counters"]["bad"] == {} and st["send_errors"] == 0 and st["ports"] == {"1": base, "2": base + 1}
    # when the results stop (the replay ended), every avatar is released: the last frame of each port is OK 0
    last = {}
    for f in live["vmc"]:
        last[f["port"]] = f
    assert {p: f["ok"] for p, f in last.items()} == {p: [0, 0, 0, 0] for p in (base, base + 1, base + 2)}


def test_rerun_live_recording_holds_the_gateways_values(live):
    pytest.importorskip("datafusion")
    from test_rerun_log import read_rrd

    got = read_rrd(live["rrd"])
    gw = _gateway_joints(live)
    n = 0
    for (t, pid), j in gw.items():
        col = got.get(f"/world/persons/{pid}/joints:Points3D:positions", {})
        if t in col:  # rerun-out is latest-wins too
            np.testing.assert_array_equal(np.array(col[t], np.float32), j.astype(np.float32))
            n += 1
    assert n >= 0.5 * len(gw), (n, len(gw))  # latest-wins on a loaded machine may skip some
    pts = got["/world/lidar/lidar0:Points3D:positions"]
    hits = [t for t in pts if t in live["truth"]["sweeps"]]
    assert len(hits) >= 0.5 * len(live["truth"]["sweeps"])
    for t in hits:
        np.testing.assert_array_equal(np.array(pts[t], np.float32), live["truth"]["sweeps"][t])
    # the matcher double's estimates: identity pose 5 m behind, K of the camera frames
    assert "/world/cameras/cam0:Pinhole:image_from_camera" in got
    shown = read_rrd(live["rrd"], latest_at=True)["/world/persons/3/joints:Points3D:positions"]
    assert max(shown) < LEAVE_T + 0.05  # person 3 cleared once gone


def _rrd_has_persons(rrd, read_rrd) -> bool:
    """Whether the recording being written already holds a person's joints (False while it cannot be read)."""
    if not rrd.exists() or rrd.stat().st_size == 0:
        return False
    try:
        got = read_rrd(rrd)
    except Exception:  # noqa: BLE001 - a file still being written may not parse yet
        return False
    return any(k.startswith("/world/persons/") for k in got)


@pytest.mark.slow
def test_freecap_up_with_vmc_and_rerun(tmp_path):
    """``freecap up --vmc HOST:PORT --rerun save FILE`` on a synthetic scene: avatars arrive over VMC, the
    recording holds skeletons, and stopping releases every avatar (OK 0)."""
    import signal
    import subprocess

    pytest.importorskip("datafusion")
    from test_rerun_log import read_rrd

    hub, port, base = lk.hub_endpoint(), free_port(), free_udp_base(2)
    rrd = tmp_path / "up.rrd"
    rx = lk.Proc(["--base-port", str(base), "--ports", "2", "--out", str(tmp_path / "vmc.jsonl")], name="receiver",
                 module="tests.services.outputs.vmc_receiver", logdir=tmp_path)
    log = open(tmp_path / "up.log", "w")
    p = subprocess.Popen([sys.executable, "-m", "services.cli", "up", "--scene", "single_walker", "--seconds", "4",
                          "--hub", hub, "--port", str(port), "--vmc", f"127.0.0.1:{base}", "--rerun", "save", str(rrd)],
                         cwd=lk.ROOT, stdout=log, stderr=subprocess.STDOUT, text=True)
    try:
        out = tmp_path / "vmc.jsonl"

        def poses():
            lines = out.read_text().splitlines() if out.exists() else []
            return len([x for x in lines if '"joints": [' in x]) >= 20

        lk.wait_for(poses, 120, every=0.5, what="VMC pose frames from freecap up")
        # rerun-out imports the Rerun SDK (seconds on a loaded machine) before its sink exists: wait for it too
        # ... and for poses in it: a file with only its header (the SDK's first chunk) has no capture timeline yet
        lk.wait_for(lambda: _rrd_has_persons(rrd, read_rrd), 60, every=0.5, what="persons in the rerun-out recording")
        p.send_signal(signal.SIGINT)
        assert p.wait(timeout=40) == 0
        time.sleep(0.5)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
        log.close()
        rx.stop()
    frames = [json.loads(x) for x in out.read_text().splitlines()]
    assert all(f["port"] == base for f in frames)  # one person: slot 0
    assert frames[-1]["ok"] == [0, 0, 0, 0]  # vmc-out released the avatar when it stopped
    got = read_rrd(rrd)
    assert any(k.startswith("/world/persons/") and k.endswith("joints:Points3D:positions") for k in got)
    assert any(k.startswith("/world/cameras/") for k in got)
