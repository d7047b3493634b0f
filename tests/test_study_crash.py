"""A real crash: a subprocess runs a bot session, is killed with SIGKILL in the middle of a trial,
is restarted and finishes. Every completed trial and answer is intact, the interrupted trial is
recorded as aborted and re-run once, and nothing is duplicated. (SQLite only: its cost is the bot
processes; the same recovery on PostgreSQL, by another server and on restart, is in
tests/test_app_two_servers.py, tests/test_study_leases.py and tests/test_app_server.py.)"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections import Counter
from pathlib import Path

import pytest
from sqlalchemy import Engine, select

from study.db import open_database, transaction
from study.models import Response, StudySession, Trial
from study.store import create_study
from study.testing import quick_study

REPO = Path(__file__).resolve().parents[1]


def _snapshot(engine: Engine) -> tuple[dict[int, tuple], dict[int, dict[str, int]], list[int]]:
    with transaction(engine) as db:
        trials = {
            t.id: (t.status, t.outcome, t.time_s, t.n_frames, t.planned_index, t.attempt)
            for t in db.scalars(select(Trial).where(Trial.is_practice.is_(False)))
        }
        answers: dict[int, dict[str, int]] = {}
        for r in db.scalars(select(Response)):
            answers.setdefault(r.trial_id, {})[r.item] = r.value
        running = [i for i, t in trials.items() if t[0] == "running"]
    return trials, answers, running


def _bots(url: str, study_id: int, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "study.cli", "bots", "--study", str(study_id), "--db", url, *extra],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_sigkill_mid_trial_then_restart_finishes_cleanly(db_url: str) -> None:
    url = db_url
    engine = open_database(url)
    study_id = create_study(engine, quick_study())  # 3 conditions x 2 trials, paper corruption
    # Slow the bot (20 ms per frame) so the kill lands inside a trial, after two answered trials.
    proc = _bots(url, study_id, "--participants", "1", "--frame-sleep", "0.02")
    killed_in: int | None = None
    deadline = time.monotonic() + 90
    args = ("--participants", "0", "--resume", "--frame-sleep", "0.02")
    while killed_in is None:
        assert time.monotonic() < deadline, "the bot never reached a trial in flight"
        assert proc.poll() is None, f"bot process ended early: {proc.communicate()}"
        trials, answers, running = _snapshot(engine)
        if running and len(answers) >= 2:
            os.kill(proc.pid, signal.SIGKILL)
            proc.wait()
            trials, answers, running = _snapshot(engine)
            if running:  # still running in the database: the kill landed mid-trial
                killed_in = running[0]
                break
            proc = _bots(url, study_id, *args)  # the trial ended just before the kill: retry
        time.sleep(0.01)
    assert proc.returncode == -signal.SIGKILL
    before_trials, before_answers = trials, answers
    completed_before = {i: t for i, t in before_trials.items() if t[0] == "completed"}
    assert len(before_answers) >= 2 and set(before_answers) <= set(completed_before)

    done = subprocess.run(
        [sys.executable, "-m", "study.cli", "bots", "--study", str(study_id), "--db", url,
         "--participants", "0", "--resume"],
        cwd=REPO, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    report = json.loads(done.stdout)
    assert report["recovered"] == [killed_in]
    assert list(report["states"].values()) == ["done"]

    after_trials, after_answers, running = _snapshot(engine)
    assert running == []
    for trial_id, row in completed_before.items():  # completed trials are untouched
        assert after_trials[trial_id] == row
    for trial_id, items in before_answers.items():  # and so are their answers
        assert after_answers[trial_id] == items
    with transaction(engine) as db:
        crashed = db.get(Trial, killed_in)
        assert crashed.status == "aborted" and crashed.abort_reason == "server crash"
        reruns = list(db.scalars(select(Trial).where(Trial.retry_of_id == killed_in)))
        assert len(reruns) == 1
        rerun = reruns[0]
        assert rerun.status == "completed" and rerun.planned_index == crashed.planned_index
        assert (rerun.goal, rerun.condition_id, rerun.round) == (
            crashed.goal,
            crashed.condition_id,
            crashed.round,
        )
        assert rerun.attempt == crashed.attempt + 1 and rerun.seed != crashed.seed
        session = db.scalar(select(StudySession))
        assert session.state == "done" and not session.ended_early
        mains = list(db.scalars(select(Trial).where(Trial.is_practice.is_(False))))
    completed = Counter(t.planned_index for t in mains if t.status == "completed")
    assert completed == {i: 1 for i in range(6)}  # every planned trial exactly once
    assert sorted(t.position for t in mains) == list(range(7))
    assert all(len(after_answers[t.id]) == 8 for t in mains if t.status == "completed")
    assert killed_in not in after_answers
