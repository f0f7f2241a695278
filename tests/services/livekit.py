"""Test kit for the live-system tests: free hubs, service processes, recordings with known answers.

Also runnable: ``python -m tests.services.livekit SERVICE [options]`` runs the real service class
(``services.stages.matcher.MatcherService`` ...) with **test doubles** of the core stages (pass-through
``DoubleMatcher`` / ``DoubleFuser`` / ``DoubleSolver``) so the bus mechanics can be checked against
exact answers: the results carry the LiDAR joints through unchanged. These doubles live in
tests only; the shipped services always use ``freecap_core``.
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[2]
if str(ROOT / "tests") not in sys.path:  # also run as ``python -m tests.services.livekit`` (a supervised child)
    sys.path.insert(0, str(ROOT / "tests"))
from helpers import wait_for  # noqa: E402,F401  (re-exported: lk.wait_for)


# --------------------------------------------------------------------------- test doubles
class DoubleMatcher:
    """Test double of CameraMatcher: detection i <-> the i-th LiDAR track of the latest frame, identity pose."""

    def __init__(self, camera_id):
        self.camera_id = camera_id
        self.lidar = None

    def add_lidar(self, fr):
        self.lidar = fr

    def process(self, kp):
        from freecap_core.frames import CameraEstimate

        ids = self.lidar.track_ids if self.lidar is not None else np.zeros(0, np.int64)
        m = min(len(ids), kp.num_detections)
        matches = np.stack([ids[:m], np.arange(m)], axis=1) if m else np.zeros((0, 2), np.int64)
        K = kp.K if kp.K is not None else np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
        return CameraEstimate(kp.camera_id, kp.t, kp.t, kp.seq, matches, np.full(m, 0.9), np.arange(m),
                              np.eye(3), np.array([0.0, 0.0, 5.0]), K, kp.image_size, 0.0, 1.0, 12, "ok")


class GatedDoubleMatcher(DoubleMatcher):
    """DoubleMatcher whose first frame (of any camera, per process) is held until the file ``gate`` exists: a
    matcher stuck in a blocking refit while frames queue behind it."""

    held = False

    def __init__(self, camera_id, gate: Path):
        super().__init__(camera_id)
        self.gate = gate

    def process(self, kp):
        if not GatedDoubleMatcher.held:
            GatedDoubleMatcher.held = True
            while not self.gate.exists():
                time.sleep(0.02)
        return super().process(kp)


class DoubleFuser:
    """Test double of Fuser: the LiDAR joints unchanged; sensors = the LiDAR plus every camera view."""

    def process(self, lidar, views):
        from freecap_core.frames import FusedPersons

        n = lidar.num_persons
        sensors = tuple(tuple([lidar.sensor_id, *sorted({v.frame.camera_id for v in views})]) for _ in range(n))
        return FusedPersons(lidar.t, lidar.seq, lidar.track_ids, lidar.joints, lidar.confidence,
                            np.full((n, 23), 0.3), sensors)


class DoubleSolver:
    """Test double of SmplSolver: zero pose, trans = pelvis, joints unchanged."""

    def process(self, fused):
        from freecap_core.frames import PersonResult, PoseResults

        persons = tuple(PersonResult(int(pid), j, np.zeros((24, 3)), j[0], 1.75, np.ones(23), None, s, 0.0)
                        for pid, j, s in zip(fused.person_ids, fused.joints, fused.sensors))
        return PoseResults(fused.t, fused.seq, persons)


@dataclass(frozen=True)
class CostlyConfig:
    refine_cameras: bool = True


class CostlyDoubleFuser(DoubleFuser):
    """DoubleFuser that burns CPU like the real fuser: ``per_camera_ms`` per camera view, ``refine_ms``
    more with camera refinement on (``config.refine_cameras``, which the fuser service may switch off)."""

    def __init__(self, per_camera_ms: float, refine_ms: float):
        self.config = CostlyConfig()
        self.per_camera_ms, self.refine_ms = per_camera_ms, refine_ms

    def process(self, lidar, views):
        cams = len({v.frame.camera_id for v in views})
        burn_cpu_s(1e-3 * (self.per_camera_ms * cams + (self.refine_ms if self.config.refine_cameras and cams else 0)))
        return super().process(lidar, views)


def burn_cpu_s(seconds: float) -> None:
    """Spin for ``seconds`` of this process's CPU time (slower in wall time when the CPU is shared)."""
    end = time.process_time() + seconds
    x = 0
    while time.process_time() < end:
        x += 1


class _View:
    """Test double of CameraView (no seq checks)."""

    def __init__(self, frame, estimate):
        self.frame, self.estimate = frame, estimate


def run_double(argv: list[str]) -> int:
    """Entry point of ``python -m tests.services.livekit``: a real service with double core stages."""
    import argparse

    from services.bus.session import bus_config_from_args
    from services.stages import fuser, matcher, solver

    name, rest = argv[0], argv[1:]
    p = argparse.ArgumentParser(prog=f"livekit {name}")
    mod = {"matcher": matcher, "fuser": fuser, "solver": solver}[name]
    mod.add_arguments(p)
    args = p.parse_args(rest)
    bus = bus_config_from_args(args)
    if name == "matcher":
        gate = os.environ.get("LIVEKIT_MATCHER_GATE")  # a file: the double's first frame waits until it exists
        factory = DoubleMatcher if not gate else (lambda cam: GatedDoubleMatcher(cam, Path(gate)))
        matcher.lower_priority(args.nice)
        svc = matcher.MatcherService(bus, shard=args.shard, factory=factory, camera_queue=args.camera_queue,
                                     camera_stale_s=None if args.camera_stale_ms < 0 else args.camera_stale_ms / 1e3)
    elif name == "fuser":
        cost = os.environ.get("LIVEKIT_FUSER_COST_MS")  # "per_camera,refine": a CPU-burning double
        factory = DoubleFuser if not cost else (lambda: CostlyDoubleFuser(*map(float, cost.split(","))))
        svc = fuser.FuserService(bus, wait_s=args.wait_ms / 1e3, max_dt_s=args.max_dt_ms / 1e3,
                                 max_pending=args.max_pending, lidar_queue=args.lidar_queue, settle_s=args.settle_s,
                                 max_camera_lag_s=args.max_camera_lag_ms / 1e3, shard=args.shard, shedding=not args.no_shedding, recover_frames=args.recover_frames, factory=factory,
                                 view_factory=_View)
    else:
        svc = solver.SolverService(bus, queue=args.queue, shard=args.shard, to_merger=args.to_merger,
                                   factory=DoubleSolver)
    return svc.run()


# --------------------------------------------------------------------------- processes
def hub_endpoint() -> str:
    from services.bus.session import free_port

    return f"tcp/127.0.0.1:{free_port()}"


class Proc:
    """A service process with its output in a log file; ``stop()`` SIGTERMs then kills."""

    def __init__(self, argv: list[str], *, name: str, double: bool = False, logdir: str | None = None,
                 module: str | None = None, env: dict | None = None):
        """``module``: run ``python -m module argv`` instead of a service (e.g. a test receiver)."""
        self.name = name
        self.logpath = Path(logdir or tempfile.gettempdir()) / f"{name}-{os.getpid()}-{time.monotonic_ns()}.log"
        self.log = open(self.logpath, "w")
        if module:
            cmd = [sys.executable, "-m", module, *argv]
        else:
            mod = "tests.services.livekit" if double else "services.cli"
            cmd = [sys.executable, "-m", mod, *([] if double else ["run"]), *argv]
        env = {**os.environ, "PYTHONUNBUFFERED": "1", "PYTHONPATH": str(ROOT), **(env or {})}
        self.p = subprocess.Popen(cmd, cwd=ROOT, stdout=self.log, stderr=subprocess.STDOUT, env=env,
                                  stdin=subprocess.DEVNULL)

    @property
    def pid(self) -> int:
        return self.p.pid

    def alive(self) -> bool:
        return self.p.poll() is None

    def output(self) -> str:
        if not self.log.closed:
            self.log.flush()
        return self.logpath.read_text(errors="replace")

    def kill9(self) -> None:
        with contextlib.suppress(ProcessLookupError):
            self.p.kill()
        self.p.wait(timeout=10)

    def stop(self, timeout: float = 8.0) -> int | None:
        if self.p.poll() is None:
            self.p.terminate()
            try:
                self.p.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                self.p.kill()
                self.p.wait(timeout=10)
        self.log.close()
        return self.p.returncode


def open_hub_session(hub: str, site: str = "default"):
    """The test's own session: it takes the hub endpoint, so the service processes join it."""
    from services.bus.session import BusConfig, open_session

    return open_session(BusConfig(site=site, hub=hub))




class Collector:
    """Decoded frames of one key expression, with arrival wall times (decode happens in the callback:
    fine for test volumes)."""

    def __init__(self, session, key_expr: str):
        from services.bus import schema

        self.items: list = []
        self.lock = threading.Lock()

        def cb(sample):
            with contextlib.suppress(Exception):
                fr = schema.decode(sample.payload.to_bytes())
                with self.lock:
                    self.items.append((str(sample.key_expr), fr, time.time()))

        self.sub = session.declare_subscriber(key_expr, cb)

    def frames(self) -> list:
        with self.lock:
            return [f for _, f, _ in self.items]

    def __len__(self):
        with self.lock:
            return len(self.items)


def latest_status(session, site: str, service: str, timeout: float = 5.0) -> dict:
    """The newest status map of ``service`` (waits for one)."""
    from services.bus import keys
    from services.bus.service import decode_status

    got: list = []
    sub = session.declare_subscriber(keys.status(site, service), lambda s: got.append(s.payload.to_bytes()))
    try:
        wait_for(lambda: got, timeout, what=f"status of {service}")
        return decode_status(got[-1])
    finally:
        sub.undeclare()


def wait_services(session, site: str, names, timeout: float = 60.0) -> dict:
    """Wait until every service in ``names`` published a status (= it is subscribed and running)."""
    from services.bus import keys
    from services.bus.service import decode_status

    seen: dict = {}

    def cb(sample):
        st = decode_status(sample.payload.to_bytes())
        if st and not st.get("stopped"):
            seen[st.get("service")] = st

    sub = session.declare_subscriber(keys.status(site), cb)
    try:
        wait_for(lambda: set(names) <= set(seen), timeout, what=f"services {sorted(set(names) - set(seen))}")
        return dict(seen)
    finally:
        sub.undeclare()


class StartGate:
    """The replay start gate of a test (``--epoch-file``, :func:`services.sources.replay.open_start_gate`):
    ingestors started with :attr:`argv` come up and wait; :meth:`open` waits until the expected instances
    say so in their status, then writes the epoch ``lead_s`` ahead, so no process that is slow to start
    misses the first frames."""

    def __init__(self, directory):
        self.path = Path(directory) / "start-epoch"
        self.epoch: float | None = None

    @property
    def argv(self) -> list[str]:
        return ["--epoch-file", str(self.path)]

    def open(self, session, site: str = "default", *, instances: dict, lead_s: float = 1.0,
             timeout: float = 120.0) -> float:
        """instances: service name -> how many of its processes wait (e.g. ``{"lidar-ingest": 1}``).
        Returns the epoch (wall s of LiDAR time 0)."""
        from services.sources.replay import open_start_gate, wait_for_gate_waiters

        wait_for_gate_waiters(session, site, self.path, instances, timeout_s=timeout)
        self.epoch = open_start_gate(self.path, time.time() + lead_s)
        return self.epoch


# --------------------------------------------------------------------------- recordings with known answers
def person_joints(t: np.ndarray, persons: int, seed: int) -> np.ndarray:
    """Deterministic joints (T, P, 24, 3) m: people walking slowly on circles, z up."""
    rng = np.random.default_rng(seed)
    base = rng.normal(0.0, 0.3, size=(persons, 24, 3)) + np.array([0.0, 0.0, -0.8])
    centre = rng.uniform(-4, 4, size=(persons, 2))
    w = rng.uniform(0.1, 0.3, size=persons)
    ang = t[:, None] * w[None]
    xy = centre[None] + 1.5 * np.stack([np.cos(ang), np.sin(ang)], -1) + np.array([6.0, 0.0])
    out = base[None].repeat(len(t), 0)
    out[..., :2] += xy[:, :, None, :]
    return out


def make_recording(directory, *, seconds: float = 6.0, persons: int = 3, cameras=("cam0", "cam1"),
                   lidar_hz: float = 10.0, fps: float = 30.0, seed: int = 0,
                   windows: dict | None = None) -> dict:
    """Write a recording of LiDAR persons (known joints) and camera keypoint frames.

    windows: camera id -> (start_s, stop_s) LiDAR-time window of its frames. Returns
    ``{"t": (T,), "joints": (T, P, 24, 3), "ids": (P,)}`` for the LiDAR frames.
    """
    from freecap_core.frames import CameraKeypoints, LidarPersons
    from services.bus.recording import RecordingWriter

    windows = windows or {}
    t = np.arange(0.0, seconds, 1.0 / lidar_hz)
    J = person_joints(t, persons, seed)
    ids = np.arange(persons, dtype=np.int64) + 1
    rng = np.random.default_rng(seed + 1)
    with RecordingWriter(directory, metadata={"seconds": seconds}) as w:
        for k, tk in enumerate(t):
            w.append("lidar.lidar0.persons", LidarPersons("lidar0", tk, k, ids, J[k], np.ones((persons, 24)),
                                                          J[k].mean(axis=1)))
        for c in cameras:
            a, b = windows.get(c, (0.0, seconds))
            for s, tc in enumerate(np.arange(a, b, 1.0 / fps)):
                kp = rng.uniform(100, 500, size=(persons, 17, 2))
                w.append(f"camera.{c}.keypoints", CameraKeypoints(c, tc, s, (640, 480), kp, np.full((persons, 17), 0.8),
                                                                   np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])))
    return {"t": t, "joints": J, "ids": ids}


if __name__ == "__main__":
    sys.exit(run_double(sys.argv[1:]))
