"""The viser proxy: client files under /view/{token}/, the websocket relayed with viser's
subprotocol, real viser messages both ways (a real uvicorn server, a real viser server)."""

from __future__ import annotations

import gzip
import os
import socket
import threading
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from typing import Any

import msgspec
import numpy as np
import pytest
import uvicorn
import viser
import zstandard
from fastapi import FastAPI
from viser import _messages
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import ClientConnection, connect

from app.proxy import MAX_VIEW_CONNECTIONS, VISER_BUILD, VISER_SUBPROTOCOL, viser_proxy_router
from app.viewer.process import ViewerProcess, ViewerProcessError, _PoseSlot
from app.viewer.server import REFUSED_CODE, VIEWER_SECRET_HEADER, LiveViewer
from sim.tasks import make_env
from study.trial_process import context

WAIT_S = 20.0  # upper bound for anything to arrive (never an assertion on speed)
PORTS: dict[str, int] = {}  # token -> viewer port, what the proxy resolves


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


class _Server:
    """uvicorn in a thread on a free loopback port."""

    def __init__(self, app: FastAPI) -> None:
        self.port = _free_port()
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning")
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _Server:
        self.thread.start()
        _wait(lambda: self.server.started, "uvicorn start")
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(10)

    @property
    def http(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    @property
    def ws(self) -> str:
        return f"ws://127.0.0.1:{self.port}"


def _wait(cond: Callable[[], Any], what: str) -> Any:
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        value = cond()
        if value:
            return value
        time.sleep(0.02)
    raise AssertionError(f"gave up waiting for {what}")


def _decode(frame: bytes) -> list[dict]:
    """viser's wire format: two uint64 sizes, zstd msgpack, then raw buffers."""
    n_inner = int.from_bytes(frame[:8], "little")
    n_comp = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n_comp], n_inner)
    return list(msgspec.msgpack.decode(inner)["messages"])


def _recv_until(ws: ClientConnection, *preds: Callable[[dict], bool]) -> list[dict]:
    """Receive until every predicate has matched some message."""
    seen: list[dict] = []
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        frame = ws.recv(timeout=WAIT_S)
        assert isinstance(frame, bytes), "viser frames are binary"
        seen.extend(_decode(frame))
        if all(any(p(m) for m in seen) for p in preds):
            return seen
    raise AssertionError(f"no matching message in {[m.get('type') for m in seen][-20:]}")


def _camera_message() -> bytes:
    msg = _messages.ViewerCameraMessage(
        wxyz=(1.0, 0.0, 0.0, 0.0),
        position=(0.0, -5.0, 3.0),
        fov=1.0,
        near=0.01,
        far=1000.0,
        image_height=480,
        image_width=640,
        look_at=(0.0, 0.0, 0.0),
        up_direction=(0.0, 0.0, 1.0),
    )
    return msgspec.msgpack.encode(msg.as_serializable_dict())


@pytest.fixture(scope="module")
def env() -> Any:
    e = make_env("intersection")
    e.reset(seed=0)
    return e


@pytest.fixture(scope="module")
def viewer(env: Any) -> Iterator[LiveViewer]:
    v = LiveViewer.start(env.scene())
    v.update(env.poses())
    yield v
    v.stop()


@pytest.fixture(scope="module")
def server(viewer: LiveViewer) -> Iterator[_Server]:
    PORTS.update(tok=viewer.port, dead=_free_port())  # nothing listens on the dead one

    def resolve(token: str) -> int | None:
        if token == "boom":
            raise RuntimeError("resolver bug")
        return PORTS.get(token)

    app = FastAPI()
    app.include_router(viser_proxy_router(resolve))
    with _Server(app) as s:
        yield s


def _get(url: str, headers: dict[str, str] | None = None) -> tuple[int, dict, bytes]:
    req = urllib.request.Request(url, headers=headers or {})

    class NoRedirect(urllib.request.HTTPRedirectHandler):
        def redirect_request(self, *args: Any, **kwargs: Any) -> None:
            return None

    opener = urllib.request.build_opener(NoRedirect)
    try:
        with opener.open(req, timeout=WAIT_S) as r:
            return r.status, dict(r.headers), r.read()
    except urllib.error.HTTPError as e:
        return e.code, dict(e.headers), e.read()


def test_serves_viser_index_html(server: _Server) -> None:
    status, headers, body = _get(server.http + "/view/tok/")
    assert status == 200
    assert headers["content-type"].startswith("text/html")
    assert body == (VISER_BUILD / "index.html").read_bytes()
    assert headers.get("origin-agent-cluster") == "?1"
    status, headers, gz = _get(server.http + "/view/tok/", {"Accept-Encoding": "gzip"})
    assert status == 200 and headers.get("content-encoding") == "gzip"
    assert gzip.decompress(gz) == body
    status, _, again = _get(server.http + "/view/tok/index.html")
    assert status == 200 and again == body


def test_http_refusals_and_redirect(server: _Server) -> None:
    assert _get(server.http + "/view/nope/")[0] == 403
    assert _get(server.http + "/view/boom/")[0] == 403  # a raising resolver is a refusal
    assert _get(server.http + "/view/tok/missing.js")[0] == 404
    assert _get(server.http + "/view/tok/%2e%2e/%2e%2e/pyproject.toml")[0] == 404
    status, headers, _ = _get(server.http + "/view/tok")
    assert status == 307 and headers["location"].endswith("/view/tok/")


def test_relay_passes_subprotocol_and_viser_messages_both_ways(
    server: _Server, viewer: LiveViewer, env: Any
) -> None:
    with connect(server.ws + "/view/tok", subprotocols=[VISER_SUBPROTOCOL], max_size=None) as ws:
        assert ws.subprotocol == VISER_SUBPROTOCOL
        # downstream: the backlog carries the scene that SceneView built
        seen = _recv_until(
            ws, lambda m: m.get("type") == "FrameMessage" and m.get("name") == "/disco/car"
        )
        names = {m.get("name") for m in seen}
        assert "/disco/road" in names
        # upstream: a camera message registers us as a viser client
        ws.send(_camera_message())
        _wait(lambda: viewer.server.get_clients(), "viser to register the client")
        # the chase camera is then applied to this client, and poses stream
        env.step(np.array([0.0, 1.0]))
        assert viewer.update(env.poses()) >= 1
        _recv_until(
            ws,
            lambda m: m.get("type") == "SetPositionMessage" and m.get("name") == "/disco/car",
            lambda m: m.get("type") in ("SetCameraPositionMessage", "SetCameraLookAtMessage"),
        )
    # closing the browser side closes the upstream one
    _wait(lambda: not viewer.server.get_clients(), "viser to drop the client")


def test_the_viewer_port_streams_nothing_to_a_websocket_without_the_secret(
    server: _Server, viewer: LiveViewer
) -> None:
    direct = f"ws://127.0.0.1:{viewer.port}/"
    for headers in ({}, {VIEWER_SECRET_HEADER: "a guess"}):
        with connect(
            direct, subprotocols=[VISER_SUBPROTOCOL], additional_headers=headers, max_size=None
        ) as ws:
            frames = []
            with pytest.raises(ConnectionClosed):
                while True:
                    frames.append(ws.recv(timeout=WAIT_S))
        assert frames == [], f"the scene leaked: {len(frames)} frame(s)"
        assert ws.close_code == REFUSED_CODE, ws.close_code
    assert not viewer.server.get_clients()
    # the proxy, which holds the secret, still gets the scene (more in the relay test)
    with connect(server.ws + "/view/tok", subprotocols=[VISER_SUBPROTOCOL], max_size=None) as ws:
        _recv_until(ws, lambda m: m.get("name") == "/disco/road")


def test_websocket_refusals(server: _Server) -> None:
    with pytest.raises(InvalidStatus) as bad_token:
        connect(server.ws + "/view/nope", subprotocols=[VISER_SUBPROTOCOL])
    assert bad_token.value.response.status_code == 403
    with pytest.raises(InvalidStatus) as no_proto:
        connect(server.ws + "/view/tok")
    assert no_proto.value.response.status_code == 400
    with pytest.raises(InvalidStatus) as dead:
        connect(server.ws + "/view/dead", subprotocols=[VISER_SUBPROTOCOL])
    assert dead.value.response.status_code == 502


def test_version_mismatch_close_is_passed_through(server: _Server) -> None:
    with connect(server.ws + "/view/tok", subprotocols=["viser-v0.0.0"]) as ws:
        assert ws.subprotocol == "viser-v0.0.0"
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=WAIT_S)
    assert ws.close_code == 1002
    assert "Version mismatch" in (ws.close_reason or "")


def test_viewer_stop_closes_the_browser_socket(env: Any) -> None:
    v = LiveViewer.start(env.scene())
    app = FastAPI()
    app.include_router(viser_proxy_router(lambda t: v.port if t == "x" else None, prefix="/v"))
    with _Server(app) as s:
        ws = connect(s.ws + "/v/x/", subprotocols=[VISER_SUBPROTOCOL], max_size=None)
        ws.recv(timeout=WAIT_S)
        v.stop()
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=WAIT_S)
        ws.close()


def test_router_rejects_bad_prefix() -> None:
    with pytest.raises(ValueError, match="prefix"):
        viser_proxy_router(lambda t: None, prefix="view/")
    assert viser.__version__ in VISER_SUBPROTOCOL


# --- a viewer in its own process (app.viewer.process) -------------------------------------------


def _refused_directly(port: int) -> None:
    with connect(f"ws://127.0.0.1:{port}/", subprotocols=[VISER_SUBPROTOCOL]) as ws:
        with pytest.raises(ConnectionClosed):
            while True:
                ws.recv(timeout=WAIT_S)
        assert ws.close_code == REFUSED_CODE, ws.close_code


def test_a_viewer_process_streams_poses_through_the_proxy_and_only_to_it(
    server: _Server, env: Any
) -> None:
    proc = ViewerProcess.start(env.scene())
    try:
        assert proc.running and proc.has_markers and proc.pid is not None
        PORTS["proc"] = proc.port
        _refused_directly(proc.port)  # no secret: refused (the proxy's, below, is let in)
        with connect(
            server.ws + "/view/proc", subprotocols=[VISER_SUBPROTOCOL], max_size=None
        ) as ws:
            _recv_until(ws, lambda m: m.get("name") == "/disco/road")
            ws.send(_camera_message())
            _wait(lambda: proc.clients == 1, "the viewer process to count its client")
            proc.set_goal("left")
            before = proc.updates
            env.step(np.array([0.0, 1.0]))
            proc.update(env.poses())
            _recv_until(
                ws,
                lambda m: m.get("type") == "SetPositionMessage" and m.get("name") == "/disco/car",
            )
            _wait(lambda: proc.updates == before + 1, "the update to be counted")
        _wait(lambda: proc.clients == 0, "the viewer process to drop the client")
    finally:
        proc.stop()
    assert not proc.running
    proc.update(env.poses())  # a stopped viewer ignores updates and goals, never raises
    proc.set_goal(None)


def test_a_viewer_process_that_died_reads_as_not_running_and_says_so(env: Any) -> None:
    proc = ViewerProcess.start(env.scene())
    try:
        proc._proc.kill()
        _wait(lambda: not proc.running, "the dead viewer to read as not running")
        # the live manager counts these and starts another viewer (tests/test_app_server.py)
        with pytest.raises(ViewerProcessError, match="gone"):
            proc.update(env.poses())
        with pytest.raises(ViewerProcessError, match="gone"):
            proc.set_goal(None)
    finally:
        proc.stop()


def test_a_viewer_process_exits_when_the_servers_end_of_its_pipes_closes(env: Any) -> None:
    proc = ViewerProcess.start(env.scene())
    child = proc._proc
    try:
        proc._conn.close()  # as when the server process dies
        proc._bell.close()
        child.join(WAIT_S)
        assert child.exitcode == 0
    finally:
        proc._stopped = proc._freed = True  # its pipes are closed already


def test_a_viewer_process_that_cannot_start_says_why(env: Any) -> None:
    with pytest.raises(ViewerProcessError, match="could not start: TypeError"):
        ViewerProcess.start(env.scene(), no_such_option=1)


def test_a_viewer_process_skips_a_bad_batch_and_keeps_running(env: Any) -> None:
    with ViewerProcess.start(env.scene()) as proc:
        proc._slot.write(b"not a pickle")  # what a torn read would give it
        os.write(proc._bell.fileno(), b"\0")
        _wait(lambda: proc.failures == 1, "the bad batch to be skipped")
        proc.update(env.poses())
        _wait(lambda: proc.updates >= 1, "the next good batch to be applied")
        assert proc.running


def test_the_pose_slot_gives_the_newest_batch_once_and_survives_a_writer_that_died() -> None:
    slot = _PoseSlot(context(), size=64)
    assert _PoseSlot.read(slot.header, slot.data, 0) == (0, None)  # nothing written yet
    slot.write(b"first")
    slot.write(b"second")
    version, blob = _PoseSlot.read(slot.header, slot.data, 0)
    assert blob == b"second"
    assert _PoseSlot.read(slot.header, slot.data, version) == (version, None)  # seen already
    slot.header[0] += 1  # a writer stopped half-way: odd
    slot.write(b"third")
    assert _PoseSlot.read(slot.header, slot.data, version)[1] == b"third"
    with pytest.raises(ValueError, match="exceeds 64"):
        slot.write(bytes(65))


def test_views_of_one_session_are_capped_and_a_closed_one_frees_its_place(
    server: _Server,
) -> None:
    from contextlib import ExitStack

    def view() -> ClientConnection:
        return connect(server.ws + "/view/tok", subprotocols=[VISER_SUBPROTOCOL], max_size=None)

    with ExitStack() as stack:
        first = stack.enter_context(view())
        for _ in range(MAX_VIEW_CONNECTIONS - 1):
            stack.enter_context(view())
        with pytest.raises(InvalidStatus) as over:
            view()
        assert over.value.response.status_code == 429
        first.close()
        deadline = time.monotonic() + WAIT_S
        while True:  # the relay notices the close, then the place is free
            try:
                with view() as again:
                    _recv_until(again, lambda m: m.get("name") == "/disco/road")
                break
            except InvalidStatus:
                assert time.monotonic() < deadline, "the closed view's place never freed"
                time.sleep(0.05)
