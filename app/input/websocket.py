"""The input websocket: a FastAPI endpoint and router that feed each frame to a session's
:class:`~app.input.channel.InputChannel` and send the page its counters back."""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import time
from collections.abc import Awaitable, Callable

from fastapi import APIRouter, WebSocket
from fastapi.responses import PlainTextResponse
from starlette.websockets import WebSocketState

from app.input.channel import InputChannel

log = logging.getLogger(__name__)


async def _deny(websocket: WebSocket, reason: str) -> None:
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(PlainTextResponse(reason, status_code=403))
    else:
        await websocket.close(code=1008, reason=reason)


def input_websocket_endpoint(
    resolve: Callable[[str], InputChannel | None], *, ack_interval_s: float = 0.25
) -> Callable[[WebSocket, str], Awaitable[None]]:
    """A FastAPI websocket endpoint ``(websocket, token)`` feeding ``resolve(token)``'s channel.

    ``None`` from ``resolve`` refuses the handshake (403). Every ``ack_interval_s`` (on an
    accepted frame) the page gets ``{"type": "stats", ...}`` back (for the device check).
    """

    async def endpoint(websocket: WebSocket, token: str) -> None:
        try:
            channel = resolve(token)
        except Exception:
            log.exception("input resolve(%r) failed", token)
            channel = None
        if channel is None:
            await _deny(websocket, "unknown or expired session")
            return
        await websocket.accept()
        conn = channel.connect()
        last_ack = 0.0
        try:
            while True:
                msg = await websocket.receive()
                if msg["type"] == "websocket.disconnect":
                    break
                data = msg.get("text")
                if data is None:
                    data = msg.get("bytes")
                dropped = channel.submit(data, conn)
                now = time.monotonic()
                if dropped is None and now - last_ack >= ack_interval_s:
                    last_ack = now
                    s = channel.stats()
                    ack = {
                        "type": "stats",
                        "seq": conn.last_seq,
                        "received": s.received,
                        "rate_hz": s.rate_hz,
                        "dropped": s.dropped,
                        "gaps": s.gaps,
                    }
                    await websocket.send_text(json.dumps(ack))
        except (asyncio.CancelledError, KeyboardInterrupt):
            raise
        except Exception as exc:  # disconnect mid-send, transport errors: end this socket only
            log.debug("input socket ended: %r", exc)
        finally:
            channel.disconnect(conn)
            if websocket.client_state == WebSocketState.CONNECTED:
                with contextlib.suppress(Exception):
                    await websocket.close()

    return endpoint


def input_router(
    resolve: Callable[[str], InputChannel | None], *, path: str = "/input/{token}"
) -> APIRouter:
    """A router with the input websocket at ``path`` (must contain ``{token}``)."""
    if "{token}" not in path:
        raise ValueError(f"path must contain '{{token}}', got {path!r}")
    router = APIRouter()
    router.add_api_websocket_route(path, input_websocket_endpoint(resolve))
    return router
