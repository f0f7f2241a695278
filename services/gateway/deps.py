"""Dependency injection of the gateway state (no global app getter: it lives on ``app.state``)."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, HTTPException, Request, WebSocket

from .state import GatewayState


def get_state(request: Request) -> GatewayState:
    st = getattr(request.app.state, "gateway", None)
    if st is None:
        raise HTTPException(status_code=503, detail="gateway is starting: the bus session is not open yet")
    return st


def get_ws_state(websocket: WebSocket) -> GatewayState:
    return websocket.app.state.gateway


#: ``state: StateDep`` in a route injects the live :class:`GatewayState`.
StateDep = Annotated[GatewayState, Depends(get_state)]
