"""Who owns a running trial, on SQLite and on a real PostgreSQL server: a trial belongs to the
lease of the process that started it; recovery takes the trials of runners that stopped, whose
lease expired (any host) or whose process is gone (this machine, a reused PID included) and
leaves the others'; a lease is renewed until it is released."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from datetime import timedelta

import pytest
from sqlalchemy import Engine, select

from core.settings import SettingsError, get_settings
from study.db import open_database, transaction
from study.models import Event, RunnerLease, Trial, utcnow
from study.session.flow import Flow
from study.session.owners import Lease, machine_id, process_start
from study.store import add_participant, create_study
from study.testing import quick_study

WAIT_S = 60.0


def _running_trial(engine: Engine, study_id: int, runner: str) -> int:
    flow = Flow(engine)
    sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    flow.consent(sid, True)
    flow.submit_demographics(sid, {})
    flow.acknowledge_instructions(sid)
    trial_id = flow.start(sid, flow.prepare(sid), runner=runner).trial_id
    assert trial_id is not None
    return trial_id


def _lease_row(engine: Engine, machine: str, pid: int, start: int | None, expires_s: float) -> str:
    """A lease as another process wrote it (another machine's, or one of this machine's)."""
    lease_id = os.urandom(8).hex()
    now = utcnow()
    with transaction(engine) as db:
        db.add(
            RunnerLease(
                id=lease_id,
                kind="server",
                host="elsewhere" if machine != machine_id() else socket.gethostname(),
                machine=machine,
                pid=pid,
                pid_start=start,
                started_at=now,
                renewed_at=now,
                expires_at=now + timedelta(seconds=expires_s),
            )
        )
    return lease_id


def test_a_trial_belongs_to_the_lease_that_started_it(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    lease = Lease(engine, "server").register()
    flow = Flow(engine, lease=lease)
    sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    flow.consent(sid, True)
    flow.submit_demographics(sid, {})
    flow.acknowledge_instructions(sid)
    trial_id = flow.start(sid, flow.prepare(sid)).trial_id
    with transaction(engine) as db:
        assert db.get(Trial, trial_id).runner == lease.id
        row = db.get(RunnerLease, lease.id)
        assert (row.kind, row.machine, row.pid) == ("server", machine_id(), os.getpid())
        assert row.pid_start == process_start(os.getpid()) and row.stopped_at is None
        assert row.expires_at > row.renewed_at
    assert flow.recover_interrupted() == []  # its own trial is never an orphan


def test_recovery_takes_the_trials_of_runners_that_are_gone_and_only_those(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    here = machine_id()
    child = subprocess.Popen([sys.executable, "-c", "input()"], stdin=subprocess.PIPE)
    child_start = process_start(child.pid)
    child.communicate(b"\n")  # it ran, then exited: its lease is left behind
    me = process_start(os.getpid())
    alive = Lease(engine, "server").register()  # this process, renewed: it runs its trials
    released = Lease(engine, "server").register()
    released.release()
    runners = {
        "alive": alive.id,
        "released": released.id,
        "expired elsewhere": _lease_row(engine, "other-machine", 1, None, -1.0),
        "valid elsewhere": _lease_row(engine, "other-machine", 1, None, 600.0),
        "dead here": _lease_row(engine, here, child.pid, child_start, 600.0),
        "pid reused here": _lease_row(engine, here, os.getpid(), (me or 0) - 1, 600.0),
        "host:pid dead": f"{socket.gethostname()}:{child.pid}",
        "host:pid elsewhere": "some-other-host:1",
    }
    trials = {name: _running_trial(engine, study_id, runner) for name, runner in runners.items()}
    recovered = Flow(engine).recover_interrupted()
    gone = {"released", "expired elsewhere", "dead here", "pid reused here", "host:pid dead"}
    assert sorted(recovered) == sorted(trials[n] for n in gone)
    with transaction(engine) as db:
        for name, trial_id in trials.items():
            t = db.get(Trial, trial_id)
            assert t.status == ("aborted" if name in gone else "running"), name
        why = {
            e.trial_id: e.detail["why"]
            for e in db.scalars(select(Event).where(Event.kind == "recovered"))
        }
    assert why == {
        trials["released"]: "runner stopped",
        trials["expired elsewhere"]: "lease expired",
        trials["dead here"]: "process gone",
        trials["pid reused here"]: "process gone",
        trials["host:pid dead"]: "process gone",
    }
    assert Flow(engine).recover_interrupted() == []  # idempotent


def test_a_lease_is_renewed_until_released(db_url: str) -> None:
    engine = open_database(db_url)
    lease = Lease(engine, "server", lease_s=1.0).register()
    with transaction(engine) as db:
        first = db.get(RunnerLease, lease.id).expires_at
    calls: list[int] = []
    lease.start(on_renew=lambda: calls.append(lease.renewals))
    deadline = time.monotonic() + WAIT_S
    while len(calls) < 2:
        assert time.monotonic() < deadline, "the lease was never renewed"
        time.sleep(0.05)
    with transaction(engine) as db:
        renewed = db.get(RunnerLease, lease.id)
        assert renewed.expires_at > first and renewed.stopped_at is None
    lease.release()
    assert lease._thread is not None and not lease._thread.is_alive()
    with transaction(engine) as db:
        row = db.get(RunnerLease, lease.id)
        assert row.stopped_at is not None and row.expires_at <= row.stopped_at


def test_the_lease_length_is_a_setting() -> None:
    assert get_settings({}).runner_lease_s == 15.0
    assert get_settings({"DISCO_RUNNER_LEASE_S": "4"}).runner_lease_s == 4.0
    with pytest.raises(SettingsError, match="DISCO_RUNNER_LEASE_S='0.5'"):
        get_settings({"DISCO_RUNNER_LEASE_S": "0.5"})
