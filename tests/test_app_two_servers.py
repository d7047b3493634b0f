"""Two real ``disco serve`` processes on one PostgreSQL database (the throwaway cluster of
tests/conftest.py) serve two participants of one study at once. Each running trial belongs to
the server that runs it (its lease); when one server is killed with SIGKILL mid-trial, the other
records that trial as aborted ("server crash") and schedules its re-run, as a restart does on
SQLite, and the participant goes on from the surviving server. The survivor's own trial is
untouched, and its clean stop releases its lease."""

from __future__ import annotations

import json
import os
import re
import signal
import threading
import time
from pathlib import Path
from typing import Any

import httpx
from sqlalchemy import select
from websockets.sync.client import connect

from study.config import StudyConfig
from study.db import open_database, transaction
from study.models import Event, RunnerLease, Trial
from study.store import add_participant, create_study
from tests.harness import WAIT_S, ServeChild, free_ports

BRAKE = [0.0, 0.0, 0.0, 1.0]  # right stick down: the car stays put, the trial cannot end


def _server(cwd: Path, url: str) -> ServeChild:
    """``disco serve --db URL`` on a free port (no demo studies, views on the same port, trial
    loops on a thread: what is tested here is the database side)."""
    env = {"DISCO_ADMIN_PASSWORD": "two servers, one database", "DISCO_RUNNER_LEASE_S": "2"}
    args = ("--view-port", "0", "--db", url, "--no-demo", "--no-loop-process")
    return ServeChild(cwd, free_ports(1)[0], *args, env=env)


class Pad:
    """A participant's gamepad on ``/input/{token}``: holds the brake until stopped."""

    def __init__(self, server: ServeChild, token: str) -> None:
        self.url = f"ws://127.0.0.1:{server.port}/input/{token}"
        self.stop = threading.Event()
        self.opened = threading.Event()
        self.thread = threading.Thread(target=self._send, daemon=True)
        self.thread.start()
        assert self.opened.wait(WAIT_S), "the input socket never opened"

    def _send(self) -> None:
        try:
            with connect(self.url) as ws:
                self.opened.set()
                seq = 0
                while not self.stop.is_set():
                    msg = {"seq": seq, "t": 1000.0 + seq, "axes": BRAKE, "buttons": []}
                    ws.send(json.dumps({**msg, "device": "gamepad"}))
                    seq += 1
                    time.sleep(0.02)
        except Exception:
            self.opened.set()  # the server went away: that is what the test does to it


def _start_trial(server: ServeChild, token: str) -> tuple[Pad, int]:
    p = f"{server.base}/p/{token}"
    assert httpx.post(f"{p}/consent", data={"agree": "yes"}).status_code in (200, 303)
    assert httpx.post(f"{p}/demographics", data={"age": ""}).status_code in (200, 303)
    assert httpx.post(f"{p}/instructions").status_code in (200, 303)
    pad = Pad(server, token)
    r = httpx.post(f"{p}/api/begin")
    assert r.status_code == 200, r.text
    deadline = time.monotonic() + WAIT_S
    while time.monotonic() < deadline:
        s = httpx.get(f"{p}/api/status").json()
        if s["run"] and s["run"]["phase"] == "running":
            return pad, int(s["trial_id"])
        assert not (s["run"] and s["run"]["phase"] == "error"), s
        time.sleep(0.05)
    raise AssertionError(f"the trial never ran on {server.base}: {s}")


def _lease_of(url_engine: Any, server: ServeChild) -> RunnerLease:
    with transaction(url_engine) as db:
        q = select(RunnerLease).where(RunnerLease.pid == server.proc.pid)
        return db.scalar(q.where(RunnerLease.kind == "server"))


def test_two_servers_share_a_study_and_one_recovers_the_others_trial(
    pg_cluster: Any, tmp_path: Path
) -> None:
    name, url = pg_cluster.new_database()
    engine = open_database(url)
    cfg = StudyConfig.parse(
        {
            "task": "intersection",
            "conditions": [{"label": "No Copilot"}],
            "trials_per_condition": 2,
            "time_limit_s": 60.0,
            "practice": {"duration_s": 0},
        }
    )
    study_id = create_study(engine, cfg)
    first, second = (add_participant(engine, study_id).token for _ in range(2))
    # The cluster trusts its socket, so a password in the URL is ignored, and must not be shown.
    served = url.replace("postgres@", "postgres:not-for-the-log@")
    a, b = _server(tmp_path / "a", served), _server(tmp_path / "b", served)
    pads: list[Pad] = []
    try:
        a.ready()
        b.ready()
        pad_a, on_a = _start_trial(a, first)
        pad_b, on_b = _start_trial(b, second)
        pads += [pad_a, pad_b]
        lease_a, lease_b = _lease_of(engine, a), _lease_of(engine, b)
        with transaction(engine) as db:
            running = {
                t.id: t.runner for t in db.scalars(select(Trial).where(Trial.status == "running"))
            }
        assert running == {on_a: lease_a.id, on_b: lease_b.id}  # each trial is one server's

        os.kill(b.proc.pid, signal.SIGKILL)
        b.proc.wait()
        pad_b.stop.set()
        deadline = time.monotonic() + WAIT_S
        while True:  # a's next lease renewals find b's process gone
            with transaction(engine) as db:
                crashed = db.get(Trial, on_b)
                if crashed.status != "running":
                    break
            assert time.monotonic() < deadline, "b's trial was never recovered:\n" + "\n".join(
                a.lines
            )
            time.sleep(0.1)
        with transaction(engine) as db:
            assert (crashed.status, crashed.abort_reason) == ("aborted", "server crash")
            rerun = db.scalar(select(Trial).where(Trial.retry_of_id == on_b))
            assert rerun is not None and rerun.status == "pending"
            assert (rerun.planned_index, rerun.attempt) == (crashed.planned_index, 1)
            event = db.scalar(
                select(Event).where(Event.kind == "recovered", Event.trial_id == on_b)
            )
            assert event.detail == {"runner": lease_b.id, "why": "process gone", "by": lease_a.id}
            assert db.get(Trial, on_a).status == "running"  # a's own trial goes on

        # b's participant comes back through the proxy, now to a: the re-run is next
        s = httpx.get(f"{a.base}/p/{second}/api/status").json()
        assert (s["state"], s["trial_id"]) == ("trial", rerun.id), s
        assert 'data-step="trial"' in httpx.get(f"{a.base}/p/{second}").text
    finally:
        for pad in pads:
            pad.stop.set()
        code = a.stop()
        b.stop()
    assert code == 0, "\n".join(a.lines)
    with transaction(engine) as db:
        assert db.get(RunnerLease, lease_a.id).stopped_at is not None  # a stopped cleanly
        assert db.get(RunnerLease, lease_b.id).stopped_at is None  # b never could
        stopped = db.get(Trial, on_a)
        assert (stopped.status, stopped.abort_reason) == ("aborted", "server stopped")
    engine.dispose()
    pg_cluster.drop_database(name)
    out = "\n".join(a.lines)
    assert re.search(r"database: postgresql\+psycopg://postgres:\*\*\*@", out), out
    assert "not-for-the-log" not in out
