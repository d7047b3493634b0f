"""The whole participant experience in a real headless Chromium (Debian's, through Playwright),
against the real app: one uvicorn server on two ports (pages + input on one origin, the viser
views on the other), live trials at 10 Hz in their own threads.

* a participant with a (fake) gamepad does a 3-trial intersection study: consent, demographics,
  practice, instructions with the device check, goal → Start → 3-2-1 → live view with the
  time-left HUD → questionnaire, three times, then the end page; the rows are in the database
  and the gamepad's throttle is in the recorded trajectories;
* one trial driven with the keyboard (W held) records full throttle;
* during a Block Choice trial the viser view in the iframe is not blank and shows the robot (the
  picture changes where the robot is when the server hides the robot's bodies);
* admission, on a server with one live slot: the second participant to press Start sees their
  place in the queue, keeps waiting while the first answers the questionnaire (the slot is held
  through it), and their trial starts by itself when the first's session ends; a third who
  closes the tab leaves the queue; the admin live page lists the queue.

Without /usr/bin/chromium (or the playwright package) these tests skip, except under CI=true,
where they fail and say how to fix it. Bounds below are generous waits, never speed checks.
"""

from __future__ import annotations

import io
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from sqlalchemy import func, select

from app.bench_demos import InProcessServer
from study.config import StudyConfig
from study.db import transaction
from study.models import Participant, Response, StudySession, Trajectory, Trial
from study.runner import make_trial_env
from study.store import add_participant, create_study
from study.trajectory import Frames

WAIT_MS = 90_000  # generous: software WebGL on two busy cores

# A standard-mapping gamepad with the right stick pushed a little up (throttle) and nothing else.
FAKE_GAMEPAD = """
(() => {
  navigator.getGamepads = () => {
    const buttons = Array.from({ length: 17 }, () => ({ pressed: false, value: 0 }));
    return [{ id: "fake pad (STANDARD GAMEPAD)", index: 0, connected: true, mapping: "standard",
              timestamp: performance.now(), axes: [0, 0, 0, -0.6], buttons }];
  };
})();
"""


class App(InProcessServer):
    """The app on two loopback ports of one uvicorn server, in a thread."""

    def __init__(self, tmp: Path, **settings_kw: Any) -> None:
        super().__init__(
            database_url=f"sqlite:///{tmp}/browser.db",
            admin_password="browser-test-pw",
            admin_file=tmp / "admin.json",
            countdown_s=1.0,
            **settings_kw,
        )

    def study(self, **cfg: Any) -> int:
        data = {
            "task": "intersection",
            "conditions": [{"label": "No Copilot"}],
            "corruption": {"kind": "none"},
            "practice": {"duration_s": 0},
            **cfg,
        }
        return create_study(self.server.engine, StudyConfig.parse(data))

    def link(self, study_id: int, code: str | None = None) -> str:
        cred = add_participant(self.server.engine, study_id, code=code)
        return f"{self.base}/p/{cred.token}"


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    a = App(tmp_path_factory.mktemp("browser-app"), max_live=0)  # one participant at a time
    yield a
    a.stop()


def _new_page(browser: Any, gamepad: bool) -> tuple[Any, list[str]]:
    page = browser.new_page(viewport={"width": 1100, "height": 650})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    if gamepad:
        page.add_init_script(FAKE_GAMEPAD)
    return page, errors


def _answer_questionnaire(page: Any) -> None:
    page.wait_for_selector("#questionnaire", timeout=WAIT_MS)
    for fieldset in page.locator("fieldset.item").all():
        points = fieldset.locator("label.point")
        points.nth(points.count() // 2).click()
    page.click("#submit")


def _wait(page: Any, selector: str, app: App | None = None) -> None:
    """Wait for ``selector``; on a timeout say what the page and the server show."""
    from playwright.sync_api import TimeoutError as PlaywrightTimeout

    try:
        page.wait_for_selector(selector, timeout=WAIT_MS)
    except PlaywrightTimeout:
        msg = page.evaluate("() => (document.querySelector('#message') || {}).textContent")
        runs = [] if app is None else [(x.session_id, x.run) for x in app.server.manager.sessions()]
        raise AssertionError(
            f"{selector} never showed; url {page.url}; message {msg!r}; {runs}"
        ) from None


def _run_trial(page: Any, app: App, keys: str | None = None, measure: bool = False) -> None:
    """On a trial page: Start, see the countdown and the HUD, wait for the next step.
    ``measure``: also check that the page's gamepad input streams to the trial."""
    _wait(page, "#start:not([hidden])", app)
    page.click("#start")
    _wait(page, "#countdown:not([hidden])", app)
    _wait(page, "#hud:not([hidden])", app)
    if keys:
        page.keyboard.down(keys)
    if measure:
        _check_input_streams(app)
    try:
        page.wait_for_selector("#questionnaire, #done, #goal", state="attached", timeout=WAIT_MS)
        page.wait_for_load_state("domcontentloaded")
        page.wait_for_function(
            "() => !document.querySelector('#hud') || document.querySelector('#hud').hidden",
            timeout=WAIT_MS,
        )
    finally:
        if keys:
            page.keyboard.up(keys)


def _check_input_streams(app: App) -> None:
    """The trial's channel receives the page's gamepad frames, in order, none dropped. The rate
    the page reaches is a property of the machine, measured by `disco bench web` (input_hz)."""
    (live,) = [x for x in app.server.manager.sessions() if x.busy]
    before = live.channel.stats().received
    time.sleep(1.5)
    st = live.channel.stats()
    assert st.received - before > 10, f"only {st.received - before} input messages in 1.5 s"
    assert any(s.device == "gamepad" for s in live.channel.recent())
    assert sum(st.dropped.values()) == 0 and st.gaps == 0, st


def _session(app: App, study_id: int) -> StudySession:
    with transaction(app.server.engine) as db:
        return db.scalar(select(StudySession).where(StudySession.study_id == study_id))


def _frames(app: App, session_id: int) -> list[Frames]:
    with transaction(app.server.engine) as db:
        q = (
            select(Trajectory)
            .join(Trial, Trial.id == Trajectory.trial_id)
            .where(Trial.session_id == session_id, Trial.is_practice.is_(False))
            .order_by(Trial.position)
        )
        return [Frames.decode(t.data, t.encoding) for t in db.scalars(q)]


def test_a_participant_does_a_three_trial_study_with_a_gamepad(app: App, browser: Any) -> None:
    study_id = app.study(trials_per_condition=3, time_limit_s=4.0, practice={"duration_s": 1.0})
    page, errors = _new_page(browser, gamepad=True)
    try:
        page.goto(app.link(study_id))
        page.click("#agree")
        page.fill("#f-age", "29")
        page.select_option("#f-robotics_experience", "novice")
        page.click("#continue")
        # practice: free control with a visible countdown of the practice time
        page.wait_for_selector("#practice-left", timeout=WAIT_MS)
        assert page.locator("#title").inner_text() == "Practice"
        page.click("#start")
        _wait(page, "#hud:not([hidden])", app)
        # the viewer comes from the second origin
        src = page.locator("#viewer").get_attribute("src")
        assert src and src.startswith("http://127.0.0.1:") and "/view/" in src
        assert f":{app.server.settings.view_port}/" in src
        # practice used up → instructions with the device check
        page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
        page.wait_for_function(
            "() => document.querySelector('#live').textContent.includes('gamepad')",
            timeout=WAIT_MS,
        )
        page.click("#continue")
        for i in range(3):
            page.wait_for_selector("#goal", timeout=WAIT_MS)
            assert page.locator("#title").inner_text() == f"Trial {i + 1} of 3"
            goal = page.locator(".goal-text").inner_text()
            assert any(w in goal for w in ("LEFT", "RIGHT", "STRAIGHT", "U-TURN")), goal
            assert "green" in page.locator("#goal").inner_text()
            _run_trial(page, app, measure=i == 0)
            _answer_questionnaire(page)
        page.wait_for_selector("#done", timeout=WAIT_MS)
    finally:
        page.close()
    assert not [e for e in errors if "Content Security Policy" in e], errors
    s = _session(app, study_id)
    assert s.state == "done" and not s.ended_early
    with transaction(app.server.engine) as db:
        trials = list(
            db.scalars(select(Trial).where(Trial.session_id == s.id, Trial.is_practice.is_(False)))
        )
        assert [t.status for t in trials] == ["completed"] * 3
        n = db.scalar(select(func.count()).select_from(Response).where(Response.session_id == s.id))
        assert n == 3 * 8
        practice = db.scalar(
            select(func.count()).where(Trial.session_id == s.id, Trial.is_practice.is_(True))
        )
        assert practice >= 1
    for frames in _frames(app, s.id):
        assert frames.n >= 10
        throttle = frames.raw[:, 1]
        assert np.median(throttle) > 0.3, "the gamepad's throttle did not reach the loop"


def test_one_trial_with_the_keyboard(app: App, browser: Any) -> None:
    study_id = app.study(trials_per_condition=1, time_limit_s=4.0, demographics=[])
    page, _ = _new_page(browser, gamepad=False)
    try:
        page.goto(app.link(study_id))
        page.click("#agree")
        page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
        page.click("#continue")
        page.wait_for_selector("#goal", timeout=WAIT_MS)
        page.keyboard.down("a")  # the device check follows the keyboard
        page.wait_for_function(
            "() => document.querySelector('#live').textContent.includes('keyboard')",
            timeout=WAIT_MS,
        )
        page.keyboard.up("a")
        _run_trial(page, app, keys="w")
        _answer_questionnaire(page)
        page.wait_for_selector("#done", timeout=WAIT_MS)
    finally:
        page.close()
    s = _session(app, study_id)
    (frames,) = _frames(app, s.id)
    held = frames.raw[:, 1] == 1.0
    assert held.sum() >= 5, "holding W did not give full throttle"
    assert (frames.keys[held] != 0).all()


def _pixels(page: Any) -> np.ndarray:
    from PIL import Image

    png = page.locator("#viewer").screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.float64)


def _block_pixels(img: np.ndarray) -> tuple[int, int]:
    """How many pixels show the red and the blue block's colour."""
    r, g, b = img[..., 0], img[..., 1], img[..., 2]
    red = int(((r > 140) & (g < 90) & (b < 90)).sum())
    blue = int(((b > 140) & (r < 90) & (g < 140)).sum())
    return red, blue


def test_block_choice_view_shows_the_robot(app: App, browser: Any, tmp_path: Path) -> None:
    study_id = app.study(
        task="block-choice", trials_per_condition=1, time_limit_s=60.0, demographics=[]
    )
    page, _ = _new_page(browser, gamepad=False)
    try:
        page.goto(app.link(study_id))
        page.click("#agree")
        page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
        page.click("#continue")
        page.wait_for_selector("#goal", timeout=WAIT_MS)
        assert "block" in page.locator(".goal-text").inner_text()
        live = app.server.manager.by_session(_session(app, study_id).id)
        assert live is not None and live.viewer is not None  # the trial's start, previewed
        # software WebGL compiles shaders and draws (fading in) slowly: poll until the scene
        # shows, both blocks included — the camera beside the arm does not hide either
        deadline = time.monotonic() + WAIT_MS / 1000
        while True:
            img = _pixels(page)
            red, blue = _block_pixels(img)
            if (img.std() > 20 and red > 20 and blue > 20) or time.monotonic() > deadline:
                break
            time.sleep(0.5)
        (tmp_path / "block-choice.png").write_bytes(page.locator("#viewer").screenshot())
        assert img.std() > 20, f"the view looks blank (pixel std {img.std():.1f})"
        assert red > 20 and blue > 20, f"block pixels in view: red {red}, blue {blue}"
        # the viewer runs in its own process: move the robot 100 m down through the poses it
        # is given (the preview's, before Start: no trial frame puts it back), then back
        plan = app.server.manager.flow.prepare(live.session_id)
        env = make_trial_env(plan.task, plan.time_limit_s)
        env.reset(seed=plan.seeds.env, options={"goal": plan.goal})
        robot = {n: pq for n, pq in env.poses().items() if n.startswith("panda")}
        env.close()
        assert robot, "no robot bodies in the scene"
        live.viewer.update({n: (np.asarray(p) - [0, 0, 100], q) for n, (p, q) in robot.items()})
        deadline = time.monotonic() + WAIT_MS / 1000
        while True:
            time.sleep(0.5)
            hidden = _pixels(page)
            changed = (np.abs(hidden - img).max(axis=2) > 40).mean()
            if changed > 0.01 or time.monotonic() > deadline:
                break
        (tmp_path / "block-choice-no-robot.png").write_bytes(page.locator("#viewer").screenshot())
        live.viewer.update(robot)
        assert changed > 0.01, f"hiding the robot changed only {changed:.2%} of the view"
        page.click("#start")
        _wait(page, "#hud:not([hidden])", app)
    finally:
        page.close()
        sid = _session(app, study_id).id
        app.server.manager.end_session(sid, "test over")


# ----------------------------------------------------------------------------- admission
@pytest.fixture(scope="module")
def one_slot(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    """A server with ``--max-live 1``; a closed waiting tab leaves the queue after 2 s."""
    a = App(tmp_path_factory.mktemp("browser-one-slot"), max_live=1, queue_drop_s=2.0)
    yield a
    a.stop()


def _to_first_trial(page: Any, link: str) -> None:
    page.goto(link)
    page.click("#agree")
    page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
    page.click("#continue")
    page.wait_for_selector("#goal", timeout=WAIT_MS)
    _wait(page, "#start:not([hidden])")


def _admission(app: App, page: Any) -> dict[str, Any]:
    """``/api/admin/live``'s admission part, read by the logged-in admin page."""
    live = page.request.get(f"{app.base}/api/admin/live").json()
    assert {"sessions", "admission"} <= set(live)
    return live["admission"]


def test_with_one_slot_the_second_participant_waits_and_starts_by_itself(
    one_slot: App, browser: Any, tmp_path: Path
) -> None:
    app = one_slot
    assert app.server.manager.admission.max_live == 1
    study_id = app.study(trials_per_condition=1, time_limit_s=3.0, demographics=[])
    first, _ = _new_page(browser, gamepad=True)
    second, errors = _new_page(browser, gamepad=True)
    third, _ = _new_page(browser, gamepad=True)
    admin, _ = _new_page(browser, gamepad=False)
    try:
        _to_first_trial(first, app.link(study_id, "FIRST"))
        _to_first_trial(second, app.link(study_id, "SECOND"))
        _to_first_trial(third, app.link(study_id, "THIRD"))
        first.click("#start")
        _wait(first, "#hud:not([hidden])", app)
        second.click("#start")
        _wait(second, "#queue:not([hidden])", app)
        assert "You are number 1 in the queue" in second.locator("#queue").inner_text()
        assert second.locator("#start").is_hidden()
        third.click("#start")
        _wait(third, "#queue:not([hidden])", app)
        assert "You are number 2 in the queue" in third.locator("#queue").inner_text()
        second.screenshot(path=str(tmp_path / "queue-waiting.png"))

        admin.goto(f"{app.base}/admin/login")
        admin.fill("#password", "browser-test-pw")
        admin.click("#login button[type=submit]")
        admin.wait_for_url("**/admin", timeout=WAIT_MS)
        a = _admission(app, admin)
        assert (a["max_live"], a["live"]) == (1, 1) and a["running"] <= 1  # trial or questionnaire
        assert [(q["participant"], q["position"]) for q in a["queue"]] == [
            ("SECOND", 1),
            ("THIRD", 2),
        ]
        health = admin.request.get(f"{app.base}/healthz").json()["admission"]
        assert health["waiting"] == 2 and "queue" not in health  # no codes for anonymous callers

        third.close()  # its page stops polling and its input socket closes: it leaves the queue
        deadline = time.monotonic() + WAIT_MS / 1000
        while len(_admission(app, admin)["queue"]) != 1 and time.monotonic() < deadline:
            time.sleep(0.2)
        a = _admission(app, admin)
        assert [q["participant"] for q in a["queue"]] == ["SECOND"] and a["dropped"] >= 1

        admin.goto(f"{app.base}/admin/live")
        row = admin.locator("#queue-rows tr[data-queued]")
        assert row.count() == 1
        assert row.locator("td").nth(0).inner_text() == "1"
        assert row.locator("td").nth(2).inner_text() == "SECOND"
        assert "1 of 1 slots in use" in admin.locator("#admission-summary").inner_text()
        admin.screenshot(path=str(tmp_path / "admin-queue.png"), full_page=True)

        # the first's trial ends; on the questionnaire they keep the slot: the second still waits
        first.wait_for_selector("#questionnaire", timeout=WAIT_MS)
        sid2 = _session_of(app, "SECOND")
        assert app.server.manager.admission.position(sid2) == 1
        assert second.locator("#queue").is_visible()
        assert second.locator("#countdown").is_hidden() and second.locator("#hud").is_hidden()
        _answer_questionnaire(first)
        first.wait_for_selector("#done", timeout=WAIT_MS)
        # the first's session is over: the second's trial starts by itself, no click
        _wait(second, "#countdown:not([hidden])", app)
        assert second.locator("#queue").is_hidden()
        _wait(second, "#hud:not([hidden])", app)
        second.wait_for_selector("#questionnaire", timeout=WAIT_MS)
        _answer_questionnaire(second)
        second.wait_for_selector("#done", timeout=WAIT_MS)
    finally:
        for p in (first, second, third, admin):
            if not p.is_closed():
                p.close()
    assert not [e for e in errors if "Content Security Policy" in e], errors
    with transaction(app.server.engine) as db:
        rows = db.execute(
            select(Participant.code, Trial.status, Trial.started_at, Trial.ended_at)
            .join(StudySession, StudySession.id == Trial.session_id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .where(StudySession.study_id == study_id)
        ).all()
    by_code = {code: (status, start, end) for code, status, start, end in rows}
    assert by_code["THIRD"][1] is None, by_code["THIRD"]  # the third's trial never started
    assert by_code["FIRST"][0] == by_code["SECOND"][0] == "completed"
    assert by_code["SECOND"][1] >= by_code["FIRST"][2]  # never two trials at once
    snap = app.server.manager.admission.snapshot()
    assert snap.live == 0 and snap.queue == ()  # both sessions over: both slots given back
    assert snap.reclaimed == 0  # the second was let in by the first's end, not by a timeout


def _session_of(app: App, code: str) -> int:
    with transaction(app.server.engine) as db:
        return db.scalar(
            select(StudySession.id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .where(Participant.code == code)
        )
