"""The one certificate builder: a CA-signed and a self-signed server certificate, and the one host address list."""

from __future__ import annotations

from cryptography import x509

from services.bus.certificates import ca_certificate, host_addresses, host_names, new_key, server_certificate
from services.bus.secrets import _make_certificates
from services.sources.tls_cert import lan_addresses


def _sans(cert):
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}, set(san.get_values_for_type(x509.DNSName))


def test_ca_signed_and_self_signed_server_certificates():
    ca_key, key = new_key(), new_key()
    ca = ca_certificate("test CA", ca_key, days=2)
    cert = server_certificate("srv", key, names=["localhost", "box"], addresses=["10.0.0.7", "::1"], days=1,
                              issuer=(ca, ca_key))
    cert.verify_directly_issued_by(ca)  # raises if the CA did not sign it
    assert _sans(cert) == ({"10.0.0.7", "::1"}, {"localhost", "box"})
    assert not cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    assert ca.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    own = server_certificate("me", key, names=["localhost"], addresses=["127.0.0.1"], days=1)
    own.verify_directly_issued_by(own)  # self-signed


def test_one_host_address_list_for_the_phone_page_and_the_router():
    addrs = host_addresses()
    assert {"127.0.0.1", "::1"} <= set(addrs) and addrs[-1] == "::1"
    assert set(lan_addresses()) == {a for a in addrs if ":" not in a}  # the phone page: its IPv4 part
    router = x509.load_pem_x509_certificate(_make_certificates("site1")["router.pem"])
    ips, dns = _sans(router)
    assert ips == set(addrs) and set(host_names()) <= dns
