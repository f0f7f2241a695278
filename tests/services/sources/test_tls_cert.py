"""The phone page's self-signed certificate: made once for the host's addresses, kept, renewed when they change."""

from __future__ import annotations

import os
import ssl
import stat
import types

import httpx
from cryptography import x509

from services.sources.phone import PhoneHub
from services.sources.phone_server import PhoneServer
from services.sources.tls_cert import ensure_certificate, lan_addresses


def _ips(cert_path):
    cert = x509.load_pem_x509_certificate(open(cert_path, "rb").read())
    san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    return {str(ip) for ip in san.get_values_for_type(x509.IPAddress)}, set(san.get_values_for_type(x509.DNSName))


def test_certificate_made_once_kept_and_renewed_for_new_addresses(tmp_path):
    cert, key = ensure_certificate(["127.0.0.1", "10.1.2.3"], tmp_path)
    ips, dns = _ips(cert)
    assert ips == {"127.0.0.1", "10.1.2.3"} and "localhost" in dns
    assert stat.S_IMODE(os.stat(key).st_mode) == 0o600
    before = open(cert, "rb").read()
    assert ensure_certificate(["10.1.2.3"], tmp_path) == (cert, key) and open(cert, "rb").read() == before  # kept
    ensure_certificate(["10.1.2.4"], tmp_path)  # the host moved: a new certificate
    assert _ips(cert)[0] == {"10.1.2.4"}
    assert "127.0.0.1" in lan_addresses()


def test_phone_page_is_https_by_default_with_the_kept_certificate(tmp_path, monkeypatch):
    from services.stages.camera_ingest import phone_tls_files

    monkeypatch.setenv("XDG_CONFIG_HOME", str(tmp_path))
    a = types.SimpleNamespace(ssl_certfile=None, ssl_keyfile=None, phone_http=False, phone_host="127.0.0.1")
    cert, key = phone_tls_files(a)
    assert cert.startswith(str(tmp_path / "freecap" / "tls"))
    assert phone_tls_files(types.SimpleNamespace(**{**vars(a), "phone_http": True})) == (None, None)
    own = types.SimpleNamespace(**{**vars(a), "ssl_certfile": "c.pem", "ssl_keyfile": "k.pem"})
    assert phone_tls_files(own) == ("c.pem", "k.pem")
    hub = PhoneHub(token="t")
    server = PhoneServer(hub, host="127.0.0.1", port=0, ssl_certfile=cert, ssl_keyfile=key).start()
    try:
        assert server.base_url.startswith("https://")
        r = httpx.get(hub.join_url(server.base_url), verify=ssl.create_default_context(cafile=cert))  # verified against the certificate itself
        assert r.status_code == 200
    finally:
        server.stop()
