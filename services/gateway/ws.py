"""``WebSocket /ws/poses``: every new result, latest-wins per client (a slow client skips frames)."""

from __future__ import annotations

import asyncio
import contextlib

from fastapi import APIRouter, WebSocket, WebSocketDisconnect

from .state import PoseFeed

router = APIRouter(tags=["ws"])


@router.websocket("/ws/poses")
async def ws_poses(websocket: WebSocket) -> None:
    """Sends ``{"t", "seq", "shape_model", "persons": [...]}`` (as ``GET /poses/latest``) per result."""
    state = websocket.app.state.gateway
    if len(state.feeds) >= state.config.ws_max_clients:
        await websocket.close(code=1013, reason="too many clients")
        return
    await websocket.accept()
    feed = PoseFeed(asyncio.get_running_loop())
    with state.lock:
        state.feeds.add(feed)
    try:
        recv = asyncio.ensure_future(websocket.receive_text())
        while True:
            nxt = asyncio.ensure_future(feed.next())
            done, _ = await asyncio.wait({nxt, recv}, return_when=asyncio.FIRST_COMPLETED)
            if recv in done:  # client closed (or sent something): a text message is ignored
                nxt.cancel()
                exc = recv.exception()
                if exc is not None:
                    break
                recv = asyncio.ensure_future(websocket.receive_text())
                continue
            await websocket.send_json(nxt.result())
    except (WebSocketDisconnect, RuntimeError):
        pass
    finally:
        with state.lock:
            state.feeds.discard(feed)
        with contextlib.suppress(Exception):
            recv.cancel()
