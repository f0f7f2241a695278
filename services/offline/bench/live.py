"""``freecap bench live``: the whole live system as separate processes on a synthetic preset.

Per configuration (persons, cameras, LiDAR rate, camera rate): the scene is simulated once into a
recording with its ground truth (``services.offline.simulate``), then replayed in real time through
lidar-ingest, camera-ingest, matcher, fuser, solver and gateway processes under the supervisor,
while an in-process recorder (``freecap record``) captures the bus. Reported per row:

- ``latency_p50_ms`` / ``latency_p99_ms``: LiDAR capture time -> result at the gateway (the
  gateway's own measurement, ``GET /status``; capture wall time = replay epoch + LiDAR time).
- ``lidar_frames_dropped_pct``: LiDAR person frames published with no result recorded (after the replay the
  bench waits for the results still in flight, up to :data:`DRAIN_MAX_S`: a backlog is latency, not a drop);
  ``camera_frames_dropped_pct``: camera frames the matchers shed (more than they could take), of those they
  received (their queue was full); ``camera_frames_shed_pct``: those they shed as stale (a newer frame of the
  camera was queued: ``services.stages.matcher``, "Deadlines"); ``degraded``: the work shed at the end (``/status``). ``fuser_views``: the camera views the fusers
  handed to fusion with their LiDAR frames (``given``) and of them those under a provisional clock offset, not
  fused (``provisional``; ``docs/fusion.md``); ``fuser_shed_levels``: the LiDAR frames fused at each level of the
  fusers' load shedding (``freecap_core.shedding.LoadShedder``: 0 everything, 1 no camera refinement, 2 half the
  cameras, 3 one, 4 LiDAR only).
- ``cpu_pct``: per service, CPU time / wall time over the run, from ``/proc/<pid>/stat`` (100 = one core).
- ``stage_ms_p50_p99``: per-frame processing time of each stage (matcher per camera frame, fuser per
  LiDAR frame, solver per fused frame), from the services' status; ``dropped``: their drop counters.
- ``stage_arrival_ms``: where the latency goes, from the wall time each frame reached the bench's
  recorder minus its LiDAR capture wall time, per LiDAR frame with a result: ``lidar`` (the LiDAR
  persons frame), ``cameras`` (the last camera's first estimate at or past that LiDAR time: what
  the fuser waits for), ``fused`` and ``result``; each ``[p50, p99]``, and ``tail`` the medians of
  the same four over the frames at or above the result's p99 (which stage the slowest frames lost
  their time in).
- ``cpu_ms_per_lidar_frame``: per service, CPU time over the run / LiDAR frames published in it (ms; load
  changes it far less than latency), and ``cpu_ms_per_lidar_frame_threads``: the same split into the
  service's ``main`` thread (its worker: decode, work, encode) and the rest (``zenoh``: the transport's
  threads; ``other``: status, lifeline and helper threads), from ``/proc/<pid>/task/*/stat``.
- ``hops`` (with ``--hops``): where each LiDAR frame's latency goes, hop by hop, from the marks the
  services write (``services.bus.hoptrace``): ``lidar``: [p50, p99] ms of each hop of the LiDAR frame
  (``ingest``: capture -> lidar-ingest's put; ``to_fuser``, ``fuser_queue`` (in its inbox),
  ``camera_wait`` (held for the cameras: structural), ``fuse``, ``to_solver``, ``solver_queue``,
  ``solve``, ``to_merger``/``merge`` (shards), ``to_gateway``; ``total``); ``camera``: the same for the
  camera frame each LiDAR frame waited for last (``phase``: its capture after the LiDAR capture, the
  structural wait for a frame past the LiDAR time; ``ingest``, ``to_matcher``, ``matcher_queue``,
  ``match``, ``to_fuser``, ``fuser_queue``); ``released``: how many frames the cameras released, how
  many went ``wait_s`` or more after they reached the fuser's inbox (``timeout``: the wait's timeout, or a fuser
  so far behind that the frame's wait was over when it took it; counted from the arrival, as the fuser's wait
  runs), how many had no camera to wait for; ``held``: the frames held for cameras at
  least :data:`HELD_MS` (``camera_wait``), counted by what they were still waiting for when they went (the
  fuser's ``wait_*`` marks: ``settled`` cameras, waited for their lag and the matching allowance,
  ``settling`` ones, waited for their lag alone, joined by ``+``; ``none``: every camera had passed them; cameras
  not waited for, ``late`` or ``unusable``, are left out),
  each ``[frames, median camera_wait ms]``.
- ``j_err_ps_mm``: of the live results (``services.offline.evaluation.evaluate`` on the recording), and
  ``offline_j_err_ps_mm`` of ``freecap_core.pipeline.run_offline`` on the same frames (``--offline``), causal
  like the live fuser (no fixed-lag smoother: ``smoother_lag_frames=0``; no backward matching pass:
  ``two_way_matching=False``).

Default: two 60-s runs (10 people, 4 cameras at 30 fps, LiDAR 10 and 20 Hz), under 10 minutes;
``--quick``: 15-s runs, about a minute or two. Progress goes to stderr; ``--json`` prints ``{"rows": [...]}``.
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

from ...bus.session import BusConfig, free_port


def _log(msg: str) -> None:
    print(f"[bench live] {msg}", file=sys.stderr, flush=True)


def proc_cpu_s(pid: int) -> float | None:
    """utime + stime of a process, seconds (``/proc/<pid>/stat`` fields 14 and 15)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return None


#: After the replay, the bench waits for results still in flight at most this long, s (``drain_results``).
DRAIN_MAX_S = 10.0


def drain_results(url: str, *, max_s: float, quiet_s: float = 1.5, every_s: float = 0.5) -> int:
    """Wait until the gateway's ``results_received`` (``GET /status``) has not grown for ``quiet_s``, at most
    ``max_s``: a loaded system's backlog comes out instead of being counted as dropped LiDAR frames.
    Returns the count it settled at (-1 when the gateway did not answer)."""
    import httpx

    last, since, end = -1, time.time(), time.time() + max_s
    while time.time() < end:
        try:
            n = int(httpx.get(url + "/status", timeout=2).json().get("results_received", -1))
        except Exception:
            n = -1
        if n != last:
            last, since = n, time.time()
        elif time.time() - since >= quiet_s:
            break
        time.sleep(every_s)
    return last


def proc_thread_cpu_s(pid: int) -> dict[str, float]:
    """CPU seconds of a process's threads by kind: ``main`` (the thread whose id is the pid), ``zenoh``
    (the transport's threads, named by tokio/zenoh: ``rx-*``, ``tx-*``, ``net-*``, ``acc-*``, ``app-*``,
    ``tokio-*``), ``other``. Empty when the process is gone."""
    out = {"main": 0.0, "zenoh": 0.0, "other": 0.0}
    tick = os.sysconf("SC_CLK_TCK")
    try:
        tids = os.listdir(f"/proc/{pid}/task")
    except OSError:
        return {}
    for tid in tids:
        try:
            with open(f"/proc/{pid}/task/{tid}/stat") as f:
                head, _, rest = f.read().rpartition(")")
            fields = rest.split()
            cpu = (int(fields[11]) + int(fields[12])) / tick
        except (OSError, IndexError, ValueError):
            continue
        comm = head.partition("(")[2]
        kind = "main" if int(tid) == pid else (
            "zenoh" if comm.startswith(("rx-", "tx-", "net-", "acc-", "app-", "tokio", "zenoh", "keepalive"))
            else "other")
        out[kind] += cpu
    return out


def scene_config(scene: str, seconds: float, *, lidar_hz=None, camera_fps=None, persons=None, cameras=None):
    """A preset's SceneConfig with the benchmark's overrides."""
    from freecap_core.synthetic import preset_config

    cfg = preset_config(scene, seconds)
    if lidar_hz:
        cfg = replace(cfg, lidar_hz=float(lidar_hz))
    if persons:
        cfg = replace(cfg, people=(), num_people=int(persons))
    if cameras is not None:
        cfg = replace(cfg, cameras=tuple(cfg.cameras)[: int(cameras)])
    if camera_fps:
        cfg = replace(cfg, cameras=tuple(replace(c, fps=float(camera_fps)) for c in cfg.cameras))
    return cfg


def run_config(*, scene: str, seconds: float, lidar_hz: float, camera_fps: float, workdir: Path, seed: int = 0,
               offline: bool = False, matchers: int = 1, recording: Path | None = None, config=None,
               fusers: int = 1, solvers: int = 1, score: bool = True, hops: bool = False, bus: BusConfig | None = None,
               placement=None) -> dict:
    """One live run (see the module docstring); ``recording``: replay this recording (with its
    ground truth) instead of simulating ``scene``; ``config``: this SceneConfig instead of the preset's;
    ``fusers``/``solvers``: shards of each (with a merger); ``score``: evaluate the accuracy; ``hops``: the
    services write per-hop marks (``services.bus.hoptrace``) and the row gets ``hops``. ``bus``: the
    children's bus (default: a fresh loopback hub; with a secret each child authenticates as its role, the
    supervisor and the recorder as ``observer``); ``placement(ChildSpec) -> ChildSpec``: where each child runs
    (``freecap bench scale --hosts``: a ``prefix`` putting it on a namespaced host)."""
    import httpx

    from ...bus.hoptrace import HOP_TRACE_ENV
    from ...bus.recorder import Recorder
    from ...bus.recording import Recording
    from ...bus.session import open_session
    from ...sources.replay import open_start_gate, wait_for_gate_waiters
    from ...supervisor import Supervisor, SupervisorConfig, system_specs
    from ..evaluation import evaluate
    from ..simulate import simulate_recording

    cfg = config if config is not None else scene_config(scene, seconds, lidar_hz=lidar_hz, camera_fps=camera_fps)
    rec_dir, live_dir = workdir / "scene", workdir / "live"
    if recording is not None:
        rec_dir = Path(recording)
    else:
        _log(f"simulating {cfg.name} {seconds:.0f} s, LiDAR {lidar_hz:g} Hz, cameras {camera_fps:g} fps ...")
        simulate_recording(cfg, rec_dir, seed=seed, seconds=seconds, points=False, overwrite=True, progress=False)
    rec = Recording(rec_dir)
    n_lidar = sum(1 for s in rec.streams if s.startswith("lidar.") for _ in rec.iter_bytes(s))
    t0_lidar = min((fr.t for s in rec.streams if s.startswith("lidar.") for fr in _first(rec.iter_frames(s))),
                   default=0.0)
    hops_dir = workdir / "hops"
    env_before = os.environ.get(HOP_TRACE_ENV)
    if hops:  # the children inherit it (the supervisor passes its environment on)
        hops_dir.mkdir(exist_ok=True)
        os.environ[HOP_TRACE_ENV] = str(hops_dir)
    else:
        os.environ.pop(HOP_TRACE_ENV, None)
    n_cams = len([s for s in rec.streams if s.startswith("camera.")])
    port = free_port()
    bus = bus if bus is not None else BusConfig(hub=f"tcp/127.0.0.1:{free_port()}")
    place = placement or (lambda spec: spec)
    own_bus = replace(bus, user="observer") if bus.secret and not bus.user else bus
    specs, _ = system_specs(bus, replay=str(rec_dir), loop=False, port=port, matchers=matchers, fusers=fusers,
                            solvers=solvers, epoch=0.0)
    # the stages first; the sources once they listen, with an epoch a little ahead (no early frame lost)
    stages = [place(s) for s in specs if s.name not in ("lidar-ingest", "camera-ingest")]
    sup = Supervisor(stages, own_bus, SupervisorConfig(progress_s=2.0), progress=lambda ln: _log(ln))
    th = threading.Thread(target=sup.run, kwargs={"install_signals": False}, daemon=True)
    recorder = None
    try:
        th.start()
        url = f"http://127.0.0.1:{port}"
        deadline = time.time() + 90
        while time.time() < deadline:
            try:
                st = httpx.get(url + "/status", timeout=2).json()
                up = {x["name"] for x in st["services"] if x["alive"]}
                if {"fuser", "solver"} <= up and any(n.startswith("matcher") for n in up):
                    break
            except Exception:
                pass
            time.sleep(0.5)
        # the sources start at a start gate: each comes up (imports, connects, loads the recording) and waits;
        # once both wait, LiDAR time 0 is set 2 s ahead, so no early frame is lost however slow the start-up
        gate = Path(workdir) / "start-epoch"
        gate.unlink(missing_ok=True)
        src_specs, _ = system_specs(bus, replay=str(rec_dir), loop=False, port=port, epoch=0.0, epoch_file=str(gate))
        for s in src_specs[:2]:
            sup.add(place(s))
        gate_session = open_session(own_bus)
        try:
            wait_for_gate_waiters(gate_session, own_bus.site, gate, {"lidar-ingest": 1, "camera-ingest": 1},
                                  timeout_s=180.0)
        finally:
            gate_session.close()
        epoch = time.time() + 2.0
        recorder = Recorder(own_bus, live_dir, overwrite=True, metadata={"bench": "live", "epoch": epoch},
                            arrivals=True)
        recorder.start()
        open_start_gate(gate, epoch)
        t_start = epoch
        _log(f"replaying from {time.strftime('%H:%M:%S', time.localtime(epoch))} for {seconds:.0f} s ...")
        while time.time() < t_start:
            time.sleep(0.05)
        cpu0 = {n: proc_cpu_s(ch.proc.pid) for n, ch in sup.children.items()}
        thr0 = {n: proc_thread_cpu_s(ch.proc.pid) for n, ch in sup.children.items()}
        w0 = time.time()
        while time.time() < t_start + seconds + 2.0:
            time.sleep(0.2)
        drain_results(url, max_s=DRAIN_MAX_S)  # frames still in flight are late, not dropped
        wall = time.time() - w0
        cpu1 = {n: proc_cpu_s(ch.proc.pid) for n, ch in sup.children.items()}
        thr1 = {n: proc_thread_cpu_s(ch.proc.pid) for n, ch in sup.children.items()}
        status = httpx.get(url + "/status", timeout=10).json()
    finally:  # never leave children behind (Ctrl-C, an exception)
        if recorder is not None:
            recorder.close()
        sup.stop()
        th.join(60)
        if env_before is None:
            os.environ.pop(HOP_TRACE_ENV, None)
        else:
            os.environ[HOP_TRACE_ENV] = env_before

    lat = status["latency"]
    n_results = len({fr.seq for fr in Recording(live_dir).iter_frames("results.smpl")}) \
        if "results.smpl" in Recording(live_dir).streams else 0
    cpu = {n: round(100.0 * (cpu1[n] - cpu0[n]) / wall, 1) for n in cpu0 if cpu0[n] is not None and cpu1[n] is not None}
    restarts = {n: c["restarts"] for n, c in sup.child_status().items() if c["restarts"]}
    row = {
        "scene": scene, "persons": _persons(cfg),
        "cameras": n_cams, "lidar_hz": lidar_hz, "camera_fps": camera_fps, "seconds": seconds,
        "latency_p50_ms": _r(lat.get("p50_ms")), "latency_p99_ms": _r(lat.get("p99_ms")),
        "lidar_frames": n_lidar, "results": n_results,
        "lidar_frames_dropped_pct": round(100.0 * max(0, n_lidar - n_results) / max(1, n_lidar), 2),
        "cpu_pct": cpu, "restarts": restarts,
        "cpu_ms_per_lidar_frame": {n: round(1e3 * (cpu1[n] - cpu0[n]) / max(1, n_lidar), 2) for n in cpu},
        "cpu_ms_per_lidar_frame_threads": {
            n: {k: round(1e3 * (thr1[n][k] - thr0[n].get(k, 0.0)) / max(1, n_lidar), 2) for k in thr1[n]}
            for n in thr0 if thr0[n] and thr1.get(n)},
        "stage_ms_p50_p99": {sv["name"]: [_r(sv["latency"].get("p50_ms")), _r(sv["latency"].get("p99_ms"))]
                             for sv in status["services"] if sv["alive"] and (sv.get("latency") or {}).get("n")
                             and sv["name"] != "gateway"},
        "dropped": {},
    }
    for sv in status["services"]:  # per service (its shards summed): frames dropped, by source
        if sv["alive"] and sv["counters"].get("dropped"):
            d = row["dropped"].setdefault(sv["name"], {})
            for src, n in sv["counters"]["dropped"].items():
                d[src] = d.get(src, 0) + n
    merger = [sv["extra"] for sv in status["services"] if sv["name"] == "merger" and sv["alive"]]
    if merger:  # sharded: frames merged, shed by the shards, dropped incomplete (a shard lost its persons of them)
        row["merger"] = {k: merger[0].get(k) for k in ("merged", "shed", "incomplete", "overflow", "duplicates",
                                                       "lidar_seq_gaps", "results_seq_gaps")}
    try:
        row["stage_arrival_ms"] = stage_arrivals(Recording(live_dir), recorder.arrivals, epoch)
    except Exception as exc:  # a breakdown is a diagnostic: never lose the row for it
        _log(f"stage breakdown failed: {type(exc).__name__}: {exc}")
    if hops:
        try:
            from ...bus.hoptrace import load_marks

            arr = recorder.arrivals or {}
            res_walls = {round(fr.t, 6): w for fr, w in zip(Recording(live_dir).iter_frames("results.smpl"),
                                                             arr.get("results.smpl", []))} \
                if "results.smpl" in Recording(live_dir).streams else {}
            row["hops"] = hop_breakdown(load_marks(hops_dir), res_walls, epoch=epoch, t0=t0_lidar,
                                        wait_s=0.06)
        except Exception as exc:  # a diagnostic: never lose the row for it
            _log(f"hop breakdown failed: {type(exc).__name__}: {exc}")
    cam_in = cam_drop = cam_shed = 0
    for sv in status["services"]:
        if sv["name"] == "matcher":
            cam_in += sum(n for k, n in sv["counters"].get("in", {}).items() if k.startswith("camera/"))
            cam_drop += sum(n for k, n in sv["counters"].get("dropped", {}).items() if k.startswith("camera/"))
            cam_shed += sum(n for k, n in (sv["counters"].get("shed") or {}).items() if k.startswith("camera/"))
    row["camera_frames_dropped_pct"] = round(100.0 * cam_drop / max(1, cam_in), 2)
    row["camera_frames_shed_pct"] = round(100.0 * cam_shed / max(1, cam_in), 2)
    views: dict[str, int] = {}  # the fusers' views handed in with LiDAR frames, and those under a provisional offset
    levels: dict[str, int] = {}  # LiDAR frames fused per shedding level (freecap_core.shedding.LoadShedder)
    for sv in status["services"]:
        if sv["name"] == "fuser" and sv["alive"]:
            extra = sv.get("extra") or {}
            for counts in extra.get("views", {}).values():
                for k, v in counts.items():
                    views[k] = views.get(k, 0) + v
            for k, v in (extra.get("frames_by_shed_level") or {}).items():
                levels[k] = levels.get(k, 0) + v
    row["fuser_views"] = views
    row["fuser_shed_levels"] = dict(sorted(levels.items()))
    row["degraded"] = status.get("degraded", [])
    if not score:
        return row
    try:
        rep = evaluate(rec_dir, live_dir)
        row["j_err_ps_mm"] = _r((rep.get("persons") or {}).get("j_err_ps_mm"))
        row["coverage"] = _r((rep.get("persons") or {}).get("coverage"), 3)
    except Exception as exc:  # keep the timing figures even if scoring fails
        _log(f"evaluation failed: {type(exc).__name__}: {exc}")
        row["j_err_ps_mm"] = None
    if offline:
        row["offline_j_err_ps_mm"] = _offline_j_err(rec_dir, workdir)
    return row


def stage_arrivals(rec, arrivals: dict[str, list[float]], epoch: float) -> dict | None:
    """Per-stage arrival latency (ms after LiDAR capture) of the LiDAR frames that got a result; see the
    module docstring (``stage_arrival_ms``). ``arrivals``: the recorder's per-stream wall times, in the
    order of the recording's frames. None when nothing was recorded."""
    import numpy as np

    def timed(stream):
        if stream not in rec.streams or stream not in arrivals:
            return []
        return list(zip(rec.iter_frames(stream), arrivals[stream]))

    first: dict[str, dict[float, float]] = {"lidar": {}, "fused": {}, "result": {}}
    for name, stream in (("fused", "fused.joints"), ("result", "results.smpl")):
        for fr, wall in timed(stream):
            first[name].setdefault(round(fr.t, 6), wall)
    for stream in [s for s in rec.streams if s.startswith("lidar.") and s.endswith(".persons")]:
        for fr, wall in timed(stream):
            first["lidar"].setdefault(round(fr.t, 6), wall)
    # per camera: estimates in arrival order -> the first arrival at or past each LiDAR time
    cams = []
    for stream in [s for s in rec.streams if s.startswith("camera.") and s.endswith(".estimate")]:
        tl = np.array([fr.t_lidar for fr, _ in timed(stream)])
        wall = np.array(arrivals[stream][: len(tl)])
        if len(tl):
            # the earliest arrival among the estimates at or past t: a suffix minimum over t_lidar order
            order = np.argsort(tl, kind="stable")
            cams.append((tl[order], np.minimum.accumulate(wall[order][::-1])[::-1]))
    rows = []
    for t, w_res in first["result"].items():
        cap = epoch + t
        ready = [w[np.searchsorted(tls, t - 1e-3)] for tls, w in cams if tls[-1] >= t - 1e-3]
        rows.append([first["lidar"].get(t, np.nan) - cap, max(ready) - cap if ready else np.nan,
                     first["fused"].get(t, np.nan) - cap, w_res - cap])
    if not rows:
        return None
    a = 1e3 * np.array(rows)
    tail = a[a[:, 3] >= np.percentile(a[:, 3], 99)]
    out = {}
    for k, name in enumerate(("lidar", "cameras", "fused", "result")):
        col = a[:, k][np.isfinite(a[:, k])]
        out[name] = [_r(np.percentile(col, 50)), _r(np.percentile(col, 99))] if len(col) else None
    out["tail"] = [_r(np.nanmedian(tail[:, k])) if np.isfinite(tail[:, k]).any() else None for k in range(4)]
    return out


#: The hops of a LiDAR frame, in order: (name, (service, event) it ends at); the first starts at capture.
LIDAR_HOPS = (("ingest", ("lidar-ingest", "publish")), ("to_fuser", ("fuser", "recv")),
              ("fuser_queue", ("fuser", "start")), ("camera_wait", ("fuser", "release")),
              ("fuse", ("fuser", "publish")), ("to_solver", ("solver", "recv")),
              ("solver_queue", ("solver", "start")), ("solve", ("solver", "publish")),
              ("merge", ("merger", "publish")))
#: The hops of the camera frame a LiDAR frame waited for last: (name, (service, event)).
CAMERA_HOPS = (("ingest", ("camera-ingest", "publish")), ("to_matcher", ("matcher", "recv")),
               ("matcher_queue", ("matcher", "start")), ("match", ("matcher", "publish")),
               ("to_fuser", ("fuser", "estimate_recv")), ("fuser_queue", ("fuser", "estimate_start")))


#: A frame held this long for the cameras (ms, ``camera_wait``) is counted in ``hops.held``.
HELD_MS = 10.0


def hop_breakdown(marks: dict, result_walls: dict[float, float], *, epoch: float, t0: float,
                  wait_s: float) -> dict | None:
    """Per-hop latency of the LiDAR frames that got a result, from the services' marks (see the module
    docstring, ``hops``). ``marks``: ``services.bus.hoptrace.load_marks``; ``result_walls``: LiDAR time
    (rounded to 1 µs) -> wall time the result reached the bench; capture wall time = ``epoch + t - t0``;
    ``wait_s``: the fuser's longest wait for cameras (a release this late is the timeout's)."""
    import numpy as np

    def walls(service, event, key=lambda m: round(m[3], 6)):
        """The latest wall time of each frame's mark (shards: the last shard's)."""
        out: dict = {}
        for ev, src, seq, t, w in marks.get(service, ()):
            if ev == event:
                k = key((ev, src, seq, t, w))
                out[k] = max(w, out.get(k, -np.inf))
        return out

    lidar = {name: walls(*at) for name, at in LIDAR_HOPS}
    if not lidar["camera_wait"]:
        return None
    cam = {name: walls(*at, key=lambda m: (m[1], m[2])) for name, at in CAMERA_HOPS}
    # the fuser's estimates in arrival order, per camera: (t_lidar, dequeued wall, seq)
    est: dict[str, list] = {}
    for ev, src, seq, t, w in marks.get("fuser", ()):
        if ev == "estimate_start":
            est.setdefault(src, []).append((t, w, seq))
    cam_true_t = {(src, seq): t for ev, src, seq, t, w in marks.get("camera-ingest", ()) if ev == "publish"}
    rows, cam_rows, released = [], [], {"cameras": 0, "timeout": 0, "no_wait": 0}
    for t, w_res in result_walls.items():
        cap = epoch + t - t0
        chain, prev = [], cap
        for name, _ in LIDAR_HOPS:
            w = lidar[name].get(t)
            if w is None:
                chain.append(np.nan)
                continue
            chain.append(w - prev)
            prev = w
        chain.append(w_res - prev)  # to the gateway (the bench's recorder beside it)
        chain.append(w_res - cap)
        rows.append(chain)
        # from the frame's arrival in the fuser's inbox, as the fuser's wait runs (not from its dequeue: a frame
        # dequeued late and released at once waited its whole wait in the queue)
        start, rel = lidar["to_fuser"].get(t), lidar["camera_wait"].get(t)
        if start is None or rel is None:
            continue
        if rel - start >= wait_s:
            released["timeout"] += 1
            continue
        # per camera: the first estimate (in arrival order) at or past t, dequeued by the release
        crit = None
        for c, lst in est.items():
            hit = next(((tt, w, seq) for tt, w, seq in lst if tt >= t - 1e-3), None)
            if hit is not None and hit[1] <= rel + 1e-4 and hit[1] >= start - 1e-4 and (crit is None or hit[1] > crit[1][1]):
                crit = (c, hit)
        if crit is None:
            released["no_wait"] += 1
            continue
        released["cameras"] += 1
        c, (_, _, seq) = crit
        t_true = cam_true_t.get((c, seq))
        if t_true is None:
            continue
        prev = epoch + t_true - t0
        cchain = [prev - cap]
        for name, _ in CAMERA_HOPS:
            w = cam[name].get((c, seq))
            cchain.append(np.nan if w is None else w - prev)
            prev = prev if w is None else w
        cam_rows.append(cchain)

    def table(a, names):
        a = 1e3 * np.array(a, float)
        out = {}
        for k, name in enumerate(names):
            col = a[:, k][np.isfinite(a[:, k])]
            if len(col):
                out[name] = [_r(np.percentile(col, 50)), _r(np.percentile(col, 99))]
        return out

    names = [n for n, _ in LIDAR_HOPS] + ["to_gateway", "total"]
    out = {"frames": len(rows), "released": released, "lidar": table(rows, names) if rows else {},
           "held": _held(marks.get("fuser", ()), lidar["fuser_queue"], lidar["camera_wait"])}
    if cam_rows:
        out["camera"] = table(cam_rows, ["phase"] + [n for n, _ in CAMERA_HOPS])
    return out


def _held(fuser_marks, starts: dict, releases: dict) -> dict:
    """``hops.held`` (module docstring): ``{what was still open: [frames, median camera_wait ms]}``."""
    import numpy as np

    open_at: dict = {}
    for ev, _src, _seq, t, _w in fuser_marks:
        if ev.startswith("wait_") and ev.endswith("_open"):
            open_at.setdefault(round(t, 6), set()).add(ev[len("wait_"):-len("_open")])
    held: dict[str, list[float]] = {}
    for t, rel in releases.items():
        start = starts.get(t)
        if start is None or 1e3 * (rel - start) < HELD_MS:
            continue
        kinds = sorted(open_at.get(t, set()) - {"unusable", "late"})  # neither is waited for
        held.setdefault("+".join(kinds) or "none", []).append(1e3 * (rel - start))
    return {k: [len(v), _r(float(np.median(v)))] for k, v in sorted(held.items())}


def _first(it):
    for x in it:
        return [x]
    return []


def _persons(cfg) -> int:
    return len(cfg.people) + int(cfg.num_people)


def _r(v, nd=1):
    return None if v is None or v != v else round(float(v), nd)


def _offline_j_err(rec_dir: Path, workdir: Path):
    from freecap_core.pipeline import PipelineConfig, run_offline

    from ...bus.recording import Recording, RecordingWriter
    from ..evaluation import evaluate

    rec = Recording(rec_dir)
    streams = [s for s in rec.streams if s.startswith(("lidar.", "camera.")) and s.endswith(("persons", "keypoints"))]
    frames = (fr for _, fr in _lidar_time_merge(rec, streams))
    _log("offline pipeline on the same frames ...")
    # causal, like the live fuser: no fixed-lag smoother, no backward matching pass
    res = run_offline(frames, config=PipelineConfig(smoother_lag_frames=0, two_way_matching=False))
    out = workdir / "offline"
    with RecordingWriter(out, overwrite=True) as w:
        for r in res.results:
            w.append("results.smpl", r)
    return _r((evaluate(rec_dir, out).get("persons") or {}).get("j_err_ps_mm"))


def _lidar_time_merge(rec, streams):
    """Frames of a recording merged in LiDAR time (camera t + the scene's clock offset)."""
    from ...sources.replay import recording_clock_offsets

    offs = recording_clock_offsets(rec)
    items = []
    for s in streams:
        for fr in rec.iter_frames(s):
            off = offs.get(getattr(fr, "camera_id", None), 0.0)
            items.append((fr.t + off, 0 if s.startswith("lidar.") else 1, s, fr))
    items.sort(key=lambda x: (x[0], x[1]))
    return [(s, fr) for _, _, s, fr in items]


def register(sub) -> None:
    p = sub.add_parser("live", help="latency, drops, CPU and accuracy of the live system (separate processes)",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("--quick", action="store_true", help="15-s runs instead of 60-s runs")
    p.add_argument("--json", action="store_true", help='print {"rows": [...]} on stdout')
    p.add_argument("--scene", default="ten_people_4cams", help="synthetic preset (default ten_people_4cams)")
    p.add_argument("--seconds", type=float, default=None, help="run length per configuration, s")
    p.add_argument("--lidar-hz", type=float, action="append", default=None,
                   help="LiDAR rate(s) to run (repeatable; default 10 and 20)")
    p.add_argument("--camera-fps", type=float, default=30.0, help="every camera's frame rate (default 30)")
    p.add_argument("--offline", action="store_true", help="also score the offline pipeline on the same frames")
    p.add_argument("--matchers", type=int, default=1, help="matcher processes (default 1)")
    p.add_argument("--fusers", type=int, default=1, help="fuser shards sharing the persons, with a merger (default 1)")
    p.add_argument("--solvers", type=int, default=1, help="solver shards sharing the persons (default 1)")
    p.add_argument("--hops", action="store_true",
                   help="the services mark every hop of every frame; rows get the per-hop latency (hops)")
    p.set_defaults(func=main)


def main(args) -> int:
    import logging

    logging.getLogger("httpx").setLevel(logging.WARNING)
    seconds = args.seconds or (15.0 if args.quick else 60.0)
    rates = args.lidar_hz or [10.0, 20.0]
    rows = []
    with tempfile.TemporaryDirectory(prefix="freecap-bench-live-") as tmp:
        for hz in rates:
            wd = Path(tmp) / f"hz{hz:g}"
            wd.mkdir()
            rows.append(run_config(scene=args.scene, seconds=seconds, lidar_hz=hz, camera_fps=args.camera_fps,
                                   workdir=wd, offline=args.offline, matchers=args.matchers,
                                   fusers=args.fusers, solvers=args.solvers, hops=args.hops))
            _log(json.dumps(rows[-1]))
    if args.json:
        print(json.dumps({"rows": rows}))
    else:
        cols = ["persons", "cameras", "lidar_hz", "camera_fps", "latency_p50_ms", "latency_p99_ms",
                "lidar_frames_dropped_pct", "j_err_ps_mm"] + (["offline_j_err_ps_mm"] if args.offline else [])
        print(" | ".join(cols) + " | cpu_pct | restarts")
        for r in rows:
            print(" | ".join(str(r.get(c)) for c in cols) + " | " + ", ".join(f"{k} {v}" for k, v in r["cpu_pct"].items())
                  + " | " + (", ".join(f"{k} {v}" for k, v in r["restarts"].items()) or "none"))
        for r in rows:
            sa = r.get("stage_arrival_ms")
            if sa:
                print(f"{r['lidar_hz']:g} Hz, ms after capture [p50, p99]: " + ", ".join(
                    f"{k} {sa[k]}" for k in ("lidar", "cameras", "fused", "result")) + f"; slowest 1% (medians): {sa['tail']}")
            print(f"{r['lidar_hz']:g} Hz, CPU ms per LiDAR frame: "
                  + ", ".join(f"{k} {v}" for k, v in r["cpu_ms_per_lidar_frame"].items()))
            hp = r.get("hops")
            if hp:
                print(f"{r['lidar_hz']:g} Hz, hops of the LiDAR frame, ms [p50, p99]: "
                      + ", ".join(f"{k} {v}" for k, v in hp["lidar"].items()))
                print(f"{r['lidar_hz']:g} Hz, hops of the camera frame waited for last: "
                      + ", ".join(f"{k} {v}" for k, v in hp.get("camera", {}).items()) + f"; released by {hp['released']}"
                      + f"; held for cameras by {hp.get('held')}")
    return 0
