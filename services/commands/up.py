"""``freecap up``: the whole live system, supervised, from one command.

Starts lidar-ingest, camera-ingest, ``--matchers`` matcher shards, fuser, solver and the gateway
as separate processes on one loopback Zenoh mesh (or a router with ``--connect``), prints where
the gateway is and a progress line per second; Ctrl-C stops everything.
"""

from __future__ import annotations

import argparse
import time

from ..bus import BusConfig, add_bus_arguments, bus_argv, bus_config_from_args
from ..supervisor import ChildSpec, Supervisor, SupervisorConfig


def source_argv(*, scene: str, seed: int, seconds: float, replay: str | None, epoch: float, loop: bool,
                overrides: dict | None = None) -> list[str]:
    out = ["--epoch", repr(epoch)]
    out += ["--replay", replay] if replay else ["--scene", scene, "--seed", str(seed), "--seconds", repr(seconds)]
    if loop:
        out.append("--loop")
    for k, v in (overrides or {}).items():
        if v is not None:
            out += [f"--{k.replace('_', '-')}", str(v)]
    return out


def system_specs(bus: BusConfig, *, scene: str = "mixed5", seed: int = 0, seconds: float = 60.0,
                 replay: str | None = None, epoch: float | None = None, loop: bool = True, port: int = 8000,
                 matchers: int = 1, gateway: bool = True, overrides: dict | None = None,
                 fuser_args: tuple[str, ...] = ()) -> tuple[list[ChildSpec], float]:
    """The children of a full system and the shared LiDAR-time epoch (wall s of LiDAR time 0)."""
    epoch = time.time() + 4.0 if epoch is None else epoch  # leave the children time to import and subscribe
    b = bus_argv(bus)
    src = source_argv(scene=scene, seed=seed, seconds=seconds, replay=replay, epoch=epoch, loop=loop,
                      overrides=overrides)
    specs = [ChildSpec("lidar-ingest", ("lidar-ingest", *b, *src)),
             ChildSpec("camera-ingest", ("camera-ingest", *b, *src))]
    for i in range(matchers):
        name = "matcher" if matchers == 1 else f"matcher-{i}"
        specs.append(ChildSpec(name, ("matcher", *b, "--shard", f"{i}/{matchers}")))
    specs += [ChildSpec("fuser", ("fuser", *b, *fuser_args)), ChildSpec("solver", ("solver", *b))]
    if gateway:
        specs.append(ChildSpec("gateway", ("gateway", *b, "--port", str(port))))
    return specs, epoch


def register(sub) -> None:
    p = sub.add_parser("up", help="start the whole live system (supervised processes) and the gateway",
                       description=__doc__.strip().splitlines()[0])
    add_bus_arguments(p)
    p.add_argument("--scene", default="mixed5", help="synthetic scene preset (default mixed5)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--seconds", type=float, default=20.0, help="scene length before it loops, s (default 20: builds in seconds)")
    p.add_argument("--once", action="store_true", help="play the scene once instead of looping")
    p.add_argument("--replay", default=None, metavar="DIR", help="replay a recording instead of a scene")
    p.add_argument("--port", type=int, default=8000, help="gateway HTTP port (default 8000)")
    p.add_argument("--matchers", type=int, default=1, help="matcher processes sharing the cameras (default 1)")
    p.set_defaults(func=main)


def _port_in_use(host: str, port: int) -> bool:
    import socket

    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sk:
        try:
            sk.bind((host, port))
        except OSError:
            return True
    return False


def main(args: argparse.Namespace) -> int:
    import sys

    bus = bus_config_from_args(args)
    if _port_in_use("127.0.0.1", args.port):
        print(f"freecap up: port {args.port} is in use (another gateway?); pick another with --port", file=sys.stderr)
        return 2
    hub_host, _, hub_port = bus.hub.split("/", 1)[1].rpartition(":")
    if not bus.connect and hub_port.isdigit() and _port_in_use(hub_host or "127.0.0.1", int(hub_port)):
        print(f"freecap up: warning: {bus.hub} is taken (another FreeCap bus?): joining it; use "
              "--hub tcp/127.0.0.1:PORT (and --site) for a separate system", file=sys.stderr)
    specs, _ = system_specs(bus, scene=args.scene, seed=args.seed, seconds=args.seconds, replay=args.replay,
                            loop=not args.once, port=args.port, matchers=args.matchers)
    print(f"FreeCap up on site {bus.site!r} ({'router ' + ','.join(bus.connect) if bus.connect else 'hub ' + bus.hub})",
          flush=True)
    print(f"  gateway: http://127.0.0.1:{args.port}/docs   (GET /status, /poses/latest; WS /ws/poses)", flush=True)
    print("  source:  " + (f"recording {args.replay}" if args.replay else f"synthetic scene {args.scene!r}"), flush=True)
    print("  running: " + ", ".join(s.name for s in specs) + "   (Ctrl-C stops everything)", flush=True)
    return Supervisor(specs, bus, SupervisorConfig()).run()
