"""``freecap up``: the whole live system, supervised, from one command.

Starts lidar-ingest, camera-ingest, ``--matchers`` matcher shards, fuser, solver and the gateway
as separate processes on one loopback Zenoh mesh (or a router with ``--connect``), prints where
the gateway is and a progress line per second; Ctrl-C stops everything.

Real sensors: ``--camera SPEC`` (repeatable: ``video:PATH``, ``images:DIR``, ``webcam:N``, ``rtsp://...``,
``phone``; ``ID=SPEC`` names one) adds a ``camera-live`` process running the 2D pose pipeline
(the shipped MoveNet by default; ``--pose-model``, ``--det-model``, ``--det-family``, ``--pose-threads``,
``--pose-long-side``; phones: ``--phone-port``,
``--ssl-certfile``, ``--ssl-keyfile``), besides the synthetic scene's cameras or instead of them
(``--no-synthetic-cameras``). ``--lidar SPEC`` (``pcd:DIR``, ``velodyne:PORT[:MODEL]``, ``udp:PORT``, ...)
replaces the synthetic LiDAR stand-in by the real LiDAR ingestor (segmentation + tracking + the
committed pose model unless ``--lidar-model PATH``). A source or model that fails is an error in the
log and in ``/status`` (the service's ``extra``); the rest of the system carries on.
"""

from __future__ import annotations

import argparse
import atexit
import os
import shutil
import tempfile

from ..bus.session import add_bus_arguments, bus_config_from_args
from ..stages.camera_ingest import add_camera_arguments
from ..supervisor import Supervisor, SupervisorConfig, hub_plan, system_specs


def register(sub) -> None:
    p = sub.add_parser("up", help="start the whole live system (supervised processes) and the gateway",
                       description=__doc__.strip().splitlines()[0])
    add_bus_arguments(p)
    g = p.add_argument_group("exposing the bus (--listen)")
    g.add_argument("--secure", action="store_true",
                   help="secure the bus even on loopback (TLS, user/password per role, access control)")
    g.add_argument("--insecure", action="store_true",
                   help="do NOT secure a bus listening off loopback (anyone on the network can read and publish)")
    p.add_argument("--scene", default="mixed5", help="synthetic scene preset (default mixed5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=20.0, help="scene length before it loops, s (default 20: builds in seconds)")
    p.add_argument("--once", action="store_true", help="play the scene once instead of looping")
    p.add_argument("--epoch", type=float, default=None, metavar="WALL_S",
                   help="wall time (s) of LiDAR time 0 of synthetic/replayed sources (default: now + 4 s); hosts "
                        "sharing one scene share it")
    p.add_argument("--replay", default=None, metavar="DIR", help="replay a recording instead of a scene")
    p.add_argument("--port", type=int, default=8000, help="gateway HTTP port (default 8000)")
    p.add_argument("--matchers", type=int, default=1, help="matcher processes sharing the cameras (default 1)")
    p.add_argument("--fusers", type=int, default=1, help="fuser shards sharing the persons (default 1)")
    p.add_argument("--solvers", type=int, default=1, help="solver shards sharing the persons (default 1)")
    p.add_argument("--only", action="append", default=None, metavar="SERVICE[,SERVICE...]",
                   help="start only these services of the system on this host (repeatable; e.g. "
                        "matcher,fuser,solver on a compute host joining its router with --connect; the merger "
                        "comes with sharded solvers). Names: " + ", ".join(UP_SERVICES))
    p.add_argument("--matching-config", default=None, metavar="FILE",
                   help="matcher tuning for every matcher, TOML or JSON (see docs/matching.md)")
    add_camera_arguments(p, with_id=False)
    p.add_argument("--no-synthetic-cameras", action="store_true",
                   help="only the real --camera sources (no scene/recording cameras)")
    g = p.add_argument_group("real LiDAR (instead of the synthetic stand-in)")
    g.add_argument("--lidar", default=None, metavar="SPEC", help="pcd:DIR, ply:DIR, bin:DIR, velodyne:PORT[:MODEL], udp:PORT")
    g.add_argument("--lidar-model", default=None, metavar="MODEL.onnx", help="point-cloud pose model (default: committed)")
    g.add_argument("--lidar-rate", type=float, default=None, help="sweep rate of a folder without timestamps, Hz")
    o = p.add_argument_group("outputs to other tools")
    o.add_argument("--vmc", default=None, metavar="HOST:PORT",
                   help="send VMC (OSC/UDP) to a receiver; person slot k goes to PORT + k (docs/vmc.md)")
    o.add_argument("--vmc-rate", type=float, default=None, metavar="HZ", help="the VMC receiver's rate (default 60)")
    o.add_argument("--floor-z", type=float, default=None, metavar="M",
                   help="world z of the floor for VMC (default -1.8: the LiDAR 1.8 m above it)")
    o.add_argument("--rerun", nargs="+", default=None, metavar="SINK",
                   help="log to Rerun: spawn | connect [URL] | save FILE.rrd (docs/rerun.md)")
    p.set_defaults(func=main)


#: The services ``freecap up`` can start (``--only``), children named ``<service>`` or ``<service>-<i>``.
UP_SERVICES = ("lidar-ingest", "camera-ingest", "camera-live", "matcher", "fuser", "solver", "merger", "gateway",
               "vmc-out", "rerun-out")


def only_services(values: list[str] | None) -> set[str] | None:
    """The ``--only`` selection (None: everything); ValueError naming an unknown service."""
    if not values:
        return None
    names = {n.strip() for v in values for n in v.split(",") if n.strip()}
    bad = sorted(names - set(UP_SERVICES))
    if bad:
        raise ValueError(f"--only: unknown service {', '.join(bad)} (known: {', '.join(UP_SERVICES)})")
    if "solver" in names:
        names.add("merger")  # sharded solvers' partial results need it (absent when unsharded)
    return names


def _service_of(child: str) -> str:
    base, _, idx = child.rpartition("-")
    return base if idx.isdigit() and base in UP_SERVICES else child


def camera_argv(args: argparse.Namespace) -> tuple[str, ...]:
    """The model / phone options of ``up`` passed on to the camera-live child."""
    out: list[str] = []
    for opt in ("det_model", "det_family", "pose_model", "pose_threads", "pose_long_side", "fx", "phone_port", "phone_host",
                "ssl_certfile", "ssl_keyfile", "max_phones"):
        v = getattr(args, opt, None)
        if v is not None:
            out += [f"--{opt.replace('_', '-')}", str(v)]
    if getattr(args, "phone_http", False):
        out.append("--phone-http")
    return tuple(out)


def lidar_argv(args: argparse.Namespace) -> tuple[str, ...]:
    out: list[str] = []
    if getattr(args, "lidar_model", None):
        out += ["--lidar-model", args.lidar_model]
    if getattr(args, "lidar_rate", None):
        out += ["--lidar-rate", repr(float(args.lidar_rate))]
    return tuple(out)


def vmc_argv(args: argparse.Namespace) -> tuple[str, ...]:
    out: list[str] = []
    if getattr(args, "vmc_rate", None):
        out += ["--rate-hz", repr(float(args.vmc_rate))]
    if getattr(args, "floor_z", None) is not None:
        out += ["--floor-z", repr(float(args.floor_z))]
    return tuple(out)


#: Prefix of the temporary results directory of one `freecap up` (then its pid and a random suffix).
RESULTS_PREFIX = "freecap-up-results-"


def remove_stale_results_dirs() -> list[str]:
    """Remove the temporary results directories whose `freecap up` is no longer running; their paths."""
    import glob

    out = []
    for d in glob.glob(os.path.join(tempfile.gettempdir(), RESULTS_PREFIX + "*")):
        pid = os.path.basename(d)[len(RESULTS_PREFIX):].split("-", 1)[0]
        if not pid.isdigit():
            continue
        try:
            os.kill(int(pid), 0)
            continue  # its owner runs
        except ProcessLookupError:
            pass
        except PermissionError:
            continue
        shutil.rmtree(d, ignore_errors=True)
        out.append(d)
    return out


def _wait_port_free(host: str, port: int, timeout_s: float = 10.0) -> bool:
    """A previous system stopping (its children die with their supervisor) frees its ports in seconds."""
    import time

    end = time.monotonic() + timeout_s
    while _port_in_use(host, port):
        if time.monotonic() > end:
            return False
        time.sleep(0.2)
    return True


def _port_in_use(host: str, port: int) -> bool:
    """True when a server could not listen on ``host:port`` now (bound as Zenoh and uvicorn bind:
    SO_REUSEADDR, so connections of a previous system in TIME_WAIT do not count)."""
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sk:
        sk.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        try:
            sk.bind((host, port))
        except OSError:
            return True
    return False


def main(args: argparse.Namespace) -> int:
    import sys

    if args.secure and args.insecure:
        print("freecap up: --secure and --insecure contradict each other", file=sys.stderr)
        return 2
    try:
        only = only_services(args.only)
    except ValueError as exc:
        print(f"freecap up: {exc}", file=sys.stderr)
        return 2
    if only is not None and not args.connect:
        print("freecap up: --only starts part of a system: join the rest with --connect (the host's router)",
              file=sys.stderr)
        return 2
    with_gateway = only is None or "gateway" in only
    sup_bus, bus = hub_plan(bus_config_from_args(args), secure=True if args.secure else False if args.insecure else None)
    if with_gateway and _port_in_use("127.0.0.1", args.port) and not _wait_port_free("127.0.0.1", args.port):
        print(f"freecap up: port {args.port} is in use (another gateway?); pick another with --port", file=sys.stderr)
        return 2
    hub_host, _, hub_port = bus.hub.split("/", 1)[1].rpartition(":")
    hub_taken = (not sup_bus.connect and hub_port.isdigit()
                 and not _wait_port_free(hub_host or "127.0.0.1", int(hub_port), 10.0 if sup_bus.mode == "router" else 0.0))
    if hub_taken and sup_bus.mode == "router":
        print(f"freecap up: {bus.hub} is in use (another FreeCap bus?); pick another with --hub", file=sys.stderr)
        return 2
    if hub_taken:
        print(f"freecap up: warning: {bus.hub} is taken (another FreeCap bus?): joining it; use "
              "--hub tcp/127.0.0.1:PORT (and --site) for a separate system", file=sys.stderr)
    if args.no_synthetic_cameras and not args.camera_specs:
        print("freecap up: --no-synthetic-cameras without any --camera: the system would have no camera",
              file=sys.stderr)
        return 2
    if not os.environ.get("FREECAP_GATEWAY_RESULTS"):
        # the gateway appends accepted results here and a restarted gateway restores them. Removed at exit;
        # after a kill -9 of this process by the gateway (orphaned, it removes it as it stops), and what
        # two kill -9 left behind by the next `up` (the name holds the owner's pid)
        remove_stale_results_dirs()
        results_dir = tempfile.mkdtemp(prefix=f"{RESULTS_PREFIX}{os.getpid()}-")
        os.environ["FREECAP_GATEWAY_RESULTS"] = results_dir
        os.environ["FREECAP_GATEWAY_RESULTS_TEMPORARY"] = "1"
        atexit.register(shutil.rmtree, results_dir, True)
    matcher_args: tuple[str, ...] = ()
    if args.matching_config:
        from freecap_core.matching import ConfigError, load_matching_config

        try:
            load_matching_config(args.matching_config)  # fail here, not in every matcher child
        except ConfigError as exc:
            print(f"freecap up: {exc}", file=sys.stderr)
            return 2
        matcher_args = ("--matching-config", os.path.abspath(args.matching_config))
    # no --epoch given (one host): the replaying sources start together once up, at a start gate the
    # supervisor opens (services/sources/replay.py); hosts sharing a capture share an explicit --epoch
    gate_file = None
    if args.epoch is None:
        gate_dir = tempfile.mkdtemp(prefix="freecap-start-")
        atexit.register(shutil.rmtree, gate_dir, True)
        gate_file = os.path.join(gate_dir, "epoch")
    specs, _ = system_specs(bus, scene=args.scene, seed=args.seed, seconds=args.seconds, replay=args.replay,
                            epoch=args.epoch, epoch_file=gate_file,
                            loop=not args.once, port=args.port, matchers=args.matchers,
                            fusers=args.fusers, solvers=args.solvers,
                            cameras=tuple(args.camera_specs or ()), camera_args=camera_argv(args),
                            synthetic_cameras=not args.no_synthetic_cameras, lidar=args.lidar,
                            lidar_args=lidar_argv(args), matcher_args=matcher_args,
                            vmc=args.vmc, vmc_args=vmc_argv(args),
                            rerun=" ".join(args.rerun) if args.rerun else None)
    if only is not None:
        specs = [s for s in specs if _service_of(s.name) in only]
        if not specs:
            print(f"freecap up: --only {','.join(sorted(only))} selects no service of this system", file=sys.stderr)
            return 2
    where = ("router " + ",".join(sup_bus.connect) if sup_bus.connect else
             f"router (this process) {bus.hub}" if sup_bus.mode == "router" else "hub " + bus.hub)
    print(f"FreeCap up on site {bus.site!r} ({where})", flush=True)
    if sup_bus.mode == "router":
        print("  bus:     listening on " + ", ".join(sup_bus.listen or (sup_bus.hub,))
              + (f"; secured (TLS off loopback, a user/password per role, access control): credentials in "
                 f"{sup_bus.secret} (other hosts: `freecap secrets export`)" if sup_bus.secret else
                 "; NOT secured: anyone who reaches it can read and publish"), flush=True)
    if with_gateway:
        print(f"  gateway: http://127.0.0.1:{args.port}/docs   (GET /status, /poses/latest; WS /ws/poses)", flush=True)
    synth = f"recording {args.replay}" if args.replay else f"synthetic scene {args.scene!r}"
    print("  source:  " + (f"LiDAR {args.lidar}" if args.lidar else f"LiDAR of the {synth}") + "; cameras: "
          + ", ".join(([] if args.no_synthetic_cameras else [f"those of the {synth}"]) + list(args.camera_specs or [])),
          flush=True)
    if args.vmc:
        print(f"  vmc:     OSC/UDP to {args.vmc} (+1 port per person; docs/vmc.md)", flush=True)
    if args.rerun:
        print(f"  rerun:   {' '.join(args.rerun)}", flush=True)
    print("  running: " + ", ".join(s.name for s in specs) + "   (Ctrl-C stops everything)", flush=True)
    return Supervisor(specs, sup_bus, SupervisorConfig()).run()
