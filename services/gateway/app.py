"""The FastAPI gateway: REST and WebSocket access to the live system (``freecap run gateway``).

``create_app(config)`` builds the app; the Zenoh session is opened in the lifespan hook (never at
import: zenoh is not fork-safe) and the :class:`GatewayState` is injected into the routers with
``Depends`` (``app.state.gateway``). The routers, one per domain, are listed once, in :func:`routers`:
health/status, cameras, persons/poses, mesh (``GET /persons/{id}/mesh``, ``GET /mesh/faces`` with an
SMPL model: ``--smpl-model PATH`` or ``$FREECAP_SMPL_MODEL``, loaded once by ``create_app``), ws,
viewer (``GET /viewer``), metrics (``GET /metrics``) and export (``GET /export/{id}.bvh``). OpenAPI
docs at ``/docs``.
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

    app = FastAPI(title="FreeCap gateway", version="1.0",
                  description="Live multi-person motion capture: status, cameras, people and their SMPL poses. "
                              "Units: metres, radians, pixels, seconds (LiDAR clock).", lifespan=lifespan)
    app.state.gateway = None
    for r in (*routers(), *extra_routers):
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


__all__ = ["create_app", "routers", "add_arguments", "main", "GatewayConfig", "GatewayState"]
