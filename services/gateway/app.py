"""The FastAPI gateway: REST and WebSocket access to the live system (``freecap run gateway``).

``create_app(config, extra_routers=[...])`` builds the app; the Zenoh session is opened in the
lifespan hook (never at import: zenoh is not fork-safe) and the :class:`GatewayState` is injected
into the routers with ``Depends`` (``app.state.gateway``). Routers, one per domain: health/status,
cameras, persons/poses, mesh (``GET /persons/{id}/mesh``, ``GET /mesh/faces`` with an SMPL model:
``--smpl-model PATH`` or ``$FREECAP_SMPL_MODEL``, loaded once by ``create_app``), ws. Optional routers
of other modules are mounted when their module exists and exposes ``router``: ``services.gateway_viewer``,
``services.gateway_metrics``, ``services.gateway_export``, ``services.phone``. OpenAPI docs at ``/docs``.
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import logging
import os
from collections.abc import Iterable

from ..bus import add_bus_arguments, bus_config_from_args
from .state import GatewayConfig, GatewayState  # light: no fastapi import

log = logging.getLogger("freecap.gateway")

#: Environment variable holding the default ``--smpl-model`` path (the solver reads the same one).
SMPL_MODEL_ENV = "FREECAP_SMPL_MODEL"
#: Exit code of ``main`` when the SMPL model cannot be loaded.
EXIT_BAD_MODEL = 2

#: Optional router modules mounted when present (each exposes ``router``).
OPTIONAL_ROUTER_MODULES = ("services.gateway_viewer", "services.gateway_metrics", "services.gateway_export",
                           "services.phone")


def optional_routers() -> list:
    """The optional routers (``APIRouter``) of the modules that exist."""
    from fastapi import APIRouter

    out = []
    for name in OPTIONAL_ROUTER_MODULES:
        try:
            mod = importlib.import_module(name)
        except ModuleNotFoundError as exc:
            if exc.name == name:
                continue
            log.warning("optional router %s not mounted: %s", name, exc)
            continue
        except Exception as exc:  # a broken optional router must not take the gateway down
            log.warning("optional router %s not mounted: %s: %s", name, type(exc).__name__, exc)
            continue
        r = getattr(mod, "router", None)
        if isinstance(r, APIRouter):
            out.append(r)
        else:
            log.warning("%s has no APIRouter named router: not mounted", name)
    return out


def create_app(config: GatewayConfig | None = None, *, extra_routers: Iterable = (),
               discover: bool = True, session=None):
    """The gateway app (``FastAPI``). ``extra_routers``: more ``APIRouter`` to mount. ``session``: use an
    already-open Zenoh session (tests) instead of opening one in the lifespan hook.

    Raises :class:`freecap_core.errors.ModelError` when ``config.smpl_model_path`` is set and the file
    is missing or not a valid SMPL model (checked here, before the server starts)."""
    from fastapi import FastAPI

    from . import cameras, health, mesh, persons, ws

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

    app = FastAPI(title="FreeCap gateway", version="1.0",
                  description="Live multi-person motion capture: status, cameras, people and their SMPL poses. "
                              "Units: metres, radians, pixels, seconds (LiDAR clock).", lifespan=lifespan)
    app.state.gateway = None
    for r in (health.router, cameras.router, persons.router, mesh.router, ws.router, *extra_routers,
              *(optional_routers() if discover else [])):
        app.include_router(r)
    return app


def add_arguments(p: argparse.ArgumentParser) -> None:
    add_bus_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="HTTP listen address (default 127.0.0.1)")
    p.add_argument("--port", type=int, default=8000, help="HTTP port (default 8000)")
    p.add_argument("--results-dir", default=os.environ.get("FREECAP_GATEWAY_RESULTS") or None, metavar="DIR",
                   help="append every accepted result to this recording directory and restore them after a "
                        "restart (default $FREECAP_GATEWAY_RESULTS; none: memory only)")
    p.add_argument("--smpl-model", default=os.environ.get(SMPL_MODEL_ENV) or None, metavar="PATH",
                   help=f"your licensed SMPL model file (.npz/.pkl): serves GET /persons/{{id}}/mesh "
                        f"(default ${SMPL_MODEL_ENV})")


def main(args) -> int:
    import uvicorn

    from freecap_core.errors import ModelError

    cfg = GatewayConfig(bus=bus_config_from_args(args), host=args.host, port=args.port,
                        smpl_model_path=getattr(args, "smpl_model", None) or None,
                        results_dir=getattr(args, "results_dir", None) or None)
    try:
        app = create_app(cfg)
    except ModelError as exc:
        log.error("gateway: cannot start with --smpl-model %r: %s", cfg.smpl_model_path, exc)
        return EXIT_BAD_MODEL
    uvicorn.run(app, host=cfg.host, port=cfg.port, log_level="warning")
    return 0


__all__ = ["create_app", "GatewayConfig", "GatewayState", "optional_routers"]
