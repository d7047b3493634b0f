"""What a network peer can make the server do before it is trusted, against the app served the
way `disco serve` serves it (`app.server.uvicorn_config`, a real uvicorn on a loopback port):
a burst of wrong logins is throttled before Argon2 runs and never hashes more than the bound at
once; request bodies are capped (declared and streamed) and admin routes refuse before reading
one; forwarded headers count only from configured proxies; a request head that never completes
is answered and closed."""

from __future__ import annotations

import dataclasses
import os
import re
import select
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from fastapi import FastAPI, WebSocket
from fastapi.routing import APIRoute
from websockets.sync.client import connect

from app.auth import MAX_VERIFYING, AdminAuth
from app.http_limits import MAX_BODY_BYTES, parse_forwarded_allow_ips
from app.server import DiscoServer, ServerSettings, build_server, create_app, uvicorn_config
from tests.harness import ThreadedUvicorn

PASSWORD = "correct horse battery"
WAIT_S = 60.0  # upper bound for an answer (never an assertion on speed)
HEAD_TIMEOUT_S = 1.0  # short, so the head-timeout test is quick; the default is the CLI's


def _served(app: Any, settings: ServerSettings, lifespan: bool = True) -> ThreadedUvicorn:
    """``app`` under :func:`uvicorn_config` for ``settings`` (a second server on the same app
    runs with ``lifespan=False``: it must not shut the app down)."""
    config = uvicorn_config(app, settings)
    if not lifespan:
        config.lifespan = "off"
    return ThreadedUvicorn(app, config)


def _settings(tmp: Path, **kw: Any) -> ServerSettings:
    base: dict[str, Any] = dict(
        database_url=f"sqlite:///{tmp}/app.db",
        admin_password=PASSWORD,
        admin_file=tmp / "admin.json",
        demo_studies=False,
        view_port=0,
        loop_process=False,
        head_timeout_s=HEAD_TIMEOUT_S,
    )
    base.update(kw)
    return ServerSettings(**base)


@pytest.fixture(scope="module")
def disco(tmp_path_factory: pytest.TempPathFactory) -> DiscoServer:
    return build_server(_settings(tmp_path_factory.mktemp("limits")))


@pytest.fixture(scope="module")
def app(disco: DiscoServer) -> Any:
    return create_app(disco)


@pytest.fixture(scope="module")
def served(app: Any, disco: DiscoServer) -> Iterator[ThreadedUvicorn]:
    s = _served(app, disco.settings)
    yield s
    s.stop()


@pytest.fixture
def auth(disco: DiscoServer) -> AdminAuth:
    """A fresh throttle and session table for each test (the routes read ``disco.auth``); few
    attempts allowed, so the tests hash few passwords."""
    disco.auth = AdminAuth(disco.password.hash, max_attempts=3)
    return disco.auth


def _client(url: str) -> httpx.Client:
    return httpx.Client(base_url=url, timeout=WAIT_S, verify=False)  # plain HTTP: no TLS setup


def _login_form(c: httpx.Client) -> str:
    page = c.get("/admin/login")
    assert page.status_code == 200
    return re.search(r'name="csrf" value="([^"]+)"', page.text).group(1)


def _try_login(c: httpx.Client, csrf: str, password: str, **headers: str) -> httpx.Response:
    return c.post(
        "/admin/login",
        data={"csrf": csrf, "password": password},
        headers=headers,
        follow_redirects=False,
    )


def _raw(port: int, data: bytes) -> socket.socket:
    sock = socket.create_connection(("127.0.0.1", port), timeout=WAIT_S)
    if data:
        sock.sendall(data)
    return sock


def _read_until_closed(sock: socket.socket) -> bytes:
    """Everything the server sends until it closes (fails if it does not within WAIT_S)."""
    got = b""
    try:
        while True:
            chunk = sock.recv(65536)
            if not chunk:
                return got
            got += chunk
    except TimeoutError:
        raise AssertionError(f"the server kept the connection open; got {got[:200]!r}") from None
    except ConnectionResetError:
        return got
    finally:
        sock.close()


def _status_line(sock: socket.socket) -> bytes:
    """The response's status line (fails if none comes within WAIT_S)."""
    got = b""
    try:
        while b"\r\n" not in got:
            chunk = sock.recv(4096)
            if not chunk:
                break
            got += chunk
    except TimeoutError:
        raise AssertionError(f"no answer while the body was pending; got {got!r}") from None
    return got.split(b"\r\n", 1)[0]


# ----------------------------------------------------------------------------- login burst
def test_a_burst_of_wrong_logins_is_throttled_before_hashing(
    served: ThreadedUvicorn, auth: AdminAuth
) -> None:
    n = 30
    clients = [_client(served.url) for _ in range(n)]
    tokens = [_login_form(c) for c in clients]  # each login with its own form token
    barrier = threading.Barrier(n)
    statuses: list[int] = []
    texts: list[str] = []
    lock = threading.Lock()

    def attempt(i: int) -> None:
        barrier.wait()
        r = _try_login(clients[i], tokens[i], f"wrong password {i}")
        with lock:
            statuses.append(r.status_code)
            texts.append(r.text)

    threads = [threading.Thread(target=attempt, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    for c in clients:
        c.close()
    assert len(statuses) == n
    assert set(statuses) <= {401, 429}, statuses
    assert 1 <= statuses.count(401) <= auth.max_attempts, statuses
    refused = [t for s, t in zip(statuses, texts, strict=True) if s == 429]
    assert all("too many login attempts" in t or "another login" in t for t in refused)
    assert 1 <= auth.peak_verifying <= MAX_VERIFYING
    # the hashes ran on the auth's own threads, at the lowest CPU priority
    hashers = [t for t in threading.enumerate() if t.name.startswith("disco-argon2")]
    assert hashers and all(os.getpriority(os.PRIO_PROCESS, t.native_id) == 19 for t in hashers)
    # the attempts that were checked count: the address is throttled now, even the right
    # password is refused without being hashed
    with _client(served.url) as c:
        csrf = _login_form(c)
        for _ in range(auth.max_attempts):
            if _try_login(c, csrf, "wrong again").status_code == 429:
                break
        r = _try_login(c, csrf, PASSWORD)
        assert r.status_code == 429 and "too many login attempts" in r.text


def test_the_right_password_still_logs_in(served: ThreadedUvicorn, auth: AdminAuth) -> None:
    with _client(served.url) as c:
        csrf = _login_form(c)
        assert _try_login(c, csrf, "wrong password").status_code == 401
        r = _try_login(c, csrf, PASSWORD)
        assert r.status_code == 303 and r.headers["location"] == "/admin"
        assert c.get("/admin", follow_redirects=False).status_code == 200


# ----------------------------------------------------------------------------- forwarded headers
def test_forwarded_for_from_loopback_does_not_dodge_the_throttle(
    served: ThreadedUvicorn, auth: AdminAuth
) -> None:
    with _client(served.url) as c:
        csrf = _login_form(c)
        codes = [
            _try_login(c, csrf, "wrong", **{"x-forwarded-for": f"10.9.8.{i}"}).status_code
            for i in range(auth.max_attempts + 2)
        ]
    # every attempt came from 127.0.0.1, whatever the header said
    assert codes == [401] * auth.max_attempts + [429, 429], codes


def test_forwarded_for_counts_from_a_configured_proxy(
    app: Any, disco: DiscoServer, auth: AdminAuth
) -> None:
    settings = dataclasses.replace(disco.settings, forwarded_allow_ips="127.0.0.1")
    proxied = _served(app, settings, lifespan=False)
    try:
        with _client(proxied.url) as c:
            csrf = _login_form(c)
            one = {"x-forwarded-for": "10.0.0.1"}
            n = auth.max_attempts
            codes = [_try_login(c, csrf, "wrong", **one).status_code for _ in range(n + 1)]
            assert codes == [401] * n + [429], codes
            # another client behind the same proxy is not locked out by the first
            r = _try_login(c, csrf, PASSWORD, **{"x-forwarded-for": "10.0.0.2"})
            assert r.status_code == 303
    finally:
        proxied.stop()


def test_forwarded_allow_ips_are_checked(run_cli: Any) -> None:
    assert parse_forwarded_allow_ips(None) == []
    assert parse_forwarded_allow_ips(" 10.0.0.5, 192.168.1.0/24 ") == ["10.0.0.5", "192.168.1.0/24"]
    assert parse_forwarded_allow_ips("*") == ["*"]
    with pytest.raises(ValueError, match="'proxy.local' is not an IP address"):
        parse_forwarded_allow_ips("10.0.0.5,proxy.local")
    code, _, err = run_cli("serve", "--port", "0", "--forwarded-allow-ips", "nonsense")
    assert code == 2 and "'nonsense' is not an IP address" in err and "Traceback" not in err


# ----------------------------------------------------------------------------- bodies
def test_a_huge_declared_body_is_refused_before_it_is_sent(served: ThreadedUvicorn) -> None:
    head = (
        b"POST /api/admin/sessions/1/pause HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        b"Content-Type: application/json\r\nContent-Length: 104857600\r\n\r\n"
    )
    reply = _read_until_closed(_raw(served.port, head))  # not one byte of the body sent
    assert reply.startswith(b"HTTP/1.1 413 "), reply[:200]
    assert f"larger than {MAX_BODY_BYTES // 1024} KiB".encode() in reply


def test_a_streamed_body_is_cut_off_once_over_the_cap(
    served: ThreadedUvicorn, auth: AdminAuth
) -> None:
    with _client(served.url) as c:
        _try_login(c, _login_form(c), PASSWORD)
        csrf = re.search(r'data-csrf="([^"]+)"', c.get("/admin").text).group(1)
        cookie = "; ".join(f"{k}={v}" for k, v in c.cookies.items())
    head = (
        "POST /api/admin/sessions/1/pause HTTP/1.1\r\nHost: 127.0.0.1\r\n"
        f"Cookie: {cookie}\r\nX-CSRF-Token: {csrf}\r\nContent-Type: application/json\r\n"
        "Transfer-Encoding: chunked\r\n\r\n"
    ).encode()
    sock = _raw(served.port, head)
    piece = b"x" * (32 * 1024)
    chunk = f"{len(piece):x}\r\n".encode() + piece + b"\r\n"
    sent = 0
    try:
        while sent < 64 * MAX_BODY_BYTES:  # far past the cap: the server must stop it
            sock.sendall(chunk)
            sent += len(piece)
            if select.select([sock], [], [], 0)[0]:
                break  # the server answered
    except (BrokenPipeError, ConnectionResetError):
        pass
    reply = _read_until_closed(sock)
    assert reply.startswith(b"HTTP/1.1 413 "), reply[:200]
    assert b"larger than" in reply
    assert sent > MAX_BODY_BYTES


def _post_routes(routes: Any, prefix: str = "") -> Iterator[str]:
    for route in routes:
        inner = getattr(route, "original_router", None)
        if inner is not None:
            ctx = getattr(route, "include_context", None)
            yield from _post_routes(inner.routes, prefix + getattr(ctx, "prefix", ""))
        elif isinstance(route, APIRoute) and "POST" in route.methods:
            yield prefix + route.path


def test_admin_posts_refuse_a_stranger_before_reading_the_body(
    served: ThreadedUvicorn, app: Any
) -> None:
    fill = {"study_id": "1", "session_id": "1", "action": "pause"}
    paths = [
        re.sub(r"\{(\w+)(:\w+)?\}", lambda m: fill.get(m.group(1), "x"), p)
        for p in _post_routes(app.routes)
        if (p.startswith("/admin") or p.startswith("/api/admin")) and p != "/admin/login"
    ]
    assert "/api/admin/sessions/1/pause" in paths and len(paths) >= 5, paths
    for path in paths:
        for ctype in ("application/json", "application/x-www-form-urlencoded"):
            head = (
                f"POST {path} HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Type: {ctype}\r\n"
                "Content-Length: 100000\r\n\r\n"  # under the cap; never sent
            ).encode()
            sock = _raw(served.port, head)
            try:
                status = _status_line(sock)
            finally:
                sock.close()
            assert status.startswith(b"HTTP/1.1 401 "), (path, ctype, status)


# ----------------------------------------------------------------------------- request heads
def test_a_request_head_that_never_completes_is_closed(served: ThreadedUvicorn) -> None:
    reply = _read_until_closed(_raw(served.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0."))
    assert reply.startswith(b"HTTP/1.1 408 "), reply
    assert _read_until_closed(_raw(served.port, b"")) == b""  # silent: closed, nothing said
    # on a kept-alive connection, the second request's head gets its own deadline
    sock = _raw(served.port, b"GET /healthz HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
    first = b""
    while b'"ok":true' not in first:
        chunk = sock.recv(4096)
        assert chunk, first
        first += chunk
    assert first.startswith(b"HTTP/1.1 200 ")
    sock.sendall(b"GET /healthz HT")
    assert _read_until_closed(sock).startswith(b"HTTP/1.1 408 ")


def test_a_websocket_outlives_the_head_deadline(disco: DiscoServer) -> None:
    echo = FastAPI()

    @echo.websocket("/echo")
    async def _echo(ws: WebSocket) -> None:
        await ws.accept()
        async for text in ws.iter_text():
            await ws.send_text(text)

    s = _served(echo, disco.settings)
    try:
        with connect(f"ws://127.0.0.1:{s.port}/echo", open_timeout=WAIT_S) as ws:
            ws.send("before")
            assert ws.recv(timeout=WAIT_S) == "before"
            time.sleep(3 * HEAD_TIMEOUT_S)  # past the deadline its upgrade request had
            ws.send("after")
            assert ws.recv(timeout=WAIT_S) == "after"
    finally:
        s.stop()
