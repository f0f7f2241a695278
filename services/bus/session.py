"""Joining the Zenoh bus: session configuration, the shared command-line options, liveliness tokens.

- **Sessions.** Multicast scouting is always off. Without ``--connect`` a process is a *peer* on
  loopback: it tries to listen on the *hub* endpoint (``tcp/127.0.0.1:7447`` by default); if another
  process holds it already, it listens on a free loopback port and connects to the hub instead. Zenoh's
  gossip then meshes all peers directly, so the first process to start is the hub and losing it does not
  split the others (they keep retrying the hub and re-attach to whichever process takes it next).
  ``--connect tcp/HOST:PORT`` (or ``tls/HOST:PORT``) joins a Zenoh router as a *client*
  (``deploy/zenoh-router.json5``); ``--mode router --listen ...`` *is* one (``freecap up --listen`` makes its
  supervisor the router and every child its client); ``--zenoh-config FILE`` loads any Zenoh config verbatim.
- **Secured bus.** ``--user ROLE`` authenticates with that role's password from the capture's secret
  (:mod:`services.bus.secrets`, ``--secret DIR``) and trusts only the capture's CA on ``tls/`` links; a
  router with a secret (``BusConfig.secret``) takes TLS on its ``tls/`` listeners, refuses connections
  without a valid user/password and enforces the roles of :mod:`services.bus.acl`.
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
import threading
import time
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from . import keys

#: Default hub endpoint of the loopback peer mesh.
DEFAULT_HUB = "tcp/127.0.0.1:7447"
#: How long a put with blocking congestion control may wait for a full link before Zenoh closes it (µs): longer
#: than the lease (10 s), so a link cut shorter than the lease keeps what it queued (Zenoh's default: 5 s).
BLOCK_WAIT_BEFORE_CLOSE_US = 15_000_000
#: Zenoh's reconnection back-off for every ``connect`` endpoint (ms): 250 ms, doubling, at most 1 s.
CONNECT_RETRY = {"period_init_ms": 250, "period_max_ms": 1000, "period_increase_factor": 2}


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
    user: the role to authenticate as (its password from the secret). secret: the secret directory
    (:func:`services.bus.secrets.secret_dir` of ``site`` when None); a router with a secret is secured.
    """

    site: str = "default"
    mode: str = "auto"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    hub: str = DEFAULT_HUB
    zenoh_config: str | None = None
    open_timeout_s: float = 30.0
    user: str | None = None
    secret: str | None = None

    def __post_init__(self):
        keys._check("site", self.site)
        if self.mode not in ("auto", "peer", "client", "router"):
            raise ValueError(f"bus mode {self.mode!r}: use auto, peer, client or router")
        for ep in (*self.connect, *self.listen, self.hub):
            if "/" not in ep:
                raise ValueError(f"zenoh endpoint {ep!r}: write it as tcp/HOST:PORT")

    @property
    def secured(self) -> bool:
        """True when this process authenticates (``user``) or is a router enforcing a secret."""
        return bool(self.user) or (self.mode == "router" and self.secret is not None)

    def zenoh_json(self, *, listen: Iterable[str], connect: Iterable[str], mode: str) -> dict:
        """The Zenoh config map (JSON5-compatible) for one concrete attempt."""
        from .schema import MAX_FRAME_BYTES

        conf = {
            "mode": mode,
            "listen": {"endpoints": list(listen)},
            # a lost router (restart, link cut) is retried every second at most, not Zenoh's 4 s
            "connect": {"endpoints": list(connect), "retry": dict(CONNECT_RETRY)},
            "scouting": {"multicast": {"enabled": False}},
            # a frame the schema refuses anyway is never reassembled (Zenoh's default is 1 GiB)
            "transport": {"link": {"rx": {"max_message_size": MAX_FRAME_BYTES + (1 << 20)},
                                   # a link blocked by a put that must not be dropped (accepted results, big
                                   # frames) is closed by the lease (10 s of silence), not after Zenoh's 5 s
                                   "tx": {"queue": {"congestion_control": {"block": {
                                       "wait_before_close": BLOCK_WAIT_BEFORE_CLOSE_US}}}}}},
        }
        if not self.secured:
            return conf
        from .acl import router_security
        from .secrets import load_secret

        sec = load_secret(self.site, self.secret)
        if mode == "router" and self.secret is not None:
            sec_conf = router_security(self.site, str(sec.path), sorted(sec.passwords))
            conf["transport"]["auth"] = sec_conf["transport"]["auth"]
            conf["transport"]["link"]["tls"] = sec_conf["transport"]["link"]["tls"]
            conf["access_control"] = sec_conf["access_control"]
            if connect:  # linking to the site's other routers: authenticate to them as "router"
                conf["transport"]["auth"]["usrpwd"].update(user="router", password=sec.password("router"))
        else:
            conf["transport"]["auth"] = {"usrpwd": {"user": self.user, "password": sec.password(self.user)}}
            # the CA is the capture's own and signs nothing but its router: trusting it is the check
            conf["transport"]["link"]["tls"] = {"root_ca_certificate": sec.ca, "verify_name_on_connect": False}
        return conf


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
    g.add_argument("--user", default=os.environ.get("FREECAP_BUS_USER"), metavar="ROLE",
                   help="authenticate as this role of the capture's secret (a secured bus; or $FREECAP_BUS_USER)")
    g.add_argument("--secret", default=os.environ.get("FREECAP_SECRET"), metavar="DIR",
                   help="the capture's secret directory (default: the user's config dir; `freecap secrets`)")


def bus_config_from_args(args) -> BusConfig:
    return BusConfig(site=args.site, mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen),
                     hub=args.hub, zenoh_config=args.zenoh_config, user=getattr(args, "user", None),
                     secret=getattr(args, "secret", None))


def bus_argv(cfg: BusConfig) -> list[str]:
    """The command-line options that reproduce ``cfg`` in a child process."""
    out = ["--site", cfg.site, "--hub", cfg.hub, "--mode", cfg.mode]
    for ep in cfg.connect:
        out += ["--connect", ep]
    for ep in cfg.listen:
        out += ["--listen", ep]
    if cfg.zenoh_config:
        out += ["--zenoh-config", cfg.zenoh_config]
    if cfg.user:
        out += ["--user", cfg.user]
    if cfg.secret:
        out += ["--secret", cfg.secret]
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
    if mode == "router":  # a router owns its endpoints ("in use" is an error, never a join); connect: other routers
        return zenoh.open(zenoh.Config.from_json5(json.dumps(
            cfg.zenoh_json(listen=[cfg.hub, *cfg.listen], connect=cfg.connect, mode=mode))))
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


def is_loopback_host(host: str) -> bool:
    """True for an address reachable only from this machine (``127.x``, ``::1``, ``[::1]``, ``localhost``)."""
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        return False


def is_loopback_endpoint(endpoint: str) -> bool:
    """True for ``tcp/127.x.x.x:PORT``, ``tcp/localhost:PORT``, ``tcp/[::1]:PORT`` (never reachable off-host)."""
    return is_loopback_host(endpoint.split("/", 1)[1].rsplit(":", 1)[0])


#: the first port :func:`free_port` tries below the kernel's ephemeral range
LISTEN_PORT_FLOOR = 10000
_next_port = [0]


def _ephemeral_range() -> tuple[int, int]:
    """The kernel's range for outgoing connections' local ports (Linux; the common default elsewhere)."""
    try:
        with open("/proc/sys/net/ipv4/ip_local_port_range") as f:
            lo, hi = (int(v) for v in f.read().split())
            return lo, hi
    except (OSError, ValueError):
        return 32768, 60999


def free_port() -> int:
    """A free TCP port on loopback to listen on (tests and benchmarks pick hubs and gateways with it).

    Picked *below* the kernel's ephemeral range: a port from that range (what binding port 0 gives) can be
    taken, between this call and the listener's bind, by any process's outgoing connection (a freshly started
    system's Zenoh clients make dozens), which once left ``freecap up`` unable to bind its gateway. Ports
    are tried from a per-process start (spread by pid, so parallel runs rarely meet) and checked by binding.
    """
    lo, _ = _ephemeral_range()
    top = max(LISTEN_PORT_FLOOR + 1000, lo)
    span = top - LISTEN_PORT_FLOOR
    if _next_port[0] == 0:
        _next_port[0] = (os.getpid() * 7919) % span
    for _ in range(span):
        port = LISTEN_PORT_FLOOR + _next_port[0] % span
        _next_port[0] += 1
        with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:  # every port below the range taken
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def free_udp_base(n: int) -> int:
    """A port P with P .. P+n-1 free for UDP on loopback (checked, then released): VMC's port per person."""
    for _ in range(50):
        base = free_port()
        if base + n > 65535:
            continue
        socks = []
        try:
            for k in range(n):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", base + k))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise RuntimeError(f"no run of {n} free UDP ports on loopback")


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


class LidarStreamEnd:
    """The live LiDAR sensor tokens of a site (``alive/lidar/<id>/<instance>``, subscribed with
    :meth:`on_alive`, called on Zenoh's thread) and a latch set when the last one goes: the LiDAR stream ended
    (a replay finished), so a stage shedding for it can return to level 0 once what is queued is done."""

    def __init__(self):
        self._lock = threading.Lock()
        self._live: set[tuple[str, str]] = set()
        self._ended = False

    def on_alive(self, key: str, alive: bool) -> None:
        p = parse_alive(key)
        if p is not None:
            with self._lock:
                (self._live.add if alive else self._live.discard)((p[1], p[2]))
                self._ended = not self._live

    def take_ended(self, ready=lambda: True) -> bool:
        """True once after the last LiDAR token went, when ``ready()`` (e.g. its queued frames are all
        taken); the latch is then cleared."""
        with self._lock:
            if self._ended and ready():
                self._ended = False
                return True
            return False
