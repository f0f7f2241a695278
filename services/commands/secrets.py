"""``freecap secrets``: the per-capture secret of a secured bus (certificates, role passwords, HTTP tokens).

- ``freecap secrets init [--site S] [--camera ID ...] [--name DNS ...]``: create what is missing (``freecap up
  --listen`` off loopback does the same by itself) and print where it is.
- ``freecap secrets export DIR --role camera [--role lidar ...]``: the CA and those roles' passwords only,
  for a host that runs only those services (``--connect tls/HOST:PORT --secret DIR --user ROLE``).
- ``freecap secrets router-config FILE.json5 [--listen tls/0.0.0.0:7447]``: a ``zenohd`` config enforcing
  the secret (TLS, user/password, the roles' access control), for a router of its own (``deploy/``).
- ``freecap secrets token gateway|phone``: print the gateway's bearer token or the phone join token.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from ..bus.acl import router_security
from ..bus.secrets import ROLES, ensure_secret, export_secret, load_secret
from ..bus.session import BusConfig


def register(sub) -> None:
    p = sub.add_parser("secrets", help="create/export the credentials of a secured bus",
                       description=__doc__.strip().splitlines()[0])
    p.add_argument("--site", default="default", help="capture namespace (default: default)")
    p.add_argument("--secret", default=None, metavar="DIR", help="secret directory (default: the user's config dir)")
    ss = p.add_subparsers(dest="action", metavar="ACTION")
    i = ss.add_parser("init", help="create the secret (keeps what exists)")
    i.add_argument("--camera", action="append", default=[], metavar="ID",
                   help="also a credential camera-ID that may publish only camera/ID (repeatable)")
    i.add_argument("--name", action="append", default=[], metavar="DNS",
                   help="another DNS name of the router host for its certificate (repeatable)")
    e = ss.add_parser("export", help="copy the CA and some roles' passwords for another host")
    e.add_argument("out", metavar="DIR")
    e.add_argument("--role", action="append", required=True, metavar="ROLE",
                   help=f"a role to include (repeatable): {', '.join(ROLES)} or camera-ID")
    r = ss.add_parser("router-config", help="write a zenohd config enforcing the secret")
    r.add_argument("out", metavar="FILE.json5")
    r.add_argument("--listen", action="append", default=[], metavar="tls/HOST:PORT",
                   help="router endpoints (default tls/0.0.0.0:7447)")
    r.add_argument("--connect", action="append", default=[], metavar="tls/HOST:PORT",
                   help="other routers of the site to link to (repeatable; authenticates as role router, whose "
                        "password is then written into the file: keep it owner-only)")
    r.add_argument("--secret-at", default=None, metavar="DIR",
                   help="where the router host keeps the secret (default: this host's secret dir, read for its roles)")
    r.add_argument("--camera", action="append", default=[], metavar="ID", help="with --secret-at: camera-ID roles too")
    t = ss.add_parser("token", help="print the gateway bearer token or the phone join token")
    t.add_argument("which", choices=("gateway", "phone"))
    for sp in (i, e, r, t):  # --site/--secret before or after the action (`freecap secrets init --site S`)
        sp.add_argument("--site", default=argparse.SUPPRESS, help="capture namespace")
        sp.add_argument("--secret", default=argparse.SUPPRESS, metavar="DIR", help="secret directory")
    p.set_defaults(func=main)


def router_config_text(site: str, listen: list[str], secret_at: str | None, cameras: tuple[str, ...] = (),
                       secret: str | None = None, connect: tuple[str, ...] = ()) -> str:
    """A ``zenohd`` config (JSON5 with a comment header) enforcing the secret kept at ``secret_at`` (the
    router host's path; the roles are :data:`ROLES` and ``camera-<id>``), or at this host's secret."""
    if secret_at is None:
        sec = ensure_secret(site, secret, cameras=cameras)
        secret_at, users = str(sec.path), sorted(sec.passwords)
    else:
        users = sorted([*ROLES, *(f"camera-{c}" for c in cameras)])
    conf = BusConfig(site=site).zenoh_json(listen=listen, connect=[], mode="router")
    conf["scouting"]["gossip"] = {"enabled": True}
    conf["transport"]["link"]["tx"] = {"lease": 3000, "keep_alive": 4}  # a frozen peer is dead after 3 s
    sec_conf = router_security(site, secret_at, users)
    conf["transport"]["auth"] = sec_conf["transport"]["auth"]
    conf["transport"]["link"]["tls"] = sec_conf["transport"]["link"]["tls"]
    conf["access_control"] = sec_conf["access_control"]
    if connect:  # linked to the site's other routers (freecap router --connect): as role router
        conf["connect"]["endpoints"] = list(connect)
        conf["transport"]["auth"]["usrpwd"].update(user="router", password=load_secret(site, secret).password("router"))
    head = (f"// Zenoh router of FreeCap site {site!r}, secured: TLS, a password per role, access control.\n"
            f"// Written by: freecap secrets router-config --site {site}"
            + (f" --secret-at {secret_at}" if secret_at else "") + "\n"
            f"// The secret ({secret_at}): freecap secrets init --site {site} --secret {secret_at}\n")
    return head + json.dumps(conf, indent=2) + "\n"


def main(args: argparse.Namespace) -> int:
    if args.action == "init":
        sec = ensure_secret(args.site, args.secret, cameras=tuple(args.camera), extra_names=tuple(args.name))
        print(f"secret of site {args.site!r}: {sec.path} (owner-only)")
        print(f"  roles: {', '.join(sorted(sec.passwords))}")
        print("  other hosts: freecap secrets export DIR --role ROLE, then --connect tls/HOST:PORT --secret DIR --user ROLE")
        return 0
    if args.action == "export":
        d = export_secret(load_secret(args.site, args.secret), args.out, tuple(args.role))
        print(f"exported {', '.join(args.role)} to {d}")
        return 0
    if args.action == "router-config":
        from ..bus.secrets import write_private

        write_private(Path(args.out), router_config_text(args.site, args.listen or ["tls/0.0.0.0:7447"], args.secret_at,
                                                         tuple(args.camera), args.secret, tuple(args.connect)).encode())
        print(f"wrote {args.out}: zenohd -c {args.out}")
        return 0
    if args.action == "token":
        print(ensure_secret(args.site, args.secret).tokens[args.which])
        return 0
    print("freecap secrets: init, export, router-config or token (see --help)")
    return 2
