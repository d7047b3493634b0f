"""The pre-study check in a real headless Chromium (Debian's, through Playwright): a participant
with a (fake) gamepad passes the check page — the server pinged the page over the input
websocket and timed its answers — reaches practice, and the practice trial is stored with the
input's round trips, messages per second and late frames.

Thresholds are set loose: whether this machine's browser draws 30 frames per second is not what
is tested (the thresholds themselves are tested in tests/test_study_check.py)."""

from __future__ import annotations

from collections.abc import Iterator
from typing import Any

import pytest
from sqlalchemy import select

from study.db import transaction
from study.models import StudySession, Trial
from tests.test_app_browser import FAKE_GAMEPAD, WAIT_MS, App


@pytest.fixture(scope="module")
def app(tmp_path_factory: pytest.TempPathFactory) -> Iterator[App]:
    a = App(tmp_path_factory.mktemp("check-browser"), max_live=0)
    yield a
    a.stop()


def test_a_participant_passes_the_check_and_practice_stores_network_stats(
    app: App, browser: Any
) -> None:
    study_id = app.study(
        trials_per_condition=1,
        time_limit_s=2.0,
        demographics=[],
        practice={"duration_s": 1.0},
        check={"enabled": True, "measure_s": 3.0, "min_frame_rate_hz": 1.0, "max_rtt_ms": 2000.0},
    )
    page = browser.new_page(viewport={"width": 1000, "height": 900})
    errors: list[str] = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.add_init_script(FAKE_GAMEPAD)
    try:
        page.goto(app.link(study_id))
        page.click("#agree")
        page.wait_for_selector("#run-check", timeout=WAIT_MS)
        # the page marks the secure context once its script ran, after the button is there
        page.wait_for_selector("#c-secure.ok", timeout=WAIT_MS)
        page.click("#run-check")
        page.wait_for_selector("#continue:not([hidden])", timeout=WAIT_MS)
        assert page.locator("#attempts").inner_text() == "All checks passed."
        for item in ("secure", "device", "frames", "network"):
            assert page.locator(f"#c-{item}").get_attribute("class") == "ok", item
        assert "moving: gamepad" in page.locator("#c-device").inner_text()
        assert "round trip" in page.locator("#c-network").inner_text()
        page.click("#continue")
        page.wait_for_selector("#practice-left", timeout=WAIT_MS)  # practice
        page.click("#start")
        page.wait_for_selector("form[action$='/instructions']", timeout=WAIT_MS)
    finally:
        page.close()
    assert not errors, errors
    with transaction(app.server.engine) as db:
        s = db.scalar(select(StudySession).where(StudySession.study_id == study_id))
        (attempt,) = s.check_result["attempts"]
        practice = db.scalars(
            select(Trial).where(Trial.session_id == s.id, Trial.is_practice.is_(True))
        ).all()
    assert attempt["passed"] and attempt["report"]["device"] == "gamepad"
    assert attempt["network"]["rtt_samples"] >= 4 and attempt["report"]["secure_context"]
    t = practice[0]
    assert t.status == "completed"
    assert t.input_rtt_p50_ms is not None and t.input_rtt_p95_ms >= t.input_rtt_p50_ms >= 0
    assert t.input_msgs_per_s is not None and t.input_msgs_per_s > 10  # the page sends 100/s
    assert t.input_late_frames is not None and t.input_late_frames >= 0
