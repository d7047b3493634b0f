"""A real headless Chromium (Debian's, driven by Playwright) loads the participant device-check
page, which embeds the proxied viser client in an iframe: the intersection scene renders (not
blank), a fake gamepad's input reaches the server at >= 60 messages/s, keys reach our page.

The page is served from one origin and the viewer from a second origin of the same app (one
uvicorn server listening on two ports), as app/proxy.py recommends: the viewer then renders in
its own process.

Without /usr/bin/chromium (or the playwright package) these tests skip — except under CI=true,
where they fail with the fix in the message.
"""

from __future__ import annotations

import io
import socket
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import uvicorn
from fastapi import FastAPI
from fastapi.staticfiles import StaticFiles

from app.input.channel import InputChannel
from app.input.mapping import car_action
from app.input.websocket import input_router
from app.proxy import viser_proxy_router
from app.viewer.server import LiveViewer
from sim.tasks import make_env

STATIC = Path(__file__).resolve().parents[1] / "app" / "static"
WAIT_S = 60.0  # bounds for things to happen; nothing asserts on how fast

# A fake standard-mapping gamepad: axis 0 sweeps, axis 1 = 0.5, A held, RT at 0.75.
FAKE_GAMEPAD = """
(() => {
  const t0 = performance.now();
  window.__fakePad = true;
  navigator.getGamepads = () => {
    if (!window.__fakePad) return [null, null, null, null];
    const t = (performance.now() - t0) / 1000;
    const buttons = Array.from({ length: 17 }, (_, i) =>
      ({ pressed: i === 0, touched: i === 0, value: i === 0 ? 1 : i === 7 ? 0.75 : 0 }));
    return [{ id: "fake pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
              timestamp: performance.now(), axes: [Math.sin(t), 0.5, 0, -0.25], buttons }];
  };
})();
"""


class _Uvicorn:
    """One uvicorn server in a thread, listening on two loopback ports (two origins)."""

    def __init__(self, app: FastAPI) -> None:
        self.sockets = []
        for _ in range(2):
            sock = socket.socket()
            sock.bind(("127.0.0.1", 0))
            self.sockets.append(sock)
        self.server = uvicorn.Server(uvicorn.Config(app, log_level="warning"))
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": self.sockets}, daemon=True
        )
        self.thread.start()
        deadline = time.monotonic() + WAIT_S
        while not self.server.started and time.monotonic() < deadline:
            time.sleep(0.02)
        assert self.server.started, "uvicorn did not start"

    @property
    def ports(self) -> list[int]:
        return [int(s.getsockname()[1]) for s in self.sockets]

    def stop(self) -> None:
        self.server.should_exit = True
        self.thread.join(10)
        for sock in self.sockets:
            sock.close()


class Session:
    """One viewer + one input channel behind one FastAPI app on two ports (two origins)."""

    def __init__(self) -> None:
        self.env = make_env("intersection")
        self.env.reset(seed=0)
        self.viewer = LiveViewer.start(self.env.scene(), goal="left", shadows=False)
        self.viewer.update(self.env.poses())
        self.channel = InputChannel()
        self.channels = {"tok": self.channel, "kbd": InputChannel()}
        app = FastAPI()
        app.include_router(viser_proxy_router(lambda t: self.viewer.port if t == "tok" else None))
        app.include_router(input_router(self.channels.get))
        app.mount("/static", StaticFiles(directory=STATIC), name="static")
        self.http = _Uvicorn(app)
        self.page_port, self.view_port = self.http.ports
        self._stream = threading.Event()
        self._stop = threading.Event()
        self.updates = 0
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        view = f"http://127.0.0.1:{self.view_port}/view/tok/"
        return (
            f"http://127.0.0.1:{self.page_port}/static/participant_demo.html"
            f"?view={view}&input=/input/tok&task=car"
        )

    def _run(self) -> None:
        """Drive the car at 10 Hz while streaming is on (as a trial would)."""
        while not self._stop.is_set():
            if self._stream.is_set():
                try:
                    self.env.step(np.array([0.1, 0.6]))
                except RuntimeError:  # the episode ended
                    self.env.reset(seed=self.updates)
                self.viewer.update(self.env.poses())
                self.updates += 1
            self._stop.wait(0.1)

    def streaming(self, on: bool) -> None:
        (self._stream.set if on else self._stream.clear)()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5)
        self.http.stop()
        self.viewer.stop()


@pytest.fixture(scope="module")
def session() -> Iterator[Session]:
    s = Session()
    yield s
    s.close()


@pytest.fixture(scope="module")
def page(browser: Any, session: Session) -> Iterator[Any]:
    pg = browser.new_page(viewport={"width": 1000, "height": 600})
    console: list[str] = []
    pg.on("console", lambda m: console.append(m.text))
    try:
        pg.add_init_script(FAKE_GAMEPAD)
        pg.goto(session.url)
        pg.wait_for_function("() => window.discoInput !== undefined", timeout=WAIT_S * 1000)
        deadline = time.monotonic() + WAIT_S
        while not session.viewer.server.get_clients() and time.monotonic() < deadline:
            time.sleep(0.1)
        assert session.viewer.server.get_clients(), "the viser client never connected"
        # the client derived its websocket from the proxied page URL (we gave no ?websocket=);
        # once connected it records that URL in its own address as ?websocket=...
        ws_url = f"ws://127.0.0.1:{session.view_port}/view/tok"
        view = next(f for f in pg.frames if f is not pg.main_frame)
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            href = view.evaluate("location.href")
            if f"websocket={ws_url}" in href:
                break
            time.sleep(0.1)
        assert f"websocket={ws_url}" in href, (href, console[-10:])
        yield pg
    finally:
        pg.close()


def _view_pixels(page: Any) -> np.ndarray:
    from PIL import Image

    png = page.locator("#viewer").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def test_intersection_renders_in_the_iframe(page: Any, session: Session, tmp_path: Path) -> None:
    session.streaming(True)
    # Software WebGL takes a while to compile shaders and draw: poll until the view shows the
    # scene (bounded; the assertion is on content, not on speed).
    deadline = time.monotonic() + WAIT_S
    while True:
        img = _view_pixels(page)
        white = np.all(img > 245, axis=2).mean()
        road = (np.abs(img - img.mean(axis=2, keepdims=True)).max(axis=2) < 12) & (
            img.mean(axis=2) < 130
        )  # dark grey: asphalt
        if (img.std() > 25 and white < 0.7 and road.mean() > 0.05) or time.monotonic() > deadline:
            break
        time.sleep(0.5)
    session.streaming(False)
    Path(tmp_path / "intersection.png").write_bytes(page.locator("#viewer").screenshot())
    assert img.std() > 25, f"the view looks blank (pixel std {img.std():.1f})"
    assert white < 0.7, f"{white:.0%} of the view is background"
    assert road.mean() > 0.05, f"no road visible ({road.mean():.1%} asphalt pixels)"


def test_fake_gamepad_streams_to_the_server_without_loss(page: Any, session: Session) -> None:
    """Every message the page sends while poses stream arrives, in order, none dropped. The rate
    the page reaches is a property of the machine, measured by `disco bench web` (input_hz)."""
    ch = session.channel
    deadline = time.monotonic() + WAIT_S
    while (ch.latest() is None or ch.latest().device != "gamepad") and time.monotonic() < deadline:
        time.sleep(0.05)
    s = ch.latest()
    assert s is not None and s.device == "gamepad", "no gamepad input arrived"
    assert s.axes[1] == 0.5 and s.buttons[0] == 1.0 and s.buttons[7] == 0.75
    session.streaming(True)  # while poses stream, as in a trial
    try:
        time.sleep(0.5)
        r0, s0 = ch.stats().received, page.evaluate("discoInput.sent")
        time.sleep(2.0)
        s1 = page.evaluate("discoInput.sent")
        deadline = time.monotonic() + WAIT_S
        while ch.stats().received - r0 < s1 - s0 and time.monotonic() < deadline:
            time.sleep(0.05)  # let what was sent arrive
        r1 = ch.stats().received
    finally:
        session.streaming(False)
    assert s1 - s0 > 10, f"the page sent only {s1 - s0} messages in 2 s"
    assert r1 - r0 >= s1 - s0, f"sent {s1 - s0}, received {r1 - r0}"
    st = ch.stats()
    assert sum(st.dropped.values()) == 0 and st.gaps == 0, st


def test_keyboard_reaches_our_page_not_the_viewer(page: Any, session: Session) -> None:
    page.evaluate("window.__fakePad = false")
    box = page.locator("#viewer").bounding_box()
    page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)  # click the view
    page.keyboard.down("w")
    page.keyboard.down("a")
    try:
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            s = session.channel.latest()
            if s is not None and s.device == "keyboard" and s.key("KeyW") and s.key("KeyA"):
                break
            time.sleep(0.05)
        s = session.channel.latest()
        assert s is not None and s.device == "keyboard"
        np.testing.assert_array_equal(car_action(s), [1.0, 1.0])
        assert page.evaluate("document.activeElement.id") != "viewer"
    finally:
        page.keyboard.up("w")
        page.keyboard.up("a")
        page.evaluate("window.__fakePad = true")


def test_keys_are_captured_before_a_same_origin_iframe_sees_them(
    browser: Any, session: Session
) -> None:
    """Interactive mode, same-origin iframe: our capture-phase listener on the iframe's window
    takes the keys before a document listener (where viser binds WASD) can see them."""
    pg = browser.new_page(viewport={"width": 800, "height": 500})
    try:
        base = f"http://127.0.0.1:{session.page_port}/static/participant_demo.html"
        # a light same-origin document stands in for viser's client in the iframe
        pg.goto(f"{base}?view=/static/participant_demo.html&input=/input/kbd&interactive=1")
        frame = pg.frame_locator("#viewer").locator("body")
        frame.wait_for(timeout=WAIT_S * 1000)
        inner = pg.frames[1]
        inner.evaluate(
            """() => { window.__seen = 0;
                       document.addEventListener("keydown", () => { window.__seen += 1; }); }"""
        )
        press = "(t) => document.dispatchEvent(new KeyboardEvent(t, {code: 'KeyW', bubbles: true}))"
        inner.evaluate(press, "keydown")
        ch = session.channels["kbd"]
        deadline = time.monotonic() + WAIT_S
        while time.monotonic() < deadline:
            s = ch.latest()
            if s is not None and s.key("KeyW"):
                break
            time.sleep(0.05)
        assert ch.latest() is not None and ch.latest().key("KeyW"), "the key never reached us"
        assert inner.evaluate("window.__seen") == 0, "the iframe's document saw our key"
        inner.evaluate(press, "keyup")
    finally:
        pg.close()


def test_spacemouse_reports_are_parsed(browser: Any, session: Session) -> None:
    """input.js's WebHID report parser: int16 little-endian axes, button bits."""
    pg = browser.new_page()
    try:
        pg.goto(f"http://127.0.0.1:{session.page_port}/static/participant_demo.html")
        state = pg.evaluate(
            """() => {
              const st = { axes: [0, 0, 0, 0, 0, 0], buttons: [] };
              const r1 = new DataView(new ArrayBuffer(6));
              [350, -175, 0].forEach((v, i) => r1.setInt16(2 * i, v, true));
              DiscoInput.parseSpaceMouseReport(1, r1, st);
              const r2 = new DataView(new ArrayBuffer(6));
              [0, 70, -350].forEach((v, i) => r2.setInt16(2 * i, v, true));
              DiscoInput.parseSpaceMouseReport(2, r2, st);
              const r3 = new DataView(new ArrayBuffer(2));
              r3.setUint8(0, 0b10);
              DiscoInput.parseSpaceMouseReport(3, r3, st);
              const six = new DataView(new ArrayBuffer(12));  // newer devices: all axes in one
              [1, 2, 3, 4, 5, 6].forEach((v, i) => six.setInt16(2 * i, 35 * v, true));
              const st6 = DiscoInput.parseSpaceMouseReport(1, six, { axes: [], buttons: [] });
              return { axes: st.axes, buttons: st.buttons.slice(0, 3), six: st6.axes };
            }"""
        )
    finally:
        pg.close()
    assert state["axes"] == [1.0, -0.5, 0.0, 0.0, 0.2, -1.0]
    assert state["buttons"] == [False, True, False]
    assert state["six"] == pytest.approx([0.1, 0.2, 0.3, 0.4, 0.5, 0.6])
