"""The participant page's status poll reads the session's step from the database at most every
VIEW_CACHE_S, and at most every VIEW_CACHE_BUSY_S while a trial is in flight."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import app.live as live_module
from app.live import VIEW_CACHE_BUSY_S, VIEW_CACHE_S, LiveManager, LiveSession, TrialRun
from study.db import open_database
from study.session.flow import Flow
from study.store import add_participant, create_study
from study.testing import quick_study


def test_status_polls_reuse_the_step_longer_while_a_trial_is_in_flight(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    engine = open_database(f"sqlite:///{tmp_path / 'study.db'}")
    config = quick_study(corruption={"kind": "none"})
    study_id = create_study(engine, config)
    cred = add_participant(engine, study_id)
    flow = Flow(engine)
    sid = flow.open_session(cred.participant_id).session_id
    manager = LiveManager(flow, loop_process=False)
    live = LiveSession(sid, cred.participant_id, "P001", study_id, config.task, False)

    reads: list[int] = []
    real_view = flow.view

    def counted(session_id: int) -> Any:
        reads.append(session_id)
        return real_view(session_id)

    monkeypatch.setattr(flow, "view", counted)
    now = [1000.0]
    monkeypatch.setattr(live_module.time, "monotonic", lambda: now[0])

    def poll_for(seconds: float) -> int:
        """Poll at the page's 4 Hz for ``seconds``; the database reads it took."""
        before = len(reads)
        for _ in range(round(seconds / 0.25)):
            manager.status(live)
            now[0] += 0.25
        return len(reads) - before

    assert poll_for(2.0) == 8  # no trial: every 250 ms poll is over VIEW_CACHE_S, so fresh
    assert VIEW_CACHE_S < 0.25 < VIEW_CACHE_BUSY_S
    live.run = TrialRun(None, False, "left", "c", "none", 10.0, 0.1, now[0], phase="running")
    assert poll_for(4.0) == pytest.approx(4.0 / VIEW_CACHE_BUSY_S, abs=1)
    manager.forget_view(live)  # what the trial's end does: the next poll reads again
    live.run.phase = "finished"
    assert poll_for(1.0) == 4  # and back to VIEW_CACHE_S
