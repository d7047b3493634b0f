"""What the HTTP server allows a network peer: body size, time to send a request head, idle
keep-alive, whose forwarded headers count. :func:`app.server.uvicorn_config` applies them.

* **Bodies** (:class:`BodyLimit`, ASGI middleware in front of every route): a declared
  ``Content-Length`` over :data:`MAX_BODY_BYTES` is answered 413 before any route runs and before
  any of the body is read; a body without one (chunked) is counted as it streams and refused
  with 413 once over. The routes that read a body do so only after their own checks (the admin
  API authenticates first: :mod:`app.admin.routes_api`), and uvicorn buffers at most a small
  window of an unread body.
* **Request heads** (:class:`HeadTimeoutProtocol`): uvicorn times out only an idle kept-alive
  connection (``timeout_keep_alive``, armed after a response); a connection that opens and then
  sends a partial request line, or trickles its headers, would be held forever. This subclass of
  uvicorn's h11 protocol gives every request head a deadline — from the connection's opening, or
  from the first byte of a later request — and answers 408 and closes when it passes.
* **Forwarded headers**: uvicorn trusts ``X-Forwarded-For`` / ``-Proto`` from 127.0.0.1 by
  default, so anyone reaching the port from loopback (or through a proxy that does not set the
  header) could pick their address — and dodge the login throttle, or lock the experimenter out.
  They count only from the addresses given with ``--forwarded-allow-ips``
  (:func:`parse_forwarded_allow_ips`); by default from none.
"""

from __future__ import annotations

import ipaddress
from typing import Any

import h11
from starlette.exceptions import HTTPException
from starlette.responses import JSONResponse, PlainTextResponse
from starlette.types import ASGIApp, Message, Receive, Scope, Send
from uvicorn.protocols.http.h11_impl import H11Protocol

MAX_BODY_BYTES = 256 * 1024  # a pasted study config fits; nothing else comes close
HEAD_TIMEOUT_S = 10.0  # to send a request line and headers
KEEP_ALIVE_S = 5  # an idle kept-alive connection is closed after this (uvicorn's option)
MAX_HEAD_BYTES = 16 * 1024  # request line + headers (h11's incomplete-event limit)


def body_too_large() -> str:
    """The 413 message (the one wording for the middleware and the form reader)."""
    return f"request body larger than {MAX_BODY_BYTES // 1024} KiB"


class BodyLimit:
    """Refuse request bodies over ``max_bytes`` (413, and the connection is closed)."""

    def __init__(self, app: ASGIApp, max_bytes: int = MAX_BODY_BYTES) -> None:
        self.app = app
        self.max_bytes = int(max_bytes)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        declared = next((v for k, v in scope["headers"] if k == b"content-length"), None)
        if declared is not None:
            text = declared.decode("latin-1").strip()
            if not text.isdigit():
                await _refuse(scope, receive, send, 400, "bad Content-Length header")
                return
            if int(text) > self.max_bytes:
                await _refuse(scope, receive, send, 413, body_too_large())
                return
        seen = 0

        async def counted() -> Message:
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.max_bytes:
                    # raised where the route reads its body: the app's handlers answer 413
                    raise HTTPException(413, body_too_large(), headers={"connection": "close"})
            return message

        await self.app(scope, counted, send)


async def _refuse(scope: Scope, receive: Receive, send: Send, status: int, message: str) -> None:
    path: str = scope.get("path", "")
    headers = {"connection": "close"}  # the unread body is not worth waiting for
    response: Any
    if path.startswith("/api") or "/api/" in path:
        response = JSONResponse({"detail": message}, status_code=status, headers=headers)
    else:
        response = PlainTextResponse(message, status_code=status, headers=headers)
    await response(scope, receive, send)


def head_timeout_protocol(timeout_s: float = HEAD_TIMEOUT_S) -> type[H11Protocol]:
    """uvicorn's h11 protocol with a ``timeout_s`` deadline for each request head (pass it as
    ``uvicorn.Config(http=...)``)."""
    if not timeout_s > 0:
        raise ValueError(f"the request head timeout must be positive, got {timeout_s}")
    return type("HeadTimeoutProtocol", (HeadTimeoutProtocol,), {"head_timeout_s": timeout_s})


class HeadTimeoutProtocol(H11Protocol):
    """h11 with a deadline for each request head: armed when the connection opens and when the
    first bytes of a later request arrive, cancelled once the head is complete (h11 has left
    ``IDLE`` for the client: a body, an upgrade, the request being answered). A connection that
    sent part of a head is answered 408; one that sent nothing is just closed."""

    head_timeout_s: float = HEAD_TIMEOUT_S
    _head_timer: Any = None

    def connection_made(self, transport: Any) -> None:  # type: ignore[override]
        super().connection_made(transport)
        self._arm_head_timer()

    def data_received(self, data: bytes) -> None:
        super().data_received(data)
        if self.conn.their_state is h11.IDLE:  # no complete head yet (or a new one starting)
            if self._head_timer is None:
                self._arm_head_timer()
        else:
            self._cancel_head_timer()

    def connection_lost(self, exc: Exception | None) -> None:
        self._cancel_head_timer()
        super().connection_lost(exc)

    def _arm_head_timer(self) -> None:
        self._head_timer = self.loop.call_later(self.head_timeout_s, self._head_timed_out)

    def _cancel_head_timer(self) -> None:
        if self._head_timer is not None:
            self._head_timer.cancel()
            self._head_timer = None

    def _head_timed_out(self) -> None:
        self._head_timer = None
        if self.transport.is_closing() or self.conn.their_state is not h11.IDLE:
            return
        started = bool(self.conn.trailing_data[0])
        if started and self.conn.our_state is h11.IDLE:  # part of a head came: say why
            body = b"the request head did not arrive in time\n"
            self.transport.write(
                b"HTTP/1.1 408 Request Timeout\r\ncontent-type: text/plain; charset=utf-8\r\n"
                b"connection: close\r\ncontent-length: " + str(len(body)).encode() + b"\r\n\r\n"
            )
            self.transport.write(body)
        self.transport.close()


def parse_forwarded_allow_ips(value: str | None) -> list[str]:
    """The proxies whose ``X-Forwarded-For`` / ``X-Forwarded-Proto`` are trusted, from a
    comma-separated list of addresses and networks (``10.0.0.5,192.168.1.0/24``; ``*`` trusts
    every peer: only where nothing but the proxy can reach the port). ``None`` or empty: none.
    ``ValueError`` names an entry that is neither."""
    if value is None or not value.strip():
        return []
    entries = [e.strip() for e in value.split(",") if e.strip()]
    if entries == ["*"]:
        return ["*"]
    for entry in entries:
        try:
            ipaddress.ip_network(entry, strict=False)
        except ValueError:
            raise ValueError(
                f"--forwarded-allow-ips: {entry!r} is not an IP address or network "
                "(expected e.g. 127.0.0.1,10.0.0.0/8, or * alone)"
            ) from None
    return entries
