"""Serve the viser client and relay its websocket, so one origin (our FastAPI app) fronts every
session's viser server and can check the participant's token first.

Routes made by :func:`viser_proxy_router` (``prefix`` defaults to ``/view``):

- ``GET {prefix}/{token}`` → 307 to ``{prefix}/{token}/``;
- ``GET {prefix}/{token}/`` and ``{prefix}/{token}/{file}`` → viser's client build (a single
  self-contained ``index.html`` in viser 1.1; any other file of the build folder is served too);
- websocket ``{prefix}/{token}`` (and ``{prefix}/{token}/{anything}``) → relayed to
  ``ws://127.0.0.1:{port}/``.

How the client finds its websocket: viser's client (``App.tsx``) uses the ``?websocket=`` query
parameter if present, else ``window.location.href`` with ``http`` → ``ws``, the query dropped and
one trailing ``/`` removed. So a page loaded from ``/view/<token>/`` connects to
``ws://<host>/view/<token>`` — the proxied path — with no rewriting. (After connecting, the client
records that URL in its own address bar as ``?websocket=…``; a reload keeps using it.)

Subprotocol: the client offers ``viser-v<version>``; the relay opens the upstream with the same
offer and accepts the browser with what the upstream selected. Frames are relayed as they come
(binary stays binary, text stays text); when either side closes, the other is closed with the same
code and reason where the protocol allows it.

Process isolation (measured; docs/history.md, "The live loop"): a same-origin iframe shares the
participant page's main thread, and with software WebGL (headless Chromium, SwiftShader) viser's
rendering starved the page's input loop while poses streamed at 10 Hz. The viewer served from
*another origin* (another port or host name of the same app) with ``Origin-Agent-Cluster: ?1`` —
which these responses send — gets its own renderer process and the page kept its full input
rate. So embed ``{prefix}/{token}/`` from a second origin when you can; the
token check is the same either way.

``resolve(token)`` returns the port of that token's live viewer or ``None``: HTTP requests get
403; a websocket is refused with a 403 handshake response (or closed with 1008 and the reason if
the server cannot send a denial response).

The upstream handshake carries this process's viewer secret
(:data:`~app.viewer.server.VIEWER_SECRET_HEADER`): a viewer closes any websocket without it, so the
token check here is the only way in.
"""

from __future__ import annotations

import asyncio
import contextlib
import gzip
import logging
from collections.abc import Callable
from pathlib import Path

import viser
from fastapi import APIRouter, Request, WebSocket
from fastapi.responses import PlainTextResponse, RedirectResponse, Response
from starlette.websockets import WebSocketDisconnect, WebSocketState
from websockets.asyncio.client import ClientConnection
from websockets.asyncio.client import connect as ws_connect
from websockets.exceptions import ConnectionClosed, InvalidHandshake, InvalidStatus

from app.viewer.server import VIEWER_SECRET_HEADER, viewer_secret

log = logging.getLogger(__name__)

VISER_BUILD = Path(viser.__file__).resolve().parent / "client" / "build"
VISER_SUBPROTOCOL = f"viser-v{viser.__version__}"
UPSTREAM_MAX_SIZE = 64 * 2**20  # viser sends meshes in single messages
MAX_VIEW_CONNECTIONS = 4  # per token: a second tab is fine, a socket flood is not
_MIME = {
    ".html": "text/html; charset=utf-8",
    ".js": "application/javascript",
    ".css": "text/css; charset=utf-8",
    ".jpg": "image/jpeg",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".wasm": "application/wasm",
    ".json": "application/json",
}


class _ClientBuild:
    """The files of viser's client build, read lazily, cached plain and gzipped."""

    def __init__(self, root: Path) -> None:
        if not (root / "index.html").is_file():
            raise FileNotFoundError(f"viser client build not found at {root}")
        self.root = root
        self.files = {
            p.relative_to(root).as_posix(): p for p in root.rglob("*") if p.is_file()
        }  # a whitelist: nothing outside it is ever opened
        self._plain: dict[str, bytes] = {}
        self._gz: dict[str, bytes] = {}

    def response(self, relpath: str, accept_encoding: str) -> Response:
        rel = relpath or "index.html"
        if rel not in self.files:
            return PlainTextResponse("not found", status_code=404)
        if rel not in self._plain:
            self._plain[rel] = self.files[rel].read_bytes()
        body = self._plain[rel]
        headers = {
            "Cache-Control": "no-cache",
            "X-Content-Type-Options": "nosniff",
            # ask for an origin-keyed agent cluster: lets Chromium give a viewer embedded from
            # another origin of the same site its own process (see the module docstring)
            "Origin-Agent-Cluster": "?1",
        }
        if "gzip" in accept_encoding:
            if rel not in self._gz:
                self._gz[rel] = gzip.compress(body, compresslevel=6)
            body = self._gz[rel]
            headers["Content-Encoding"] = "gzip"
        headers["Vary"] = "Accept-Encoding"
        media = _MIME.get(Path(rel).suffix.lower(), "application/octet-stream")
        return Response(body, media_type=media, headers=headers)


def viser_proxy_router(
    resolve: Callable[[str], int | None],
    *,
    prefix: str = "/view",
    upstream_host: str = "127.0.0.1",
    open_timeout_s: float = 5.0,
    max_per_token: int = MAX_VIEW_CONNECTIONS,
) -> APIRouter:
    """A router serving viser's client under ``{prefix}/{token}/`` and relaying its websocket
    to the port ``resolve(token)`` returns (``None`` → refused); at most ``max_per_token``
    relayed websockets per token at once (429 beyond: each relays the whole scene through this
    process's event loop)."""
    if prefix and (not prefix.startswith("/") or prefix.endswith("/")):
        raise ValueError(f"prefix must start with '/' and not end with one, got {prefix!r}")
    build = _ClientBuild(VISER_BUILD)
    router = APIRouter()
    open_sockets: dict[str, int] = {}  # token -> relayed websockets open now (one event loop)

    def lookup(token: str) -> int | None:
        try:
            port = resolve(token)
        except Exception:  # a broken resolver must not take the app down
            log.exception("viewer resolve(%r) failed", token)
            return None
        if port is None:
            return None
        if not isinstance(port, int) or isinstance(port, bool) or not 0 < port < 65536:
            log.error("viewer resolve(%r) returned a bad port %r", token, port)
            return None
        return port

    @router.get(prefix + "/{token}", include_in_schema=False)
    async def view_root(token: str, request: Request) -> Response:
        if lookup(token) is None:
            return PlainTextResponse("unknown or expired session", status_code=403)
        url = request.url.replace(path=request.url.path + "/")
        return RedirectResponse(str(url), status_code=307)

    @router.get(prefix + "/{token}/{path:path}", include_in_schema=False)
    async def view_file(token: str, path: str, request: Request) -> Response:
        if lookup(token) is None:
            return PlainTextResponse("unknown or expired session", status_code=403)
        return build.response(path, request.headers.get("accept-encoding", ""))

    async def counted(websocket: WebSocket, token: str) -> None:
        if open_sockets.get(token, 0) >= max_per_token:
            await _deny(websocket, 429, f"at most {max_per_token} views of one session at once")
            return
        open_sockets[token] = open_sockets.get(token, 0) + 1
        try:
            await _relay(websocket, lookup(token), upstream_host, open_timeout_s)
        finally:
            open_sockets[token] -= 1
            if not open_sockets[token]:
                del open_sockets[token]

    async def relay(websocket: WebSocket, token: str) -> None:
        await counted(websocket, token)

    router.add_api_websocket_route(prefix + "/{token}", relay)

    async def relay_sub(websocket: WebSocket, token: str, path: str) -> None:
        await counted(websocket, token)

    router.add_api_websocket_route(prefix + "/{token}/{path:path}", relay_sub)
    return router


async def _deny(websocket: WebSocket, status: int, reason: str) -> None:
    """Refuse a websocket handshake: an HTTP response if the server can, else close(1008)."""
    if "websocket.http.response" in websocket.scope.get("extensions", {}):
        await websocket.send_denial_response(PlainTextResponse(reason, status_code=status))
    else:
        await websocket.close(code=1008, reason=reason)


def _pick_subprotocol(offered: list[str]) -> str | None:
    return next((p for p in offered if p.startswith("viser-v")), None)


def _close_code(code: int | None) -> int:
    # 1005 / 1006 / 1015 are reserved: never sent in a close frame
    if code is None or code in (1005, 1006, 1015) or not (1000 <= code < 5000):
        return 1000 if code in (None, 1005) else 1011
    return code


async def _relay(websocket: WebSocket, port: int | None, host: str, open_timeout_s: float) -> None:
    if port is None:
        await _deny(websocket, 403, "unknown or expired session")
        return
    proto = _pick_subprotocol(list(websocket.scope.get("subprotocols", [])))
    if proto is None:
        reason = f"expected a viser-v* subprotocol (this server: {VISER_SUBPROTOCOL})"
        await _deny(websocket, 400, reason)
        return
    try:
        upstream = await ws_connect(
            f"ws://{host}:{port}/",
            subprotocols=[proto],  # type: ignore[list-item]
            additional_headers={VIEWER_SECRET_HEADER: viewer_secret()},
            max_size=UPSTREAM_MAX_SIZE,
            compression=None,
            open_timeout=open_timeout_s,
            ping_interval=None,  # the browser side keeps the session alive
        )
    except (OSError, InvalidHandshake, InvalidStatus, TimeoutError) as exc:
        log.warning("viewer on port %s unreachable: %s", port, exc)
        await _deny(websocket, 502, "viewer not reachable")
        return
    try:
        await websocket.accept(subprotocol=upstream.subprotocol or proto)
    except Exception:
        await upstream.close()
        return
    await _pump(websocket, upstream)


async def _pump(websocket: WebSocket, upstream: ClientConnection) -> None:
    """Relay frames both ways until one side closes; then close the other with its code."""
    close = {"code": 1000, "reason": ""}

    async def down() -> None:  # viser → browser
        try:
            async for msg in upstream:
                if isinstance(msg, bytes):
                    await websocket.send_bytes(msg)
                else:
                    await websocket.send_text(msg)
        except ConnectionClosed:
            pass
        close["code"] = _close_code(upstream.close_code)
        close["reason"] = upstream.close_reason or ""

    async def up() -> None:  # browser → viser
        while True:
            msg = await websocket.receive()
            if msg["type"] == "websocket.disconnect":
                close["code"] = _close_code(msg.get("code"))
                close["reason"] = msg.get("reason") or ""
                return
            if msg.get("bytes") is not None:
                await upstream.send(msg["bytes"])
            elif msg.get("text") is not None:
                await upstream.send(msg["text"])

    tasks = [asyncio.create_task(down()), asyncio.create_task(up())]
    try:
        done, pending = await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
        for t in done:
            exc = t.exception()
            if exc is not None and not isinstance(exc, ConnectionClosed | WebSocketDisconnect):
                log.warning("viser relay ended by %r", exc)
                close["code"] = 1011
    finally:
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await t
        with contextlib.suppress(Exception):
            await upstream.close(code=close["code"], reason=close["reason"][:120])
        if websocket.client_state == WebSocketState.CONNECTED:
            with contextlib.suppress(Exception):
                await websocket.close(code=close["code"], reason=close["reason"][:120])
