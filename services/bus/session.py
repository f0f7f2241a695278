"""Joining the Zenoh bus: session configuration, the shared command-line options, liveliness tokens.

- **Sessions.** Multicast scouting is always off. Without ``--connect`` a process is a *peer* on
  loopback: it tries to listen on the *hub* endpoint (``tcp/127.0.0.1:7447`` by default); if another
  process holds it already, it listens on a free loopback port and connects to the hub instead. Zenoh's
  gossip then meshes all peers directly, so the first process to start is the hub and losing it does not
  split the others (they keep retrying the hub and re-attach to whichever process takes it next).
  ``--connect tcp/HOST:PORT`` joins a Zenoh router as a *client* (``deploy/zenoh-router.json5``);
  ``--zenoh-config FILE`` loads any Zenoh config verbatim.
- **Sessions are always closed** (``with``/``finally``/signal handler), or the process hangs at exit.
- **Never fork** with an open session: services are separate processes started with ``spawn`` or
  ``subprocess``.

The bounded inboxes are in :mod:`services.bus.inbox`, the thin-service base in
:mod:`services.bus.service`. See ``docs/bus.md``.
"""

from __future__ import annotations

import argparse
import json
import os
import secrets
import socket
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from . import keys

#: Default hub endpoint of the loopback peer mesh.
DEFAULT_HUB = "tcp/127.0.0.1:7447"


def import_zenoh():
    """The ``zenoh`` module, imported lazily: freecap_core and the CLI's --help never need it."""
    import zenoh

    return zenoh


# ------------------------------------------------------------------ configuration
@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    site: the capture's namespace in every key. mode: ``auto`` (loopback peer mesh through
    ``hub``, or client of ``connect``), ``peer``, ``client`` or ``router``. connect/listen:
    Zenoh endpoints (``tcp/HOST:PORT``). zenoh_config: path of a JSON5 Zenoh config used as is
    (overrides the rest). open_timeout_s: how long a client retries a router that is not up yet.
    """

    site: str = "default"
    mode: str = "auto"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    hub: str = DEFAULT_HUB
    zenoh_config: str | None = None
    open_timeout_s: float = 30.0

    def __post_init__(self):
        keys._check("site", self.site)
        if self.mode not in ("auto", "peer", "client", "router"):
            raise ValueError(f"bus mode {self.mode!r}: use auto, peer, client or router")
        for ep in (*self.connect, *self.listen, self.hub):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r}: write it as tcp/HOST:PORT")

    def zenoh_json(self, *, listen: Iterable[str], connect: Iterable[str], mode: str) -> dict:
        """The Zenoh config map (JSON5-compatible) for one concrete attempt."""
        return {
            "mode": mode,
            "listen": {"endpoints": list(listen)},
            "connect": {"endpoints": list(connect)},
            "scouting": {"multicast": {"enabled": False}},
        }


def add_bus_arguments(p: argparse.ArgumentParser) -> None:
    """The bus options every service and tool shares."""
    g = p.add_argument_group("bus (Zenoh)")
    g.add_argument("--site", default="default", help="capture namespace in every key (default: default)")
    g.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="join a Zenoh router (repeatable); without it: loopback peer mesh via --hub")
    g.add_argument("--listen", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="also listen on this endpoint (repeatable)")
    g.add_argument("--hub", default=os.environ.get("FREECAP_HUB", DEFAULT_HUB), metavar="tcp/HOST:PORT",
                   help=f"loopback mesh hub endpoint (default {DEFAULT_HUB}, or $FREECAP_HUB)")
    g.add_argument("--mode", default="auto", choices=("auto", "peer", "client", "router"),
                   help="Zenoh mode (auto: peer on loopback, client with --connect)")
    g.add_argument("--zenoh-config", default=None, metavar="FILE.json5", help="use this Zenoh config verbatim")


def bus_config_from_args(args) -> BusConfig:
    return BusConfig(site=args.site, mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                     hub=args.hub, zenoh_config=args.zenoh_config)


def bus_argv(cfg: BusConfig) -> list[str]:
    """The command-line options that reproduce ``cfg`` in a child process."""
    out = ["--site", cfg.site, "--hub", cfg.hub, "--mode", cfg.mode]
    for ep in cfg.connect:
        out += ["--connect", ep]
    for ep in cfg.listen:
        out += ["--listen", ep]
    if cfg.zenoh_config:
        out += ["--zenoh-config", cfg.zenoh_config]
    return out


def open_session(cfg: BusConfig):
    """Open a Zenoh session as ``cfg`` says (see the module docstring); the caller must close it."""
    zenoh = import_zenoh()
    if cfg.zenoh_config:
        return zenoh.open(zenoh.Config.from_json5(Path(cfg.zenoh_config).read_text()))
    if cfg.connect and cfg.mode in ("auto", "client"):
        conf = cfg.zenoh_json(listen=cfg.listen, connect=cfg.connect, mode="client")
        deadline = time.monotonic() + cfg.open_timeout_s
        while True:  # a client fails at once when its router is not up: retry with back-off
            try:
                return zenoh.open(zenoh.Config.from_json5(json.dumps(conf)))
            except zenoh.ZError as exc:
                if time.monotonic() > deadline:
                    raise ConnectionError(f"no Zenoh router at {', '.join(cfg.connect)} after "
                                          f"{cfg.open_timeout_s:.0f} s ({exc}); start one (deploy/README.md)") from None
                time.sleep(0.5)
    mode = "peer" if cfg.mode in ("auto", "peer") else cfg.mode
    if cfg.connect:
        return zenoh.open(zenoh.Config.from_json5(json.dumps(
            cfg.zenoh_json(listen=cfg.listen or ["tcp/127.0.0.1:0"], connect=cfg.connect, mode=mode))))
    try:  # become the hub ...
        return zenoh.open(zenoh.Config.from_json5(json.dumps(
            cfg.zenoh_json(listen=[cfg.hub, *cfg.listen], connect=[], mode=mode))))
    except zenoh.ZError as exc:
        if "in use" not in str(exc).lower() and "address" not in str(exc).lower():
            raise
    # ... or join it
    return zenoh.open(zenoh.Config.from_json5(json.dumps(
        cfg.zenoh_json(listen=["tcp/127.0.0.1:0", *cfg.listen], connect=[cfg.hub], mode=mode))))


def free_port() -> int:
    """A free TCP port on loopback (tests pick hubs with it so parallel runs never meet)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def new_instance_id() -> str:
    """An instance id for liveliness/status keys: ``<pid>-<6 hex>`` (a restart gets a new one)."""
    return f"{os.getpid()}-{secrets.token_hex(3)}"


def declare_alive(session, site: str, kind: str, ident: str, instance: str):
    """Declare the liveliness token ``freecap/<site>/alive/<kind>/<ident>/<instance>``; keep the handle."""
    return session.liveliness().declare_token(keys.alive(site, kind, ident, instance))


def parse_alive(key: str) -> tuple[str, str, str] | None:
    """``freecap/<site>/alive/<kind>/<id>/<instance>`` -> (kind, id, instance), None if not such a key."""
    parts = str(key).split("/")
    if len(parts) != 6 or parts[0] != keys.PREFIX or parts[2] != "alive":
        return None
    return parts[3], parts[4], parts[5]
