"""Recording demonstrations through the browser with the scripted expert as the demonstrator:
``disco bench demos`` (and the browser test of the demonstration loop).

Each demonstrator is a real headless Chromium page on its demonstrator link (``/d/{token}``),
the page a person would use. Its ``navigator.getGamepads`` is an init script returning a
standard gamepad whose state this process sets: for the newest observation of the episode in
flight (the station's ``last_obs``, read from the server in this process), the task's scripted
expert gives an action and :func:`app.input.mapping.gamepad_state_for` the stick and button
positions that map back to it. So every frame goes the whole way a human's does — the page's
gamepad poll, the input websocket, the channel, the trial process's loop — and the stored label
is what the page sent. The expert acts on the observation after frame k while the loop may
already be at k + 1: one frame of lag, as a person has.

The server runs in this process (uvicorn on a thread, as :func:`build_server` makes it), so the
driver can read the stations; the loops still run in their own processes.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from app.input.mapping import gamepad_state_for

PAD_SCRIPT = """
(() => {
  window.__pad = { axes: [0, 0, 0, 0], buttons: new Array(17).fill(0) };
  navigator.getGamepads = () => [{
    id: "scripted expert (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
    timestamp: performance.now(), axes: window.__pad.axes.slice(),
    buttons: window.__pad.buttons.map((v) => ({ pressed: v >= 0.5, touched: v > 0, value: v })),
  }];
})();
"""
CLICK_RETRY_S = 1.0  # a Start the server refused is pressed again after this
WAIT_S = 180.0  # start-up bound on a busy 2-core machine (never a speed check)


class BenchDemosError(RuntimeError):
    """The recording could not be run (no browser, the server did not start, it stalled)."""


class InProcessServer:
    """The app (``build_server`` with ``settings``) under uvicorn on a thread: pages and input on
    one loopback port, the viewers on a second."""

    def __init__(self, **settings_kw: Any) -> None:
        import uvicorn

        from app.server import ServerSettings, build_server, create_app

        self.sockets = []
        for _ in range(2):
            s = socket.socket()
            s.bind(("127.0.0.1", 0))
            s.listen(64)
            self.sockets.append(s)
        page_port, view_port = (int(s.getsockname()[1]) for s in self.sockets)
        settings = ServerSettings(
            host="127.0.0.1", port=page_port, view_port=view_port, demo_studies=False, **settings_kw
        )
        self.server = build_server(settings)
        self.http = uvicorn.Server(uvicorn.Config(create_app(self.server), log_level="warning"))
        self.thread = threading.Thread(
            target=self.http.run, kwargs={"sockets": self.sockets}, daemon=True
        )
        self.thread.start()
        deadline = time.monotonic() + WAIT_S
        while not self.http.started and time.monotonic() < deadline:
            time.sleep(0.02)
        if not self.http.started:
            raise BenchDemosError("the server did not start")
        self.base = f"http://127.0.0.1:{page_port}"

    def stop(self) -> None:
        self.http.should_exit = True
        self.thread.join(30)
        for s in self.sockets:
            s.close()


@dataclass
class ExpertPad:
    """One demonstrator page driven by the task's scripted expert (see the module docstring)."""

    page: Any
    token: str
    server: Any  # app.server.DiscoServer
    episodes: int = 0  # episodes started on this page
    late_frames: int = 0  # control periods over 1.5 × dt after the previous one, all episodes
    finished: bool = False  # the set told it there is nothing left to record
    _plan: Any = None
    _last_run: Any = None
    _frame: int = -1
    _expert: Any = None
    _env: Any = None
    _heading: float = 0.0
    _state: tuple | None = None
    _next_click: float = 0.0

    def _set(self, action: Any) -> None:
        axes, buttons = gamepad_state_for(action, self._heading)
        state = (tuple(round(a, 4) for a in axes), tuple(round(b, 4) for b in buttons))
        if state != self._state:
            self.page.evaluate(
                "s => { window.__pad = s; }", {"axes": state[0], "buttons": state[1]}
            )
            self._state = state

    def _begin_episode(self, station: Any) -> None:
        import numpy as np

        from sim.tasks import make_env, make_expert
        from study.runner import trial_seeds

        plan = self._plan
        if self._env is None:
            self._env = make_env(plan.task)
            self._expert = make_expert(plan.task)
        obs, _ = self._env.reset(seed=trial_seeds(plan.seed).env, options={"goal": plan.goal})
        self._expert.reset(plan.goal, np.asarray(obs, dtype=np.float64))
        viewer = station.viewer
        self._heading = float(viewer.heading_deg()) if viewer is not None else 0.0
        self._frame = -1
        self._set(self._expert.act(np.asarray(obs, dtype=np.float64)))

    def step(self) -> None:
        """Do what is due now: start an episode, or act on a new frame."""
        import numpy as np

        station = self.server.demos.lookup(self.token)
        if station is None or self.finished:
            return
        run = station.run
        plan = station.plan  # set before the run it belongs to (DemoManager.begin)
        if run is not None and plan is not None and plan is not self._plan:
            self._count(run)
            self._plan = plan
            self.episodes += 1
            self._begin_episode(station)
        busy = run is not None and run.phase in ("countdown", "starting", "running")
        if busy:
            last = station.last_obs
            if last is not None and last[0] > self._frame:
                self._frame = last[0]
                self._set(self._expert.act(np.asarray(last[1], dtype=np.float64)))
            return
        self._set(np.zeros(station_dim(station)))  # hands off between episodes
        start = self.page.locator("#start")
        if self.page.locator("#complete").is_visible():
            self.finished = True
            return
        now = time.monotonic()
        if (
            station.busy
            or now < self._next_click
            or not start.is_visible()
            or not start.is_enabled()
        ):
            return
        try:
            start.click(timeout=5_000)
        except Exception:  # it went away meanwhile (another page filled the set): look again
            return
        # never wait here: the other pages' episodes need their actions every frame. A click
        # the server refused (no free slot, every goal in flight elsewhere) is tried again later.
        self._next_click = now + CLICK_RETRY_S

    def _count(self, run: Any) -> None:
        """Add the previous episode's late periods (its run is over once a new one began)."""
        if self._last_run is not None and self._last_run is not run:
            self.late_frames += int(self._last_run.late_frames)
        self._last_run = run

    def close(self) -> None:
        self._count(None)
        if self._env is not None:
            self._env.close()


def station_dim(station: Any) -> int:
    from sim.tasks import task_spec

    return task_spec(station.task).action_dim


@dataclass
class DemoRecording:
    """What ``disco bench demos`` measured."""

    task: str
    set_id: int
    set_name: str
    database_url: str
    demonstrators: int
    episodes_per_goal: int
    noise: float
    started_episodes: int
    kept: int
    discarded: int
    wall_s: float
    episode_s_mean: float | None
    frames_kept: int
    late_frames: int = 0  # control periods that came over 1.5 × dt late, every episode
    per_goal: dict[str, int] = field(default_factory=dict)

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)


def open_pages(browser: Any, base: str, tokens: list[str]) -> list[Any]:
    """One page per demonstrator link, with the expert's fake gamepad."""
    pages = []
    for token in tokens:
        page = browser.new_page(viewport={"width": 1100, "height": 650})
        page.add_init_script(PAD_SCRIPT)
        page.goto(f"{base}/d/{token}")
        page.wait_for_selector("#start", state="attached", timeout=WAIT_S * 1000)
        pages.append(page)
    return pages


def drive(pads: list[ExpertPad], set_id: int, server: Any, timeout_s: float) -> None:
    """Step every pad until the set is complete (or ``timeout_s`` passes: an error)."""
    from study.demo_sets import set_info

    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for pad in pads:
            pad.step()
        if all(p.finished for p in pads) or set_info(server.engine, set_id).complete:
            if not any(s.busy for s in server.demos.stations()):
                return
        time.sleep(0.005)
    raise BenchDemosError(f"the set was not complete after {timeout_s:.0f} s")


def _open_set(engine: Any, name: str, task: str, per_goal: int, noise: float, seed: int) -> int:
    """The set named ``name``: a new one, or the existing one to carry on recording into (it
    must be of ``task``; its own target, noise and seed stand)."""
    from study.demo_sets import create_demo_set, resolve_set, set_info
    from study.errors import NotFoundError

    try:
        set_id = resolve_set(engine, name)
    except NotFoundError:
        return create_demo_set(
            engine, name=name, task=task, episodes_per_goal=per_goal, noise=noise, seed=seed
        )
    if set_info(engine, set_id).task != task:
        raise BenchDemosError(f"demo set {name!r} is of another task")
    return set_id


def record_demos_in_browser(
    task: str,
    *,
    episodes_per_goal: int,
    demonstrators: int = 2,
    noise: float = 0.0,
    seed: int = 0,
    database_url: str,
    set_name: str | None = None,
    timeout_s: float = 7200.0,
    countdown_s: float = 1.0,
) -> DemoRecording:
    """Record a set through ``demonstrators`` browser pages driven by the expert (a new set, or
    carry on with the set named ``set_name`` until it is complete)."""
    from playwright.sync_api import sync_playwright

    from app.bench_web import CHROMIUM_ARGS, browser_problems, chromium_path
    from study.demo_sets import add_demonstrator, list_episodes, set_info

    problems = browser_problems()
    if problems:
        raise BenchDemosError("; ".join(problems))
    tmp = (
        Path(database_url.removeprefix("sqlite:///")).parent
        if database_url.startswith("sqlite:///")
        else Path(".")
    )
    app = InProcessServer(
        database_url=database_url,
        admin_password="bench-demos",
        admin_file=tmp / "bench-demos-admin.json",
        countdown_s=countdown_s,
        max_live=0,
    )
    try:
        engine = app.server.engine
        name = set_name or f"{task}-browser-{int(time.time())}"
        set_id = _open_set(engine, name, task, episodes_per_goal, noise, seed)
        tokens = [add_demonstrator(engine, set_id).token for _ in range(demonstrators)]
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
            try:
                pages = open_pages(browser, app.base, tokens)
                pads = [
                    ExpertPad(page, token, app.server)
                    for page, token in zip(pages, tokens, strict=True)
                ]
                t0 = time.monotonic()
                drive(pads, set_id, app.server, timeout_s)
                wall = time.monotonic() - t0
                for pad in pads:
                    pad.close()
            finally:
                browser.close()
        info = set_info(engine, set_id)
        episodes = list_episodes(engine, set_id, limit=1_000_000)
        times = [e.time_s for e in episodes if e.time_s is not None]
        return DemoRecording(
            task=task,
            set_id=set_id,
            set_name=name,
            database_url=database_url,
            demonstrators=demonstrators,
            episodes_per_goal=info.episodes_per_goal,
            noise=info.noise,
            started_episodes=sum(p.episodes for p in pads),
            kept=info.n_kept,
            discarded=sum(info.discarded.values()),
            wall_s=round(wall, 1),
            episode_s_mean=round(sum(times) / len(times), 2) if times else None,
            frames_kept=info.frames,
            late_frames=sum(p.late_frames for p in pads),
            per_goal=dict(info.kept),
        )
    finally:
        app.stop()
