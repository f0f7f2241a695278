"""``freecap bench scale``: the live system at 10-30 people x 4-16 cameras, its cost growth and capacity.

Per configuration (people x cameras, every camera at 30 fps, LiDAR 10 Hz) a synthetic scene is simulated —
the ``ten_people_4cams`` preset's people and cameras, its four cameras repeated around the area for more —
and replayed in real time through the whole live system (``freecap bench live``'s run: lidar-ingest,
camera-ingest, ``--shards N`` matcher, fuser and solver shards each (with the merger when N > 1), the
gateway). ``--hosts N`` (N >= 4) runs it across hosts instead: network namespaces on one bridge
(:mod:`services.offline.bench.namespaces`; needs root) for a LiDAR host, a camera host and N - 3 compute hosts
(the matcher, fuser and solver shards and the merger dealt round-robin over them), this machine's own namespace
being the gateway host; each host runs its own ``freecap router`` (linked over TLS to the first compute host's),
every service is a client of its host's router, and the bus is secured (the site's secret, a role per service),
as ``tests/services/test_multihost.py`` runs it. Reported per row: ``persons``, ``cameras``, ``hosts``
(1: one machine), ``shards``,
``latency_p50_ms``, ``latency_p99_ms``, ``lidar_frames_dropped_pct``, ``camera_frames_dropped_pct``,
``cpu_pct`` per stage (100 = one core; shards summed), ``degraded`` (work shed, ``/status``) and, with
shards, ``merger`` (frames merged, shed by the shards' LiDAR thinning, incomplete, overflow, seq gaps).

Then per stage a least-squares fit of ``log cpu = log k + a log people + b log cameras`` over the rows (the
cost per second at a fixed LiDAR rate), printed as ``cost ∝ people^a × cameras^b``, and the capacity it
implies: the cores needed at 30 people x 16 cameras, people per core at 4 cameras and cameras per core at
10 people. On an overloaded machine the cost is what the stages got, not what they wanted (the fuser sheds
camera work, the matchers camera frames): read the fit from the rows without drops.

Default: 10/20/30 people x 4/8/16 cameras, 20-s runs (under 10 minutes); ``--quick``: three 8-s runs
(10x4, 20x4, 10x8), about a minute. ``--json`` prints ``{"rows": [...], "fit": {...}, "capacity": {...}}``.
"""

from __future__ import annotations

import contextlib
import json
import math
import os
import sys
import tempfile
from dataclasses import replace
from pathlib import Path

from .live import run_config, scene_config

#: The stages whose cost is fitted (children named ``<stage>`` or ``<stage>-<i>``).
STAGES = ("matcher", "fuser", "solver", "merger", "lidar-ingest", "camera-ingest", "gateway")


def _log(msg: str) -> None:
    print(f"[bench scale] {msg}", file=sys.stderr, flush=True)


def scale_scene(persons: int, cameras: int, seconds: float, *, fps: float = 30.0, lidar_hz: float = 10.0):
    """``ten_people_4cams`` with ``persons`` people and ``cameras`` cameras (its 4 repeated, turned by
    360 / ceil(cameras / 4) degrees per repeat), every camera at ``fps``."""
    base = scene_config("ten_people_4cams", seconds, lidar_hz=lidar_hz, camera_fps=fps, persons=persons)
    cams = list(base.cameras)
    reps = math.ceil(cameras / len(cams))
    out = []
    for k in range(cameras):
        c, r = cams[k % len(cams)], k // len(cams)
        out.append(c if r == 0 else replace(c, camera_id=f"{c.camera_id}r{r}", azimuth_deg=c.azimuth_deg + 360.0 * r / reps))
    area = 10.0 + 2.0 * max(0, persons - 10) / 10  # room for the crowd
    return replace(base, name=f"scale_{persons}p_{cameras}c", cameras=tuple(out), area_size_m=(area, area))


def stage_of(child: str) -> str:
    base, _, idx = child.rpartition("-")
    return base if idx.isdigit() and base else child


def fit_growth(rows: list[dict]) -> dict:
    """Per stage ``{"a", "b", "k"}`` of ``cpu_pct = k people^a cameras^b`` (least squares in logs); a or b is
    None where the rows do not vary that factor."""
    import numpy as np

    out = {}
    for stage in STAGES:
        pts = [(r["persons"], r["cameras"], r["cpu_pct"].get(stage)) for r in rows]
        pts = [(p, c, v) for p, c, v in pts if v and v > 0]
        if len(pts) < 2:
            continue
        P, C, V = (np.log(np.array(x, float)) for x in zip(*pts))
        cols, names = [np.ones_like(P)], ["k"]
        if np.ptp(P) > 0:
            cols.append(P)
            names.append("a")
        if np.ptp(C) > 0:
            cols.append(C)
            names.append("b")
        coef = np.linalg.lstsq(np.stack(cols, 1), V, rcond=None)[0]
        f = dict(zip(names, coef.tolist()))
        out[stage] = {"k": round(math.exp(f["k"]), 4), "a": round(f["a"], 2) if "a" in f else None,
                      "b": round(f["b"], 2) if "b" in f else None}
    return out


def predict_cores(fit: dict, persons: float, cameras: float) -> float:
    """Cores (1 = 100 % of one core) the fitted stages need at ``persons`` x ``cameras``."""
    return sum(f["k"] * persons ** (f["a"] or 0.0) * cameras ** (f["b"] or 0.0) for f in fit.values()) / 100.0


def capacity(fit: dict) -> dict:
    def solve(fn):  # the largest x in [1, 1000] with fn(x) <= 1 core (bisection on a monotone cost)
        lo, hi = 0.0, 1000.0
        if fn(1.0) > 1.0:
            return 0.0
        for _ in range(50):
            mid = 0.5 * (lo + hi)
            lo, hi = (mid, hi) if fn(mid) <= 1.0 else (lo, mid)
        return round(lo, 1)

    return {"cores_at_30p_16c": round(predict_cores(fit, 30, 16), 2),
            "cores_per_stage_at_30p_16c": {s: round(f["k"] * 30 ** (f["a"] or 0) * 16 ** (f["b"] or 0) / 100, 2)
                                           for s, f in fit.items()},
            "people_per_core_at_4c": solve(lambda p: predict_cores(fit, p, 4)),
            "cameras_per_core_at_10p": solve(lambda c: predict_cores(fit, 10, c))}


def _router_up(log: Path, timeout_s: float = 60.0) -> None:
    import time

    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if log.exists() and "freecap router" in log.read_text():
            return
        time.sleep(0.2)
    raise RuntimeError(f"a router did not start: {log.read_text()[-2000:] if log.exists() else 'no log'}")


@contextlib.contextmanager
def namespaced_hosts(hosts: int, workdir: Path, site: str = "bench"):
    """Yield ``(bus, placement)`` for :func:`services.offline.bench.live.run_config` across ``hosts`` hosts (see
    the module docstring); the routers and namespaces are removed afterwards."""
    import signal
    import subprocess

    from ...bus.secrets import ensure_secret
    from ...bus.session import BusConfig, free_port
    from .namespaces import lan, namespaces_unavailable

    if hosts < 4:
        raise ValueError(f"--hosts {hosts}: 1 (this machine) or at least 4 (LiDAR, camera, compute, gateway)")
    why = namespaces_unavailable()
    if why:
        raise RuntimeError(f"--hosts needs network namespaces: {why}")
    sec = ensure_secret(site, workdir / "secret")
    hub = f"tcp/127.0.0.1:{free_port()}"  # the same port on every host: each namespace has its own loopback
    names = ("lidar", "camera", *(f"compute{i}" for i in range(hosts - 3)))
    routers: list[subprocess.Popen] = []
    with lan(names) as lan_hosts:
        centre = lan_hosts["compute0"]
        here = centre.ip.rsplit(".", 1)[0] + ".1"

        def router(name, ns, ip, connect):
            argv = [sys.executable, "-m", "services.cli", "router", "--site", site, "--hub", hub, "--listen",
                    f"tcp/{ip}:7447", "--secret", str(sec.path), *(["--connect", f"tcp/{connect}:7447"] if connect else [])]
            log = workdir / f"router-{name}.log"
            with open(log, "wb") as f:
                routers.append(subprocess.Popen((["ip", "netns", "exec", ns] if ns else []) + argv, stdout=f,
                                                stderr=subprocess.STDOUT, start_new_session=True))
            return log

        try:
            logs = [router("compute0", centre.netns, centre.ip, None)]
            logs += [router(n, h.netns, h.ip, centre.ip) for n, h in lan_hosts.items() if n != "compute0"]
            logs.append(router("gateway", None, here, centre.ip))
            for log in logs:
                _router_up(log)
            _log(f"{hosts} hosts: " + ", ".join(f"{n} {h.ip}" for n, h in lan_hosts.items()) + f", gateway {here} (here)")
            compute = [lan_hosts[f"compute{i}"] for i in range(hosts - 3)]
            dealt: dict[str, int] = {}

            def placement(spec):
                stage = stage_of(spec.name)
                if stage == "gateway":
                    return spec
                if stage in ("lidar-ingest", "camera-ingest"):
                    h = lan_hosts["lidar" if stage == "lidar-ingest" else "camera"]
                else:
                    k = dealt.setdefault(spec.name, len(dealt))
                    h = compute[k % len(compute)]
                return replace(spec, prefix=("ip", "netns", "exec", h.netns))

            yield BusConfig(site=site, connect=(hub,), secret=str(sec.path)), placement
        finally:
            for p in routers:
                with contextlib.suppress(ProcessLookupError):
                    os.killpg(p.pid, signal.SIGTERM)
            for p in routers:
                try:
                    p.wait(timeout=15)
                except subprocess.TimeoutExpired:
                    os.killpg(p.pid, signal.SIGKILL)


def register(sub) -> None:
    p = sub.add_parser("scale", help="the live system at 10-30 people x 4-16 cameras: latency, drops, CPU, growth",
                       description=(__doc__ or "").strip().splitlines()[0])
    p.add_argument("--quick", action="store_true", help="three 8-s runs (about a minute)")
    p.add_argument("--json", action="store_true", help='print {"rows": [...], "fit": ..., "capacity": ...}')
    p.add_argument("--shards", type=int, default=1, help="matcher, fuser and solver shards each (default 1)")
    p.add_argument("--hosts", type=int, default=1,
                   help="1: one machine (default); N >= 4: across N namespaced hosts with a router each (needs root)")
    p.add_argument("--seconds", type=float, default=None, help="run length per configuration, s")
    p.add_argument("--persons", type=int, action="append", default=None, help="people (repeatable)")
    p.add_argument("--cameras", type=int, action="append", default=None, help="cameras (repeatable)")
    p.set_defaults(func=main)


def main(args) -> int:
    import logging

    logging.getLogger("httpx").setLevel(logging.WARNING)
    seconds = args.seconds or (8.0 if args.quick else 20.0)
    if args.persons or args.cameras:
        grid = [(p, c) for p in (args.persons or [10]) for c in (args.cameras or [4])]
    else:
        grid = [(10, 4), (20, 4), (10, 8)] if args.quick else [(p, c) for p in (10, 20, 30) for c in (4, 8, 16)]
    n = args.shards
    rows = []
    with tempfile.TemporaryDirectory(prefix="freecap-bench-scale-") as tmp, contextlib.ExitStack() as stack:
        where = {}
        if args.hosts != 1:
            try:
                bus, placement = stack.enter_context(namespaced_hosts(args.hosts, Path(tmp)))
            except (ValueError, RuntimeError) as exc:
                print(f"freecap bench scale: {exc}", file=sys.stderr)
                return 2
            where = {"bus": bus, "placement": placement}
        for persons, cams in grid:
            wd = Path(tmp) / f"p{persons}c{cams}"
            wd.mkdir()
            cfg = scale_scene(persons, cams, seconds)
            r = run_config(scene=cfg.name, seconds=seconds, lidar_hz=10.0, camera_fps=30.0, workdir=wd, config=cfg,
                           matchers=n, fusers=n, solvers=n, score=False, **where)
            per_stage: dict[str, float] = {}
            for child, v in r["cpu_pct"].items():
                per_stage[stage_of(child)] = round(per_stage.get(stage_of(child), 0.0) + v, 1)
            row = {"persons": r["persons"], "cameras": r["cameras"], "hosts": args.hosts, "shards": n,
                   "latency_p50_ms": r["latency_p50_ms"], "latency_p99_ms": r["latency_p99_ms"],
                   "lidar_frames_dropped_pct": r["lidar_frames_dropped_pct"],
                   "camera_frames_dropped_pct": r["camera_frames_dropped_pct"], "cpu_pct": per_stage,
                   "degraded": r.get("degraded", []), "restarts": r["restarts"],
                   "dropped": {k: sum(v.values()) for k, v in r.get("dropped", {}).items()},
                   **({"merger": r["merger"]} if "merger" in r else {})}
            rows.append(row)
            _log(json.dumps(row))
    fit = fit_growth(rows)
    cap = capacity(fit) if fit else {}
    if args.json:
        print(json.dumps({"rows": rows, "fit": fit, "capacity": cap}))
        return 0
    cols = ["persons", "cameras", "hosts", "shards", "latency_p50_ms", "latency_p99_ms", "lidar_frames_dropped_pct",
            "camera_frames_dropped_pct"]
    print(" | ".join(cols) + " | cpu_pct")
    for r in rows:
        print(" | ".join(str(r[c]) for c in cols) + " | " + ", ".join(f"{k} {v}" for k, v in r["cpu_pct"].items()))
    for s, f in fit.items():
        print(f"{s}: cost ∝ people^{f['a']} × cameras^{f['b']} (k {f['k']} % of a core)")
    for k, v in cap.items():
        print(f"{k}: {v}")
    return 0
