"""The input websocket: a FastAPI endpoint and router that feed each frame to a session's
:class:`~app.input.channel.InputChannel`, ping the page (:mod:`app.input.network`) and send it
its counters back."""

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

ACK_RTT_WINDOW_S = 10.0  # the round trips an acknowledgement summarises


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
    accepted frame) the page gets ``{"type": "stats", ...}`` back (for the device check and the
    pre-study check: the counters and the round trips of the last :data:`ACK_RTT_WINDOW_S`).
    After every frame it receives, the task sends the connection's ping when one is due
    (:meth:`InputChannel.ping`): all on this task, nothing on the trial's loop.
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
                    net = channel.network.recent(ACK_RTT_WINDOW_S)
                    ack = {
                        "type": "stats",
                        "seq": conn.last_seq,
                        "received": s.received,
                        "rate_hz": s.rate_hz,
                        "dropped": s.dropped,
                        "gaps": s.gaps,
                        "pongs": s.pongs,
                        "rtt_p50_ms": net.rtt_p50_ms,
                        "rtt_p95_ms": net.rtt_p95_ms,
                        "rtt_samples": net.rtt_samples,
                        "clock_offset_ms": net.clock_offset_ms,
                    }
                    await websocket.send_text(json.dumps(ack))
                ping = channel.ping(conn)
                if ping is not None:
                    await websocket.send_text(ping)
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
