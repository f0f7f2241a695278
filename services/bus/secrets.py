"""The per-capture secret of a secured bus: a private CA, the router's TLS certificate, one password per role,
the gateway and phone tokens; kept in the user's config directory with owner-only permissions.

Layout of :func:`secret_dir` (``$FREECAP_CONFIG_DIR/sites/<site>/``, where ``$FREECAP_CONFIG_DIR`` defaults
to ``$XDG_CONFIG_HOME/freecap`` or ``~/.config/freecap``); every file mode 0600, the directory 0700:

| file | what |
|---|---|
| ``ca.pem`` / ``ca.key`` | the capture's own certificate authority (clients trust only it) |
| ``router.pem`` / ``router.key`` | the router's TLS certificate, signed by the CA |
| ``users.txt`` | ``role:password`` per line: Zenoh's ``transport.auth.usrpwd.dictionary_file`` |
| ``tokens.json`` | ``{"gateway": ..., "phone": ...}``: the HTTP bearer token and the phone join token |

:func:`ensure_secret` creates what is missing and never changes what exists, so the tokens and passwords
last the whole capture (restarts included). :func:`export_secret` copies the part one host needs (the CA
and some roles' passwords) for a machine that runs only those roles. The roles and what each may put
and subscribe are in :mod:`services.bus.acl`.
"""

from __future__ import annotations

import contextlib
import datetime
import ipaddress
import json
import os
import secrets
from dataclasses import dataclass
from pathlib import Path

from . import keys

#: Every role a credential can be made for (the ACL of :mod:`services.bus.acl` knows each).
ROLES = ("lidar", "camera", "matcher", "fuser", "solver", "gateway", "observer", "router")
_FILES = ("ca.pem", "ca.key", "router.pem", "router.key", "users.txt", "tokens.json")


def config_root() -> Path:
    """``$FREECAP_CONFIG_DIR``, else ``$XDG_CONFIG_HOME/freecap``, else ``~/.config/freecap``."""
    if os.environ.get("FREECAP_CONFIG_DIR"):
        return Path(os.environ["FREECAP_CONFIG_DIR"])
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "freecap"


def secret_dir(site: str) -> Path:
    """Where the secret of capture ``site`` lives (see the module docstring)."""
    return config_root() / "sites" / keys._check("site", site)


def write_private(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` created with mode 0600 (never readable by others, even for an instant)."""
    tmp = path.with_name(path.name + ".tmp")
    with contextlib.suppress(FileNotFoundError):
        tmp.unlink()
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)
    os.replace(tmp, path)


def router_common_name(site: str) -> str:
    """The common name of the site's router certificate: a TLS peer presenting it is one of the site's routers
    (the router-to-router ACL subject, :mod:`services.bus.acl`)."""
    return f"freecap-router-{keys._check('site', site)}"


def _host_names() -> tuple[list[str], list[ipaddress._BaseAddress]]:
    from .certificates import host_addresses, host_names

    return host_names(), [ipaddress.ip_address(a) for a in host_addresses()]


def _make_certificates(site: str, extra_names: tuple[str, ...] = ()) -> dict[str, bytes]:
    """A fresh CA and a router certificate it signs (EC P-256, 10 years): PEM bytes by file name
    (the one certificate builder: :mod:`services.bus.certificates`)."""
    from .certificates import ca_certificate, new_key, pem_cert, pem_key, server_certificate

    now = datetime.datetime.now(datetime.UTC)
    ca_key, key = new_key(), new_key()
    ca = ca_certificate(f"FreeCap CA {site}", ca_key, days=3650, not_before=now)
    names, ips = _host_names()
    cert = server_certificate(router_common_name(site), key, names=sorted({*names, *extra_names}),
                              addresses=[str(ip) for ip in ips], days=3650, issuer=(ca, ca_key), not_before=now)
    return {"ca.pem": pem_cert(ca), "ca.key": pem_key(ca_key), "router.pem": pem_cert(cert), "router.key": pem_key(key)}


@dataclass(frozen=True)
class Secret:
    """The loaded secret of one capture (paths and the values a process needs)."""

    site: str
    path: Path
    passwords: dict[str, str]
    tokens: dict[str, str]

    @property
    def ca(self) -> str:
        return str(self.path / "ca.pem")

    @property
    def router_cert(self) -> str:
        return str(self.path / "router.pem")

    @property
    def router_key(self) -> str:
        return str(self.path / "router.key")

    @property
    def users_file(self) -> str:
        return str(self.path / "users.txt")

    def password(self, role: str) -> str:
        try:
            return self.passwords[role]
        except KeyError:
            raise PermissionError(f"the secret in {self.path} holds no credential for role {role!r} "
                                  f"(it has: {', '.join(sorted(self.passwords)) or 'none'})") from None


def _parse_users(text: str) -> dict[str, str]:
    out = {}
    for line in text.splitlines():
        user, sep, pwd = line.strip().partition(":")
        if sep and user and pwd:
            out[user] = pwd
    return out


def load_secret(site: str, path: str | Path | None = None) -> Secret:
    """The secret of ``site`` (from ``path`` or :func:`secret_dir`); FileNotFoundError if there is none."""
    d = Path(path) if path else secret_dir(site)
    users = d / "users.txt"
    if not users.exists():
        raise FileNotFoundError(f"no FreeCap secret in {d}: create one with `freecap secrets init --site {site}`")
    tokens_file = d / "tokens.json"
    tokens = json.loads(tokens_file.read_text()) if tokens_file.exists() else {}
    return Secret(site, d, _parse_users(users.read_text()), {str(k): str(v) for k, v in tokens.items()})


def ensure_secret(site: str, path: str | Path | None = None, *, cameras: tuple[str, ...] = (),
                  extra_names: tuple[str, ...] = ()) -> Secret:
    """Create whatever part of the secret of ``site`` is missing (keeping what exists) and load it.

    cameras: ids that get their own ``camera-<id>`` credential (may publish only ``camera/<id>/...``);
    extra_names: more DNS names for the router certificate (made once, with the CA).
    """
    d = Path(path) if path else secret_dir(site)
    if (d / "ca.pem").exists() and not (d / "ca.key").exists():
        return load_secret(site, d)  # an exported part (another host's): never re-made here
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    if not all((d / f).exists() for f in ("ca.pem", "ca.key", "router.pem", "router.key")):
        for name, data in _make_certificates(site, extra_names).items():
            write_private(d / name, data)
    users_file = d / "users.txt"
    users = _parse_users(users_file.read_text()) if users_file.exists() else {}
    wanted = [*ROLES, *(f"camera-{keys._check('camera', c)}" for c in cameras)]
    if any(r not in users for r in wanted):
        for r in wanted:
            users.setdefault(r, secrets.token_urlsafe(24))
        write_private(users_file, "".join(f"{u}:{p}\n" for u, p in users.items()).encode())
    tokens_file = d / "tokens.json"
    tokens = json.loads(tokens_file.read_text()) if tokens_file.exists() else {}
    if not all(tokens.get(k) for k in ("gateway", "phone")):
        tokens = {"gateway": secrets.token_urlsafe(24), "phone": secrets.token_urlsafe(12), **{
            k: v for k, v in tokens.items() if v}}
        write_private(tokens_file, json.dumps(tokens, indent=1).encode())
    for f in _FILES:
        if (d / f).exists():
            os.chmod(d / f, 0o600)
    return load_secret(site, d)


#: The HTTP token a host running a role needs (exported with it).
ROLE_TOKENS = {"gateway": "gateway", "camera": "phone"}


def export_secret(secret: Secret, out: str | Path, roles: tuple[str, ...]) -> Path:
    """Copy the CA, the passwords of ``roles`` and their tokens (the gateway's bearer token with
    ``gateway``, the phone join token with ``camera``) to ``out``; never the CA's key, and the router's
    certificate and key only with role ``router`` (a host running one of the site's routers, ``freecap router``;
    its router then accepts exactly the roles exported with it). :func:`ensure_secret` on such a directory only
    loads it."""
    d = Path(out)
    d.mkdir(parents=True, exist_ok=True, mode=0o700)
    os.chmod(d, 0o700)
    write_private(d / "ca.pem", Path(secret.ca).read_bytes())
    if "router" in roles:
        write_private(d / "router.pem", Path(secret.router_cert).read_bytes())
        write_private(d / "router.key", Path(secret.router_key).read_bytes())
    write_private(d / "users.txt", "".join(f"{r}:{secret.password(r)}\n" for r in roles).encode())
    tokens = {ROLE_TOKENS[r]: secret.tokens[ROLE_TOKENS[r]] for r in roles if r in ROLE_TOKENS}
    write_private(d / "tokens.json", json.dumps(tokens, indent=1).encode())
    return d
