"""The gateway's guard, one ASGI middleware in front of every route (HTTP and WebSocket).

- **Bearer token** (``GatewayConfig.token``; required whenever the gateway binds anything but loopback,
  by default the capture secret's ``gateway`` token: ``freecap secrets token gateway``): every request
  needs ``Authorization: Bearer <token>``, or ``?token=<token>`` (browsers: a WebSocket cannot send
  headers; a page opened so also gets an HttpOnly ``SameSite=Strict`` cookie for its own fetches).
  Wrong or missing: 401, compared in constant time.
- **Trusted hosts** (DNS rebinding): the ``Host`` header must be an IP literal, ``localhost``, this
  machine's host name or one of ``GatewayConfig.trusted_hosts`` (``*`` allows any); else 400.
- **Origin on WebSockets**: a browser's ``Origin`` must be this gateway itself (same host and port as
  ``Host``) or one of ``GatewayConfig.allowed_origins``; else the handshake is refused (403). Clients
  that send no ``Origin`` (not a browser) pass.
- **Security headers** on every HTTP response: ``X-Content-Type-Options: nosniff``, ``X-Frame-Options:
  DENY``, ``Referrer-Policy: no-referrer``, ``Cross-Origin-Opener-Policy``/``-Resource-Policy: same-origin``,
  a ``Content-Security-Policy`` of ``'self'`` only (the viewer needs nothing else; ``/docs``, served
  only on loopback, runs Swagger UI's inline start-up script from files the gateway serves itself, no
  CDN), and ``Cache-Control: no-store``.
"""

from __future__ import annotations

import hmac
import ipaddress
import json
import socket
from urllib.parse import parse_qs, urlsplit

TOKEN_COOKIE = "freecap_token"
_CSP = ("default-src 'self'; img-src 'self' data: blob:; style-src 'self' 'unsafe-inline'; script-src 'self'; "
        "connect-src 'self' ws: wss:; frame-ancestors 'none'; base-uri 'none'; form-action 'self'")
_CSP_DOCS = ("default-src 'self'; img-src 'self' data:; script-src 'self' 'unsafe-inline'; "
             "style-src 'self' 'unsafe-inline'; frame-ancestors 'none'")
_HEADERS = [(b"x-content-type-options", b"nosniff"), (b"x-frame-options", b"DENY"),
            (b"referrer-policy", b"no-referrer"), (b"cross-origin-opener-policy", b"same-origin"),
            (b"cross-origin-resource-policy", b"same-origin"), (b"cache-control", b"no-store")]




def _host_only(host_header: str) -> str:
    h = host_header.strip().lower()
    if h.startswith("["):
        return h[1:h.find("]")] if "]" in h else h
    return h.rsplit(":", 1)[0] if h.count(":") == 1 else h


class Guard:
    """The ASGI middleware (see the module docstring)."""

    def __init__(self, app, *, token: str | None, trusted_hosts=(), allowed_origins=()):
        self.app, self.token = app, token
        names = {"localhost", socket.gethostname().lower(), socket.getfqdn().lower()}
        self.trusted = {h.lower() for h in trusted_hosts} | names
        self.origins = {o.rstrip("/").lower() for o in allowed_origins}

    def _host_ok(self, host: str) -> bool:
        if "*" in self.trusted:
            return True
        h = _host_only(host)
        try:
            ipaddress.ip_address(h)
            return True  # an IP literal cannot be rebound by DNS
        except ValueError:
            return h in self.trusted

    def _token_of(self, scope, headers: dict) -> tuple[str | None, bool]:
        auth = headers.get("authorization", "")
        if auth[:7].lower() == "bearer ":
            return auth[7:].strip(), False
        q = parse_qs(scope.get("query_string", b"").decode("latin-1")).get("token")
        if q:
            return q[0], True
        for part in headers.get("cookie", "").split(";"):
            k, _, v = part.strip().partition("=")
            if k == TOKEN_COOKIE:
                return v, False
        return None, False

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        headers = {k.decode("latin-1").lower(): v.decode("latin-1") for k, v in scope.get("headers", [])}
        host = headers.get("host", "")
        if not self._host_ok(host):
            return await self._refuse(scope, receive, send, 400, "untrusted Host header")
        if scope["type"] == "websocket":
            origin = headers.get("origin")
            if origin is not None and not self._origin_ok(origin, host):
                return await self._refuse(scope, receive, send, 403, "foreign Origin")
        via_query = False
        if self.token:
            given, via_query = self._token_of(scope, headers)
            if given is None or not hmac.compare_digest(given.encode(), self.token.encode()):
                return await self._refuse(scope, receive, send, 401, "missing or wrong bearer token")
        if scope["type"] == "websocket":
            return await self.app(scope, receive, send)
        docs = scope.get("path", "").startswith("/docs")
        cookie = via_query and self.token

        async def send_with_headers(msg):
            if msg["type"] == "http.response.start":
                hs = [h for h in msg.get("headers", []) if h[0].lower() != b"cache-control"] + _HEADERS
                hs.append((b"content-security-policy", (_CSP_DOCS if docs else _CSP).encode()))
                if cookie:
                    hs.append((b"set-cookie", f"{TOKEN_COOKIE}={self.token}; HttpOnly; SameSite=Strict; Path=/".encode()))
                msg = {**msg, "headers": hs}
            await send(msg)

        return await self.app(scope, receive, send_with_headers)

    def _origin_ok(self, origin: str, host: str) -> bool:
        o = origin.rstrip("/").lower()
        if o in self.origins or "*" in self.origins:
            return True
        u = urlsplit(o)
        return bool(u.netloc) and u.netloc == host.strip().lower()

    async def _refuse(self, scope, receive, send, code: int, why: str) -> None:
        if scope["type"] == "websocket":
            await receive()  # websocket.connect
            await send({"type": "websocket.close", "code": 4000 + code if code != 403 else 4403, "reason": why})
            return
        body = json.dumps({"detail": why}).encode()
        hs = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode()), *_HEADERS]
        if code == 401:
            hs.append((b"www-authenticate", b"Bearer"))
        await send({"type": "http.response.start", "status": code, "headers": hs})
        await send({"type": "http.response.body", "body": body})
