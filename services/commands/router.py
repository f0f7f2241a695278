"""``freecap router``: one of the site's Zenoh routers (eclipse-zenoh's router mode, in this process).

A host of a multi-host site runs one router; its services are Zenoh *clients* of it through its loopback
*hub* (``--hub``, default ``tcp/127.0.0.1:7447``: ``freecap run SERVICE --connect tcp/127.0.0.1:7447``), and the
routers link to each other (``--connect tls/OTHER:7447``; a router retries a router that is not up, or lost,
every second). Liveliness, subscriptions and data cross the links, so a service on one host sees the others
as if they were local (``docs/bus.md``, "Several hosts").

Secured (the default when any ``--listen`` or ``--connect`` endpoint is off loopback; ``--insecure`` turns it
off, ``--secure`` forces it): the router takes the capture's secret (``--secret DIR``: on another host the part
``freecap secrets export DIR --role router --role ROLE ...`` made for it), makes every ``tcp/`` endpoint off
loopback ``tls/`` (its certificate: the site's router certificate), refuses clients without a valid
user/password, enforces the roles of :mod:`services.bus.acl` for the roles its secret holds, and authenticates
to the routers it connects to as ``router`` (they know each other by the router certificate and that
password). ``zenohd -c FILE`` with ``freecap secrets router-config`` is the same router without Python.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
import time

from ..bus.session import BusConfig, add_bus_arguments, is_loopback_endpoint


def register(sub) -> None:
    p = sub.add_parser("router", help="run one of the site's Zenoh routers (multi-host: one per host)",
                       description=__doc__.strip().splitlines()[0])
    add_bus_arguments(p)
    g = p.add_argument_group("security")
    g.add_argument("--secure", action="store_true", help="secure even a loopback-only router")
    g.add_argument("--insecure", action="store_true",
                   help="do NOT secure a router reachable off loopback (anyone on the network can read and publish)")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long (default: until SIGINT/SIGTERM)")
    p.set_defaults(func=main)


def _tls(ep: str) -> str:
    return "tls/" + ep.split("/", 1)[1] if ep.startswith("tcp/") and not is_loopback_endpoint(ep) else ep


def router_bus(args: argparse.Namespace) -> BusConfig:
    """The router's :class:`BusConfig` from the command line (see the module docstring); ValueError if the
    options contradict each other."""
    if args.secure and args.insecure:
        raise ValueError("--secure and --insecure contradict each other")
    endpoints = [*args.listen, *args.connect]
    secure = args.secure or (not args.insecure and any(not is_loopback_endpoint(ep) for ep in endpoints))
    bus = BusConfig(site=args.site, mode="router", hub=args.hub, listen=tuple(args.listen),
                    connect=tuple(args.connect), zenoh_config=args.zenoh_config)
    if not secure:
        return bus
    from ..bus.secrets import ensure_secret

    connect = tuple(_tls(ep) for ep in args.connect)
    if any(not ep.startswith("tls/") for ep in connect):
        raise ValueError(f"router links of a secured bus are tls/ (the other router proves it is one with the "
                         f"site's certificate): {', '.join(connect)}")
    sec = ensure_secret(args.site, args.secret)
    return BusConfig(site=args.site, mode="router", hub=args.hub, listen=tuple(_tls(ep) for ep in args.listen),
                     connect=connect, zenoh_config=args.zenoh_config, secret=str(sec.path))


def main(args: argparse.Namespace) -> int:
    from ..bus.session import open_session

    try:
        bus = router_bus(args)
    except (ValueError, FileNotFoundError, PermissionError) as exc:
        print(f"freecap router: {exc}", file=sys.stderr)
        return 2
    stop = threading.Event()
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        session = open_session(bus)
    except Exception as exc:  # an endpoint in use, a bad certificate path
        print(f"freecap router: cannot start: {exc}", file=sys.stderr)
        return 2
    try:
        roles = ""
        if bus.secret:
            from ..bus.secrets import load_secret

            roles = ", ".join(sorted(load_secret(bus.site, bus.secret).passwords))
        print(f"freecap router {session.zid()} of site {bus.site!r}: listening on "
              + ", ".join([bus.hub, *bus.listen]) + (f"; linked to {', '.join(bus.connect)}" if bus.connect else "")
              + (f"; secured (TLS off loopback, user/password, access control for: {roles})" if bus.secret
                 else "; NOT secured"), flush=True)
        end = None if args.seconds is None else time.monotonic() + args.seconds
        while not stop.is_set() and (end is None or time.monotonic() < end):
            stop.wait(0.2)
    finally:
        session.close()
    return 0
