"""X.509 certificates FreeCap makes for itself, and the host's addresses they name: one builder for all.

Two users: the phone page's self-signed certificate (:mod:`services.sources.tls_cert`) and a secured bus's
private CA with the router certificate it signs (:mod:`services.bus.secrets`). Keys are ECDSA P-256,
signatures SHA-256 (``cryptography``); a server certificate names the host's addresses and names
(:func:`host_addresses`, :func:`host_names`) as subject alternative names, is not a CA, and is for TLS
servers only. PEM bytes in and out: writing them (owner-only keys) stays with the callers.
"""

from __future__ import annotations

import datetime as dt
import ipaddress
import socket


def host_addresses() -> list[str]:
    """Every address of this host, read locally (no packet is sent): the IPv4 address of each interface,
    those its host name resolves to (IPv4 and IPv6), and the loopbacks 127.0.0.1 and ::1. Sorted: IPv4
    before IPv6, loopbacks last."""
    addrs = {"127.0.0.1", "::1"}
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
        for info in socket.getaddrinfo(socket.gethostname(), None):
            addrs.add(info[4][0].split("%")[0])
    except OSError:
        pass
    ips = {ipaddress.ip_address(a) for a in addrs}
    return [str(ip) for ip in sorted(ips, key=lambda ip: (ip.version, ip.is_loopback, int(ip)))]


def host_names() -> list[str]:
    """``localhost`` and this host's name."""
    return sorted({"localhost", socket.gethostname() or "localhost"})


def new_key():
    """A new ECDSA P-256 private key."""
    from cryptography.hazmat.primitives.asymmetric import ec

    return ec.generate_private_key(ec.SECP256R1())


def pem_key(key) -> bytes:
    """A private key as unencrypted PKCS#8 PEM."""
    from cryptography.hazmat.primitives import serialization

    return key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8,
                             serialization.NoEncryption())


def pem_cert(cert) -> bytes:
    from cryptography.hazmat.primitives import serialization

    return cert.public_bytes(serialization.Encoding.PEM)


def _name(common_name: str, organization: str | None = None):
    from cryptography import x509
    from cryptography.x509.oid import NameOID

    attrs = [x509.NameAttribute(NameOID.COMMON_NAME, common_name[:64])]
    if organization:
        attrs.append(x509.NameAttribute(NameOID.ORGANIZATION_NAME, organization[:64]))
    return x509.Name(attrs)


def ca_certificate(common_name: str, key, *, days: int, not_before: dt.datetime | None = None):
    """A self-signed CA certificate (path length 0: it signs server certificates only) for ``key``."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = not_before or dt.datetime.now(dt.UTC)
    name = _name(common_name)
    return (x509.CertificateBuilder().subject_name(name).issuer_name(name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now)
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.BasicConstraints(ca=True, path_length=0), critical=True)
            .add_extension(x509.KeyUsage(digital_signature=True, key_cert_sign=True, crl_sign=True,
                                         content_commitment=False, key_encipherment=False, data_encipherment=False,
                                         key_agreement=False, encipher_only=False, decipher_only=False), critical=True)
            .sign(key, hashes.SHA256()))


def server_certificate(common_name: str, key, *, names, addresses, days: int, issuer=None, organization=None,
                       not_before: dt.datetime | None = None):
    """A TLS server certificate for ``key`` naming DNS ``names`` and IP ``addresses`` (strings), valid ``days``
    from ``not_before`` (default now). ``issuer``: (CA certificate, CA key) that signs it; None: self-signed."""
    from cryptography import x509
    from cryptography.hazmat.primitives import hashes

    now = not_before or dt.datetime.now(dt.UTC)
    subject = _name(common_name, organization)
    issuer_name, signer = (subject, key) if issuer is None else (issuer[0].subject, issuer[1])
    sans = [x509.DNSName(n) for n in dict.fromkeys(names)]
    sans += [x509.IPAddress(ipaddress.ip_address(a)) for a in dict.fromkeys(str(a) for a in addresses)]
    return (x509.CertificateBuilder().subject_name(subject).issuer_name(issuer_name).public_key(key.public_key())
            .serial_number(x509.random_serial_number()).not_valid_before(now)
            .not_valid_after(now + dt.timedelta(days=days))
            .add_extension(x509.SubjectAlternativeName(sans), critical=False)
            .add_extension(x509.BasicConstraints(ca=False, path_length=None), critical=True)
            .add_extension(x509.ExtendedKeyUsage([x509.oid.ExtendedKeyUsageOID.SERVER_AUTH]), critical=False)
            .sign(signer, hashes.SHA256()))


__all__ = ["ca_certificate", "host_addresses", "host_names", "new_key", "pem_cert", "pem_key", "server_certificate"]
