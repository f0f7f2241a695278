"""The FastAPI gateway: REST and WebSocket access to the live system (``freecap run gateway``).

``create_app(config)`` builds the app; the Zenoh session is opened in the lifespan hook (never at
import: zenoh is not fork-safe) and the :class:`GatewayState` is injected into the routers with
``Depends`` (``app.state.gateway``). The routers, one per domain, are listed once, in :func:`routers`:
health/status, cameras, persons/poses, mesh (``GET /persons/{id}/mesh``, ``GET /mesh/faces`` with an
SMPL model: ``--smpl-model PATH`` or ``$FREECAP_SMPL_MODEL``, loaded once by ``create_app``), ws,
viewer (``GET /viewer``), metrics (``GET /metrics``) and export (``GET /export/{id}.bvh``). OpenAPI
docs at ``/docs`` when bound to loopback. Every route is behind :class:`services.gateway.security.Guard`
(bearer token off loopback, trusted hosts, WebSocket Origin, security headers).
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
from collections.abc import Iterable

from ..bus.session import add_bus_arguments, bus_config_from_args
from .state import GatewayConfig, GatewayState

log = logging.getLogger("freecap.gateway")

#: Environment variable holding the default ``--smpl-model`` path (the solver reads the same one).
SMPL_MODEL_ENV = "FREECAP_SMPL_MODEL"
#: Exit code of ``main`` when the SMPL model cannot be loaded.
EXIT_BAD_MODEL = 2


def routers() -> tuple:
    """Every router of the gateway (``APIRouter``), in mounting order."""
    from . import cameras, export, health, mesh, metrics, persons, viewer, ws

    return (health.router, cameras.router, persons.router, mesh.router, ws.router, viewer.router, metrics.router,
            export.router)


def _remove_orphaned_results(config: GatewayConfig) -> None:
    """`freecap up` died (kill -9) and this gateway stops with it: its temporary results go too."""
    from ..lifeline import orphaned

    if config.results_dir and os.environ.get("FREECAP_GATEWAY_RESULTS_TEMPORARY") and orphaned():
        import shutil

        shutil.rmtree(config.results_dir, ignore_errors=True)


def create_app(config: GatewayConfig | None = None, *, extra_routers: Iterable = (), session=None):
    """The gateway app (``FastAPI``) with :func:`routers`. ``extra_routers``: more ``APIRouter`` to mount
    (tests). ``session``: use an already-open Zenoh session (tests) instead of opening one in the lifespan hook.

    Raises :class:`freecap_core.errors.ModelError` when ``config.smpl_model_path`` is set and the file
    is missing or not a valid SMPL model (checked here, before the server starts)."""
    from fastapi import FastAPI

    config = config or GatewayConfig()
    smpl_model = None
    if config.smpl_model_path:
        from freecap_core.smpl_model import load_smpl_model

        smpl_model = load_smpl_model(config.smpl_model_path)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        state = GatewayState(config, smpl_model=smpl_model)
        state.start(session=session)
        app.state.gateway = state
        log.info("gateway on site %r: http://%s:%d/docs", config.bus.site, config.host, config.port)
        try:
            yield
        finally:
            app.state.gateway = None
            state.close()
            _remove_orphaned_results(config)

    from ..bus.session import is_loopback_host
    from .security import Guard

    if config.token is None and not is_loopback_host(config.host):
        raise ValueError(f"gateway on {config.host}: not loopback, a bearer token is required (GatewayConfig.token)")
    docs = is_loopback_host(config.host) if config.docs is None else config.docs
    app = FastAPI(title="FreeCap gateway", version="1.0",
                  description="Live multi-person motion capture: status, cameras, people and their SMPL poses. "
                              "Units: metres, radians, pixels, seconds (LiDAR clock).", lifespan=lifespan,
                  docs_url=None, redoc_url=None, openapi_url="/openapi.json" if docs else None)
    app.state.gateway = None
    if docs:
        _mount_offline_docs(app)
    for r in (*routers(), *extra_routers):
        app.include_router(r)
    app.add_middleware(Guard, token=config.token, trusted_hosts=config.trusted_hosts,
                       allowed_origins=config.allowed_origins)
    return app


#: Where the gateway serves Swagger UI's own files (shipped by the ``swagger-ui-bundle`` package: no CDN).
DOCS_STATIC = "/docs/static"


def _mount_offline_docs(app) -> None:
    """``/docs``: Swagger UI from the files the ``swagger-ui-bundle`` package ships, so the page works on a
    venue network with no internet (FastAPI's default page loads it from a CDN)."""
    from fastapi.openapi.docs import get_swagger_ui_html
    from fastapi.staticfiles import StaticFiles
    from swagger_ui_bundle import swagger_ui_path

    app.mount(DOCS_STATIC, StaticFiles(directory=str(swagger_ui_path)), name="docs-static")

    @app.get("/docs", include_in_schema=False)
    def swagger_ui():
        return get_swagger_ui_html(openapi_url="/openapi.json", title=f"{app.title} - API",
                                   swagger_js_url=f"{DOCS_STATIC}/swagger-ui-bundle.js",
                                   swagger_css_url=f"{DOCS_STATIC}/swagger-ui.css", swagger_favicon_url="data:,")


def gateway_token(args, bus) -> str | None:
    """The bearer token of ``freecap run gateway``: ``--token`` / ``$FREECAP_GATEWAY_TOKEN``; bound off
    loopback without one, the capture secret's ``gateway`` token (``freecap secrets token gateway``)."""
    from ..bus.session import is_loopback_host

    token = getattr(args, "token", None) or os.environ.get("FREECAP_GATEWAY_TOKEN") or None
    if token is None and not is_loopback_host(args.host):
        from ..bus.secrets import ensure_secret

        sec = ensure_secret(bus.site, bus.secret)
        token = sec.tokens.get("gateway")
        if not token:
            raise SystemExit(f"gateway on {args.host}: no gateway token in {sec.path} "
                             "(`freecap secrets export DIR --role gateway`, or --token)")
        log.warning("gateway on %s (not loopback): every route needs 'Authorization: Bearer <token>' or "
                    "?token=<token>; the token: freecap secrets token gateway --site %s", args.host, bus.site)
    return token


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="HTTP listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    p.add_argument("--token", default=None, help="bearer token every route requires (default $FREECAP_GATEWAY_TOKEN; "
                   "off loopback: the capture secret's, `freecap secrets token gateway`)")
    p.add_argument("--trusted-host", action="append", default=[], metavar="NAME",
                   help="a Host name the gateway answers to besides IP literals, localhost and its host name (repeatable)")
    p.add_argument("--allow-origin", action="append", default=[], metavar="URL",
                   help="a web origin allowed to open WebSockets besides the gateway itself (repeatable)")
    p.add_argument("--results-dir", default=os.environ.get("FREECAP_GATEWAY_RESULTS") or None, metavar="DIR",
                   help="append every accepted result to this recording directory and restore them after a "
                        "restart (default $FREECAP_GATEWAY_RESULTS; none: memory only)")
    p.add_argument("--smpl-model", default=os.environ.get(SMPL_MODEL_ENV) or None, metavar="PATH",
                   help=f"your licensed SMPL model file (.npz/.pkl): serves GET /persons/{{id}}/mesh "
                        f"(default ${SMPL_MODEL_ENV})")


def main(args) -> int:
    import uvicorn

    from freecap_core.errors import ModelError

    bus = bus_config_from_args(args)
    cfg = GatewayConfig(bus=bus, host=args.host, port=args.port,
                        smpl_model_path=getattr(args, "smpl_model", None) or None,
                        results_dir=getattr(args, "results_dir", None) or None, token=gateway_token(args, bus),
                        trusted_hosts=tuple(getattr(args, "trusted_host", ()) or ()),
                        allowed_origins=tuple(getattr(args, "allow_origin", ()) or ()))
    try:
        app = create_app(cfg)
    except ModelError as exc:
        log.error("gateway: cannot start with --smpl-model %r: %s", cfg.smpl_model_path, exc)
        return EXIT_BAD_MODEL
    uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning", limit_concurrency=256,
                timeout_keep_alive=10, h11_max_incomplete_event_size=64 * 1024)
    return 0


__all__ = ["create_app", "routers", "add_arguments", "main", "GatewayConfig", "GatewayState"]
