"""``freecap bench vmc``: the VMC output's send rate and latency, frame at the solver -> bundle on the wire.

The benchmark plays the solver: it publishes ``freecap.pose_results`` frames of ``--people`` moving people
on ``keys.smpl_results`` at ``--results-hz`` (results time = publish schedule), while a real ``vmc-out``
process (``freecap run vmc-out``) turns them into OSC bundles, one per person per sent frame, to ports
``BASE .. BASE + people - 1`` on loopback, where the benchmark receives them (a UDP socket per port,
python-osc's bundle parser). Per row:

- ``latency_p50_ms`` / ``latency_p99_ms``: receive time of each pose bundle minus the publish time of the
  result it carries (matched by ``/VMC/Ext/T``): bus hop, decode, rig, encode, send, for every person
  (the last person of a frame waits for the others' bundles).
- ``frames_per_s`` / ``bundles_per_s``: sent frames (results the rate gate let through) and pose bundles
  received per second; ``expected_frames_per_s`` what the gate should pass: ``min(results, vmc rate)``.
- ``lost_bundles``: pose bundles of sent frames that never arrived; ``cpu_pct`` of the vmc-out process.

Default rows: 10 people at 10 Hz (the LiDAR rate) and 30 Hz through a 60-Hz receiver, and 60 Hz results
through a 30-Hz receiver (the gate halves them); 20 s each, ``--quick`` 6 s. ``--json`` prints
``{"rows": [...]}``; progress goes to stderr.
"""

from __future__ import annotations

import json
import os
import selectors
import socket
import subprocess
import sys
import threading
import time

import numpy as np

from ...bus.session import BusConfig, free_port, free_udp_base, open_session
from .live import proc_cpu_s


def _log(msg: str) -> None:
    print(f"[bench vmc] {msg}", file=sys.stderr, flush=True)


def _people_frames(people: int, n: int, hz: float, seed: int = 0):
    """PoseResults of ``people`` walking, moving every joint (seeded), ``n`` frames at ``hz``."""
    from freecap_core.frames import PersonResult, PoseResults
    from freecap_core.kinematics import forward_kinematics, heading_orientation
    from freecap_core.skeleton import template_offsets

    rng = np.random.default_rng(seed)
    amp, phase = rng.uniform(0.1, 0.5, (people, 24, 3)), rng.uniform(0, 6, (people, 24, 3))
    off = template_offsets(1.75)
    for k in range(n):
        t = k / hz
        theta = amp * np.sin(2 * np.pi * 0.5 * t + phase)
        theta[:, 0] = heading_orientation(np.arange(people) + 0.3 * t)
        trans = np.stack([np.arange(people) * 1.0, np.full(people, 0.2 * t), np.full(people, -0.9)], axis=1)
        joints = forward_kinematics(theta, trans, off)
        yield PoseResults(t, k, tuple(PersonResult(i + 1, joints[i], theta[i], trans[i], 1.75, np.ones(23))
                                      for i in range(people)))



class _Receiver(threading.Thread):
    """UDP sockets on ``base .. base + n - 1``; per datagram (port, /VMC/Ext/T, OK loaded, wall receive time)."""

    def __init__(self, base: int, n: int):
        super().__init__(daemon=True)
        self.sel = selectors.DefaultSelector()
        self.socks = []
        for k in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            s.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
            s.bind(("127.0.0.1", base + k))
            s.setblocking(False)
            self.sel.register(s, selectors.EVENT_READ, base + k)
            self.socks.append(s)
        self.got: list[tuple[int, float, int, float]] = []
        self.stop = threading.Event()

    def run(self) -> None:
        from pythonosc.osc_bundle import OscBundle

        while not self.stop.is_set():
            for key, _ in self.sel.select(timeout=0.1):
                while True:
                    try:
                        data = key.fileobj.recv(65536)
                    except BlockingIOError:
                        break
                    now = time.time()
                    t, ok = None, None
                    for m in OscBundle(data):
                        if m.address == "/VMC/Ext/T":
                            t = float(m.params[0])
                        elif m.address == "/VMC/Ext/OK":
                            ok = int(m.params[0])
                    if t is not None:
                        self.got.append((key.data, t, ok, now))

    def close(self) -> None:
        self.stop.set()
        self.join(timeout=2)
        for s in self.socks:
            s.close()


def run_config(*, people: int = 10, results_hz: float = 10.0, vmc_hz: float = 60.0, seconds: float = 20.0) -> dict:
    """One measured run (see the module docstring); returns its row."""
    from services.bus import keys, schema

    hub = f"tcp/127.0.0.1:{free_port()}"
    base = free_udp_base(people)
    rx = _Receiver(base, people)
    rx.start()
    session = open_session(BusConfig(hub=hub))
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    proc = subprocess.Popen([sys.executable, "-m", "services.cli", "run", "vmc-out", "--hub", hub, "--to",
                             f"127.0.0.1:{base}", "--rate-hz", repr(vmc_hz), "--max-slots", str(people),
                             "--stale-s", "30"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            stdin=subprocess.DEVNULL)
    try:
        from services.bus.service import decode_status

        up = threading.Event()
        sub = session.declare_subscriber(keys.status("default", "vmc-out"),
                                         lambda s: up.set() if decode_status(s.payload.to_bytes()) else None)
        if not up.wait(60):
            raise RuntimeError("vmc-out did not start within 60 s")
        sub.undeclare()
        n = int(seconds * results_hz)
        payloads = [(fr.t, schema.encode(fr)) for fr in _people_frames(people, n, results_hz)]
        pub = session.declare_publisher(keys.smpl_results("default"))
        sent_wall: dict[float, float] = {}
        cpu0, w0 = proc_cpu_s(proc.pid), time.time()
        start = time.time() + 0.5
        for t, payload in payloads:
            target = start + t
            while (d := target - time.time()) > 0:
                time.sleep(min(d, 0.002))
            sent_wall[round(t, 6)] = time.time()
            pub.put(payload)
        time.sleep(1.0)
        cpu1, w1 = proc_cpu_s(proc.pid), time.time()
    finally:
        proc.terminate()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
        rx.close()
        session.close()
    poses = [(port, t, wall) for port, t, ok, wall in rx.got if ok == 1]
    lat = np.array([wall - sent_wall[round(t, 6)] for _, t, wall in poses if round(t, 6) in sent_wall]) * 1e3
    frames = sorted({round(t, 6) for _, t, _ in poses})
    span = n / results_hz  # the run's length in results time
    expected = min(results_hz, vmc_hz)
    return {
        "people": people, "results_hz": results_hz, "vmc_hz": vmc_hz, "seconds": seconds,
        "latency_p50_ms": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
        "latency_p99_ms": round(float(np.percentile(lat, 99)), 2) if len(lat) else None,
        "frames_per_s": round(len(frames) / span, 2), "expected_frames_per_s": expected,
        "bundles_per_s": round(len(poses) / span, 1),
        "lost_bundles": len(frames) * people - len(poses),
        "cpu_pct": round(100 * (cpu1 - cpu0) / (w1 - w0), 1) if cpu0 is not None and cpu1 is not None else None,
    }


CONFIGS = ((10.0, 60.0), (30.0, 60.0), (60.0, 30.0))


def register(sub) -> None:
    p = sub.add_parser("vmc", help="VMC output: send rate and latency (solver -> bundle on the wire) at 10 people",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("--quick", action="store_true", help="6-s runs instead of 20-s runs")
    p.add_argument("--people", type=int, default=10)
    p.add_argument("--seconds", type=float, default=None, help="run length per row, s")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.set_defaults(func=main)


def main(args) -> int:
    seconds = args.seconds or (6.0 if args.quick else 20.0)
    rows = []
    for results_hz, vmc_hz in CONFIGS:
        rows.append(run_config(people=args.people, results_hz=results_hz, vmc_hz=vmc_hz, seconds=seconds))
        _log(json.dumps(rows[-1]))
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        cols = ["people", "results_hz", "vmc_hz", "frames_per_s", "expected_frames_per_s", "bundles_per_s",
                "latency_p50_ms", "latency_p99_ms", "lost_bundles", "cpu_pct"]
        print(" | ".join(cols))
        for r in rows:
            print(" | ".join(str(r[c]) for c in cols))
    return 0
