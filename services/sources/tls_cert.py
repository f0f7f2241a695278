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
import ipaddress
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
    """The host's IPv4 addresses (loopback included), read locally: no packet is sent."""
    addrs = {"127.0.0.1"}
    try:
        import fcntl
        import struct

        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
            for _, name in socket.if_nameindex():
                try:
                    req = struct.pack("256s", name[:15].encode())
                    addrs.add(socket.inet_ntoa(fcntl.ioctl(s.fileno(), 0x8915, req)[20:24]))  # SIOCGIFADDR
                except OSError:
                    continue
    except (ImportError, OSError):
        pass
    try:
        for info in socket.getaddrinfo(socket.gethostname(), None, socket.AF_INET):
            addrs.add(info[4][0])
    except OSError:
        pass
    return sorted(addrs, key=lambda a: (a.startswith("127."), a))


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
    """Write a new self-signed certificate for ``addresses`` (IPv4/IPv6 strings) and its key."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes, serialization
    from cryptography.hazmat.primitives.asymmetric import ec
    from cryptography.x509.oid import ExtendedKeyUsageOID, NameOID

    key = ec.generate_private_key(ec.SECP256R1())
    host = socket.gethostname() or "freecap"
    name = x509.Name([x509.NameAttribute(NameOID.COMMON_NAME, f"FreeCap on {host}"[:64]),
                      x509.NameAttribute(NameOID.ORGANIZATION_NAME, "FreeCap (self-signed)")])
    now = dt.datetime.now(dt.UTC)
    sans = [x509.IPAddress(ipaddress.ip_address(a)) for a in addresses]
    sans += [x509.DNSName("localhost")] + ([x509.DNSName(host)] if host and host != "localhost" else [])
    cert = (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now - dt.timedelta(minutes=5))
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(key, hashes.SHA256()))
    key_path.parent.mkdir(parents=True, exist_ok=True)
    from ..bus.secrets import write_private

    # the key through the one owner-only writer (a stale temporary file never keeps looser permissions)
    write_private(key_path, key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                                              serialization.NoEncryption()))
    tmp_cert = cert_path.with_suffix(".tmp")
    tmp_cert.write_bytes(cert.public_bytes(serialization.Encoding.PEM))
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
