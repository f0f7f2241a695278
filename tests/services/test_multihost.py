"""Multi-host for real: four network namespaces stand in for a LiDAR host, a camera host, a compute host and a
gateway host on one LAN bridge (tests/services/netkit.py), each with its own ``freecap router``; every service
is a client of its host's router, the routers are linked over TLS, and every link authenticates with the
site's credentials (each host holds only its roles' part of the secret).

The compute host runs ``freecap up --only matcher,fuser,solver --fusers 2 --solvers 2`` (shards and the merger
on a secured bus). Observers (role ``observer``) on the LiDAR, compute and gateway hosts record what each host
sees: the LiDAR frames published, the results the compute host publishes (*accepted*: the merger made them and
the compute host's router took them) and the results arriving at the gateway host.

Checks: results cross the hosts; then, one after the other, the LiDAR host's cable cut for 5 s, the LiDAR
host's router stopped for 5 s and restarted, the gateway host's cable cut for 5 s, the compute host's router
stopped for 5 s and restarted, the gateway host's router stopped for 5 s and restarted: each time fresh results
(of LiDAR frames captured after the link or router returned) reach the gateway within 5 s, no service restarts, the LiDAR frames lost meanwhile are counted (all
inside the outage), and every accepted result reaches the gateway service (its results recording: live, or
fetched from the producer's outbox when Zenoh had no route to the gateway at the moment it was published;
services.bus.outbox) and the gateway gave none up (0 lost). About 110 s in all.
"""

from __future__ import annotations

import json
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
import netkit  # noqa: E402

from services.bus.recording import Recording  # noqa: E402
from services.bus.secrets import ensure_secret, export_secret  # noqa: E402

WHY_NOT = netkit.namespaces_unavailable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(WHY_NOT is not None, reason=f"multi-host test: {WHY_NOT}")]

SITE = "hall"
PORT = 7447  # the same on every host: each namespace has its own addresses
HUB = f"tcp/127.0.0.1:{PORT}"
HTTP_PORT = 8000
SCENE = ["--scene", "single_walker", "--seconds", "4", "--loop"]
#: The roles each host holds (``router`` for its router; ``observer`` for the test's observer there).
ROLES = {"lidar": ("router", "lidar", "observer"), "camera": ("router", "camera"),
         "compute": ("router", "matcher", "fuser", "solver", "observer"), "gateway": ("router", "gateway", "observer")}
OUTAGE_S = 5.0
RESUME_S = 5.0

#: Runs on a host: a client of its router as ``observer``; appends one JSON line per frame on KEYS:
#: ``{"k": "lidar" | "results", "t": LiDAR time, "seq", "n": persons, "wall": arrival}``.
OBSERVER = r"""
import json, os, signal, threading
from services.bus import schema
from services.bus.session import BusConfig, open_session
a = json.loads(os.environ["FC_OBS"])
stop = threading.Event()
signal.signal(signal.SIGTERM, lambda *_: stop.set())
s = open_session(BusConfig(site=a["site"], connect=(a["endpoint"],), user="observer", secret=a["secret"]))
out = open(a["out"], "a", buffering=1)
lock = threading.Lock()
def on(sample):
    import time
    wall = time.time()
    try:
        fr = schema.decode(sample.payload.to_bytes())
    except Exception:
        return
    n = len(fr.persons) if hasattr(fr, "persons") else int(fr.num_persons)
    with lock:
        out.write(json.dumps({"k": str(sample.key_expr).split("/")[2], "t": float(fr.t), "seq": int(fr.seq), "n": n,
                              "wall": wall}) + "\n")
subs = [s.declare_subscriber(k, on) for k in a["keys"]]
print("observer up", flush=True)
stop.wait()
[x.undeclare() for x in subs]; s.close()
"""


def _lines(path: Path, kind: str = "results") -> list[dict]:
    if not path.exists():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            r = json.loads(line)
        except ValueError:
            continue  # a line being written
        if r["k"] == kind:
            out.append(r)
    return out


class Site:
    """The running four-host site (see the module docstring)."""

    def __init__(self, hosts: dict, tmp: Path):
        self.hosts, self.tmp = hosts, tmp
        self.procs: dict[str, subprocess.Popen] = {}
        full = ensure_secret(SITE, tmp / "secret-full")
        self.token = full.tokens["gateway"]
        self.secrets = {h: str(export_secret(full, tmp / f"secret-{h}", ROLES[h])) for h in hosts}
        self.env = {"FREECAP_CONFIG_DIR": str(tmp / "config"), "FREECAP_GATEWAY_RESULTS": str(tmp / "results")}
        self.url = f"http://{hosts['gateway'].ip}:{HTTP_PORT}"

    def start(self, name: str, host: str, argv: list[str], env: dict | None = None) -> subprocess.Popen:
        p = self.hosts[host].popen(argv, log=self.tmp / f"{name}.log", env={**self.env, **(env or {})})
        self.procs[name] = p
        return p

    def bus(self, host: str, user: str | None) -> list[str]:
        return ["--site", SITE, "--connect", HUB, "--secret", self.secrets[host], *(["--user", user] if user else [])]

    def router_argv(self, host: str) -> list[str]:
        h = self.hosts[host]
        argv = ["router", "--site", SITE, "--hub", HUB, "--listen", f"tcp/{h.ip}:{PORT}", "--secret", self.secrets[host]]
        if host != "compute":  # a star around the compute host (any tree works; docs/bus.md)
            argv += ["--connect", f"tcp/{self.hosts['compute'].ip}:{PORT}"]
        return argv

    def start_router(self, host: str) -> None:
        log = self.tmp / f"router-{host}.log"
        before = log.read_text().count("freecap router") if log.exists() else 0
        self.start(f"router-{host}", host, self.router_argv(host))
        lk.wait_for(lambda: log.exists() and log.read_text().count("freecap router") > before, 60,
                    what=f"the {host} router")

    def observe(self, host: str, *keys: str) -> Path:
        out = self.tmp / f"seen-{host}.jsonl"
        self.start(f"observer-{host}", host, ["-c", OBSERVER], env={"FC_OBS": json.dumps(
            {"site": SITE, "endpoint": HUB, "secret": self.secrets[host], "keys": list(keys), "out": str(out)})})
        return out

    def status(self) -> dict:
        return httpx.get(self.url + "/status", headers={"Authorization": f"Bearer {self.token}"}, timeout=5).json()

    def logs(self) -> str:
        return "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(self.tmp.glob("*.log")))

    def stop(self) -> None:
        for p in self.procs.values():
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs.values():
            try:
                p.wait(timeout=15)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait(timeout=5)


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("multihost")
    with netkit.lan(("lidar", "camera", "compute", "gateway")) as hosts:
        s = Site(hosts, tmp)
        try:
            for h in ("compute", "lidar", "camera", "gateway"):
                s.start_router(h)
            s.seen = {"lidar": s.observe("lidar", f"freecap/{SITE}/lidar/*/persons"),
                      "compute": s.observe("compute", f"freecap/{SITE}/results/smpl", f"freecap/{SITE}/lidar/*/persons"),
                      "gateway": s.observe("gateway", f"freecap/{SITE}/results/smpl")}
            s.start("compute-up", "compute", ["up", *s.bus("compute", None), "--only", "matcher,fuser,solver",
                                              "--fusers", "2", "--solvers", "2"])
            s.start("gateway", "gateway", ["run", "gateway", *s.bus("gateway", "gateway"), "--host",
                                           hosts["gateway"].ip, "--port", str(HTTP_PORT)])
            epoch = repr(time.time() + 10.0)  # every host's sources share it (latency, camera sync)
            s.start("lidar-ingest", "lidar", ["run", "lidar-ingest", *s.bus("lidar", "lidar"), *SCENE, "--epoch", epoch])
            s.start("camera-ingest", "camera", ["run", "camera-ingest", *s.bus("camera", "camera"), *SCENE,
                                                "--epoch", epoch])
            try:
                lk.wait_for(lambda: len(_lines(s.seen["gateway"])) >= 20, 120, every=0.5, what="results at the gateway")
            except TimeoutError:
                raise AssertionError("no results at the gateway host:\n" + s.logs()) from None
            yield s
        finally:
            s.stop()


def _pids(s: Site) -> dict:
    return {n: p.pid for n, p in s.procs.items() if p.poll() is None}


def _restarts(st: dict) -> dict:
    sups = [x for x in st["services"] if x["name"] == "supervisor" and x["alive"]]
    return {n: c["restarts"] for sup in sups for n, c in sup["extra"]["children"].items()}


def test_the_pipeline_runs_across_four_hosts(site):
    st = site.status()
    alive = sorted({x["name"] for x in st["services"] if x["alive"]})
    for svc in ("lidar-ingest", "camera-ingest", "matcher", "fuser", "solver", "merger", "gateway", "supervisor"):
        assert svc in alive, (svc, alive)
    fusers = [x for x in st["services"] if x["name"] == "fuser" and x["alive"]]
    assert len(fusers) == 2 and all(x["extra"].get("live_shards") == [0, 1] for x in fusers), fusers
    assert st["results_received"] > 0
    got = _lines(site.seen["gateway"])
    assert all(r["n"] >= 1 for r in got[-10:]), got[-10:]  # the walker, solved by the shards, merged
    assert set(_restarts(st).values()) == {0}, _restarts(st)


def _outage(site: Site, cut, restore) -> dict:
    """Run one outage (``cut()``, then ``restore()`` after OUTAGE_S) and account for every frame around it."""
    pids = _pids(site)
    t_cut = time.time()
    cut()
    time.sleep(OUTAGE_S)
    restore()
    t_back = time.time()
    base = _lidar_time_base(site)

    def fresh():  # a result of a LiDAR frame captured after the link returned, at the gateway host
        return [r for r in _lines(site.seen["gateway"]) if base + r["t"] >= t_back]
    try:
        first = lk.wait_for(lambda: fresh(), 30, every=0.1, what="fresh results after the outage")[0]
    except TimeoutError:
        raise AssertionError("results did not resume:\n" + site.logs()) from None
    time.sleep(3.0)  # let what is in flight arrive
    # and what the gateway found missing (a gap before the fresh results, a tail the producer announced) be
    # fetched from the producer's outbox or given up: it decides by counting the producer's heartbeats
    lk.wait_for(lambda: site.status()["gateway"]["results_recovery"]["missing"] == 0, 60, every=0.5,
                what="the gateway's missing results fetched or counted lost")
    horizon = time.time() - 2.0
    # LiDAR frames published on the LiDAR host, and those that reached the compute host (its fuser's input)
    # the replay publishes one LiDAR frame every PERIOD of LiDAR time: the frames that should exist (a LiDAR host
    # without its router publishes into the void, so its observer cannot list them)
    seen = sorted(r["t"] for r in _lines(site.seen["lidar"], "lidar"))
    period = float(np.median(np.diff(seen)))
    start = max(t_cut - 10, getattr(site, "calm_since", 0.0))  # never into the previous test's outage
    k0, k1 = round((start - base) / period), round((horizon - 1 - base) / period)
    lidar = {k for k in range(k0, k1 + 1) if k >= round(seen[0] / period)}

    def ks(rows):
        return {round(r["t"] / period) for r in rows}
    at_compute = ks(_lines(site.seen["compute"], "lidar"))
    delivered = ks(_lines(site.seen["gateway"]))  # live, to the gateway host's observer
    at_gateway = {round(t / period) for t in _accepted_by_gateway(site)}  # the gateway's own: live and fetched
    accepted = ks(r for r in _lines(site.seen["compute"]) if start <= r["wall"] <= horizon)
    lost_frames = sorted(k * period for k in lidar - at_compute)
    # how long the outage held back the results of frames captured during it (delivered late, or lost: above)
    # (the LiDAR frames at the compute host, the results at the gateway host: whichever path was cut)
    held_s = max([r["wall"] - (base + r["t"]) for r in [*_lines(site.seen["compute"], "lidar"),
                                                          *_lines(site.seen["gateway"])]
                  if t_cut <= base + r["t"] <= t_back] or [0.0])
    site.calm_since = horizon
    return {"t_cut": t_cut, "t_back": t_back, "base": base, "resume_s": first["wall"] - t_back,
            "lost_frames": lost_frames, "lidar_frames": len(lidar), "accepted": len(accepted),
            "unsolved": len(lidar & at_compute) - len(lidar & at_compute & at_gateway), "held_s": held_s,
            "accepted_lost": sorted(k * period for k in accepted - at_gateway),
            "not_delivered_live": len(accepted - delivered), "pids_before": pids, "pids_after": _pids(site),
            "status": site.status()}


def _accepted_by_gateway(site: Site) -> list[float]:
    """LiDAR times of every result the gateway service holds: its results recording (``--results-dir``), where
    it appends what arrives live and what it fetched from the producer's outbox (services.bus.outbox)."""
    d = site.tmp / "results"
    if not (d / "manifest.json").exists():
        return []
    rec = Recording(d)
    return [f.t for f in rec.iter_frames("results.smpl")] if "results.smpl" in rec.streams else []


def _lidar_time_base(site: Site) -> float:
    """Wall time of LiDAR time 0: the LiDAR ingestor's declared ``lidar_time_base`` (docs/bus.md)."""
    st = site.status()
    for x in st["services"]:
        tb = (x.get("extra") or {}).get("lidar_time_base")
        if x["name"] == "lidar-ingest" and tb:
            return tb["epoch_wall"] - tb["t0"]
    raise AssertionError("no lidar_time_base in /status")


def _check_outage(site: Site, r: dict, what: str, *, held: bool = True) -> None:
    print(f"{what}: results resumed {r['resume_s']:.2f} s after the link returned; LiDAR frames lost on the way "
          f"{len(r['lost_frames'])} of {r['lidar_frames']} (and {r['unsolved']} that reached the compute host without "
          f"a result: shed under load); accepted results {r['accepted']}, lost at the gateway {len(r['accepted_lost'])} "
          f"({r['not_delivered_live']} not delivered live, fetched from the outbox)")
    assert r["resume_s"] <= RESUME_S, r["resume_s"]
    assert r["accepted_lost"] == [], f"accepted results lost at the gateway: {r['accepted_lost'][:10]}"
    recovery = r["status"]["gateway"]["results_recovery"]
    print(f"  gateway outbox recovery so far: {recovery}")
    assert recovery["lost"] == 0, recovery  # none the producer published (seen by an observer or not) given up
    # every frame lost was captured during the outage (or in the 5 s it may take to resume)
    outside = [t for t in r["lost_frames"] if not (r["t_cut"] - 0.5 <= r["base"] + t <= r["t_back"] + RESUME_S)]
    assert not outside, f"frames lost outside the outage: {outside[:10]}"
    # the outage held: every frame of it was lost or its result came late (a link cut shorter than Zenoh's lease
    # keeps the session; TCP and the routers' queues deliver what they held once the link returns)
    assert not held or r["lost_frames"] or r["held_s"] >= OUTAGE_S - 1.5, r["held_s"]
    # frames that reached the compute host without a result are the ones its services counted as dropped
    st = r["status"]
    counted = sum(sum((x["counters"].get("dropped") or {}).values()) + int(x["extra"].get("incomplete") or 0)
                  for x in st["services"] if x["name"] in ("fuser", "solver", "merger"))
    print(f"  held back {r['held_s']:.1f} s at most; drops counted by the compute services so far: {counted}")
    services = {k: v for k, v in r["pids_before"].items() if not k.startswith("router-")}
    assert {k: v for k, v in r["pids_after"].items() if k in services} == services  # the same processes
    assert set(_restarts(r["status"]).values()) == {0}, _restarts(r["status"])  # no service restarted


def test_a_cut_cable_for_5_s_loses_only_the_outage(site):
    h = site.hosts["lidar"]
    r = _outage(site, h.unplug, h.plug)
    _check_outage(site, r, "LiDAR host cable cut 5 s")
    assert r["pids_after"] == r["pids_before"]  # every process, the routers too


def test_a_router_restart_loses_only_the_outage(site):
    p = site.procs["router-lidar"]

    def kill():
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=15)

    r = _outage(site, kill, lambda: site.start_router("lidar"))
    _check_outage(site, r, "LiDAR host router restarted (5 s down)")
    assert r["pids_after"]["router-lidar"] != r["pids_before"]["router-lidar"]  # a new router, the same clients


def test_a_cut_gateway_cable_for_5_s(site):
    """The results' own path: the gateway host cut off from the compute host for 5 s."""
    h = site.hosts["gateway"]
    r = _outage(site, h.unplug, h.plug)
    _check_outage(site, r, "gateway host cable cut 5 s")
    assert r["pids_after"] == r["pids_before"]


def test_a_compute_router_restart(site):
    """The busiest router: every stage is its client, every other router links to it."""
    p = site.procs["router-compute"]

    def kill():
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=15)

    r = _outage(site, kill, lambda: site.start_router("compute"))
    _check_outage(site, r, "compute host router restarted (5 s down)")


def test_a_gateway_router_restart_fetches_what_the_gateway_missed(site):
    """The results' last router: while it is down no result the compute host accepts has a route to the gateway
    (Zenoh drops them, the compute host's observer still sees them): the gateway fetches them from the
    producer's outbox once it is back, and gives none up."""
    p = site.procs["router-gateway"]
    recovered = site.status()["gateway"]["results_recovery"]["recovered"]

    def kill():
        os.killpg(p.pid, signal.SIGTERM)
        p.wait(timeout=15)

    r = _outage(site, kill, lambda: site.start_router("gateway"))
    # nothing reached the gateway host during the outage: its results are fetched, not held back
    _check_outage(site, r, "gateway host router restarted (5 s down)", held=False)
    # the outage cut the results' path: the gateway itself missed some, and fetched them
    assert r["status"]["gateway"]["results_recovery"]["recovered"] > recovered, r["status"]["gateway"]
