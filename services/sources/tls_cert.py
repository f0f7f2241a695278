"""A self-signed TLS certificate for the phone page, made once and kept in the user's config directory.

Browsers give a page the camera (``getUserMedia``) only in a secure context, so phones need HTTPS.
:func:`ensure_certificate` returns ``(certfile, keyfile)`` under ``config_dir()/tls``
(``$XDG_CONFIG_HOME/freecap/tls`` or ``~/.config/freecap/tls``): the files there when they cover every
address asked for and stay valid for at least a week more, else a new pair -- an ECDSA P-256 key
(mode 0600) and a certificate for those IP addresses plus ``localhost`` and the host name, valid 397
days (the longest phones accept for a server certificate), made with ``cryptography``.

A phone warns about a self-signed certificate once ("not private" / "not trusted"); accepting it
for this address lets the page load, and the certificate is the same on every later start (until
the host's addresses change). ``--ssl-certfile`` / ``--ssl-keyfile`` use a certificate of one's own.
"""

from __future__ import annotations

import datetime as dt
import os
import socket
from pathlib import Path

VALID_DAYS = 397
RENEW_BEFORE_DAYS = 7


def config_dir() -> Path:
    """FreeCap's per-user configuration directory."""
    base = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return Path(base) / "freecap"


def lan_addresses() -> list[str]:
    """The host's IPv4 addresses (loopback included, last), read locally: no packet is sent
    (:func:`services.bus.certificates.host_addresses`, the one list the bus's router certificate names too)."""
    from ..bus.certificates import host_addresses

    v4 = [a for a in host_addresses() if ":" not in a]
    return sorted(v4, key=lambda a: (a.startswith("127."), a))


def _covers(cert_path: Path, addresses: list[str]) -> bool:
    from cryptography import x509

    try:
        cert = x509.load_pem_x509_certificate(cert_path.read_bytes())
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    except (OSError, ValueError, x509.ExtensionNotFound):
        return False
    have = {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}
    left = cert.not_valid_after_utc - dt.datetime.now(dt.UTC)
    return set(addresses) <= have and left > dt.timedelta(days=RENEW_BEFORE_DAYS)


def make_certificate(cert_path: Path, key_path: Path, addresses: list[str], *, days: int = VALID_DAYS) -> None:
    """Write a new self-signed certificate for ``addresses`` (IPv4/IPv6 strings) and its key
    (:func:`services.bus.certificates.server_certificate`)."""
    from ..bus.certificates import new_key, pem_cert, pem_key, server_certificate
    from ..bus.secrets import write_private

    key = new_key()
    host = socket.gethostname() or "freecap"
    cert = server_certificate(f"FreeCap on {host}", key, organization="FreeCap (self-signed)",
                              names=["localhost"] + ([host] if host != "localhost" else []), addresses=addresses,
                              days=days, not_before=dt.datetime.now(dt.UTC) - dt.timedelta(minutes=5))
    key_path.parent.mkdir(parents=True, exist_ok=True)
    # the key through the one owner-only writer (a stale temporary file never keeps looser permissions)
    write_private(key_path, pem_key(key))
    tmp_cert = cert_path.with_suffix(".tmp")
    tmp_cert.write_bytes(pem_cert(cert))
    os.replace(tmp_cert, cert_path)


def ensure_certificate(addresses: list[str] | None = None, directory: Path | None = None) -> tuple[str, str]:
    """``(certfile, keyfile)`` of a self-signed certificate covering ``addresses`` (default: the
    host's, :func:`lan_addresses`), made once in ``directory`` (default ``config_dir()/tls``)."""
    addresses = lan_addresses() if addresses is None else list(addresses)
    d = Path(directory) if directory is not None else config_dir() / "tls"
    cert, key = d / "phone-cert.pem", d / "phone-key.pem"
    if not (key.is_file() and _covers(cert, addresses)):
        make_certificate(cert, key, addresses)
    return str(cert), str(key)


__all__ = ["config_dir", "ensure_certificate", "lan_addresses", "make_certificate"]
