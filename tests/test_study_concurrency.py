"""Several servers on one database, on SQLite and on a real PostgreSQL server: participants
numbered, sessions created and balanced, trials started, finished and recovered by concurrent
writers exactly as one writer would (SQLite serializes writers with ``BEGIN IMMEDIATE``;
PostgreSQL's READ COMMITTED needs the flow's row locks: see :mod:`study.session.flow`)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

from sqlalchemy import Engine, func, select, text

from study.db import open_database, transaction
from study.errors import StateError
from study.models import Participant, StudySession, Trial
from study.order import plan_sequence
from study.runner import ScriptedInput
from study.session.flow import Flow
from study.session.owners import Lease
from study.session.trials import run_next_trial
from study.store import add_participant, create_study, get_study, study_config
from study.testing import LineWorld, quick_study

WAIT_S = 60.0


def _at_once(n: int, work: Callable[[int], Any]) -> list[Any]:
    """Run ``work(0..n-1)`` on ``n`` threads released together; their results (or exceptions)."""
    barrier = threading.Barrier(n)
    out: list[Any] = [None] * n

    def run(i: int) -> None:
        barrier.wait()
        try:
            out[i] = work(i)
        except Exception as exc:  # the caller's assertion names it
            out[i] = exc

    threads = [threading.Thread(target=run, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(WAIT_S)
    assert not any(t.is_alive() for t in threads), "a writer never finished"
    return out


def _errors(results: list[Any]) -> list[Exception]:
    return [r for r in results if isinstance(r, Exception)]


def _to_trials(flow: Flow, sid: int) -> None:
    flow.consent(sid, True)
    flow.submit_demographics(sid, {})
    flow.acknowledge_instructions(sid)


def _run(flow: Flow, sid: int, **kw: Any) -> Any:
    source = ScriptedInput([[1.0, 0.0]])
    return run_next_trial(flow, sid, source, env_factory=lambda t: LineWorld(), **kw)


def _done_sessions(engine: Engine) -> int:
    with transaction(engine) as db:
        q = select(func.count()).select_from(StudySession).where(StudySession.state == "done")
        return int(db.scalar(q) or 0)


def test_participants_added_at_once_are_numbered_without_gaps_or_repeats(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    results = _at_once(8, lambda i: add_participant(engine, study_id).code)
    assert _errors(results) == []
    assert sorted(results) == [f"P{i:03d}" for i in range(1, 9)]


def test_one_participant_opened_at_once_gets_one_session(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    pid = add_participant(engine, study_id).participant_id
    results = _at_once(6, lambda i: Flow(engine).open_session(pid).session_id)  # six servers
    assert _errors(results) == [] and len(set(results)) == 1
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(StudySession)) == 1
        assert db.scalar(select(func.count()).select_from(Trial)) == 6


def test_sessions_created_while_others_finish_are_balanced(db_url: str) -> None:
    cfg = quick_study(
        trials_per_condition=1,
        order_scheme="latin-square",
        corruption={"kind": "none"},
        questionnaires={"ease_control_effect": "never", "nasa_tlx": "never"},
        demographics=[],
    )
    engine = open_database(db_url)
    study_id = create_study(engine, cfg)

    def participant(i: int) -> tuple[int, int, int, int]:
        flow = Flow(engine)  # a server of its own
        cred = add_participant(engine, study_id)
        before = _done_sessions(engine)
        sid = flow.open_session(cred.participant_id).session_id
        after = _done_sessions(engine)
        flow.consent(sid, True)
        flow.acknowledge_instructions(sid)
        while flow.view(sid).state != "done":
            _run(flow, sid)
        return sid, before, after, i

    results = _at_once(4, participant)
    assert _errors(results) == []
    with transaction(engine) as db:
        goals = study_config(get_study(db, study_id)).goals
        for sid, before, after, _ in results:
            s = db.get(StudySession, sid)
            code = db.get(Participant, s.participant_id).code
            # The balancing slot counts the sessions done when this one was created ...
            assert before <= s.participant_index <= after
            # ... and the stored sequence is exactly the plan of that slot.
            q = select(Trial).where(Trial.session_id == sid).order_by(Trial.position)
            stored = [(t.condition.index, t.goal, t.round) for t in db.scalars(q)]
            plan = plan_sequence(
                "latin-square", 3, goals, 1, s.order_seed, participant_index=s.participant_index
            )
            assert stored == [(p.condition, p.goal, p.round) for p in plan], code
    assert _done_sessions(engine) == 4


def test_two_servers_starting_one_trial_at_once_start_it_once(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study(corruption={"kind": "none"}))
    pid = add_participant(engine, study_id).participant_id
    servers = [Flow(engine, lease=Lease(engine, "server").register()) for _ in range(2)]
    sid = servers[0].open_session(pid).session_id
    _to_trials(servers[0], sid)
    plans = [f.prepare(sid) for f in servers]
    results = _at_once(2, lambda i: servers[i].start(sid, plans[i]))
    errors = _errors(results)
    assert len(errors) == 1 and isinstance(errors[0], StateError), results
    winner = next(i for i, r in enumerate(results) if not isinstance(r, Exception))
    with transaction(engine) as db:
        running = list(db.scalars(select(Trial).where(Trial.status == "running")))
        assert [t.runner for t in running] == [servers[winner].lease.id]


def test_two_servers_recovering_at_once_record_each_trial_once(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study(corruption={"kind": "none"}))
    flow = Flow(engine)
    dead = Lease(engine, "server").register()
    dead.release()  # a server that is gone: its running trials are orphans
    crashed = []
    for _ in range(6):
        sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
        _to_trials(flow, sid)
        crashed.append(flow.start(sid, flow.prepare(sid), runner=dead.id).trial_id)
    results = _at_once(3, lambda i: Flow(engine).recover_interrupted())
    assert _errors(results) == []
    assert sorted(t for r in results for t in r) == sorted(crashed)  # each recovered once
    with transaction(engine) as db:
        for trial_id in crashed:
            t = db.get(Trial, trial_id)
            assert (t.status, t.abort_reason) == ("aborted", "server crash")
            reruns = db.scalar(select(func.count()).where(Trial.retry_of_id == trial_id))
            assert reruns == 1


def test_a_result_that_waited_for_the_session_sees_an_abort_committed_meanwhile(
    pg_cluster: Any,
) -> None:
    """PostgreSQL: the trial is read again once its session is locked, so an abort another
    server committed while this one waited for the lock stands (the result is discarded)."""
    name, url = pg_cluster.new_database()
    try:
        engine = open_database(url)
        study_id = create_study(engine, quick_study(corruption={"kind": "none"}))
        flow = Flow(engine)
        sid = flow.open_session(add_participant(engine, study_id).participant_id).session_id
        _to_trials(flow, sid)
        locked, failures = threading.Event(), []

        def other_server() -> None:
            """Locks the session, waits until the result is waiting for it, aborts the trial."""
            try:
                with engine.connect() as conn:
                    conn.execute(
                        text("SELECT id FROM study_session WHERE id = :s FOR UPDATE"), {"s": sid}
                    )
                    locked.set()
                    waiting = text("SELECT count(*) FROM pg_locks WHERE NOT granted")
                    deadline = time.monotonic() + WAIT_S
                    while conn.execute(waiting).scalar() == 0:
                        assert time.monotonic() < deadline, "the result never waited"
                        time.sleep(0.02)
                    conn.execute(
                        text(
                            "UPDATE trial SET status = 'aborted', abort_reason = 'experimenter' "
                            "WHERE session_id = :s AND status = 'running'"
                        ),
                        {"s": sid},
                    )
                    conn.commit()
            except Exception as exc:
                failures.append(exc)
                locked.set()

        helper = threading.Thread(target=other_server)

        def at_frame(frame: int, *_: Any) -> None:
            if frame == 3 and not helper.is_alive() and not locked.is_set():
                helper.start()
                locked.wait(WAIT_S)

        result = _run(flow, sid, on_frame=at_frame)
        helper.join(WAIT_S)
        assert failures == []
        assert (result.status, result.abort_reason) == ("aborted", "superseded")
        with transaction(engine) as db:
            t = db.scalar(select(Trial).where(Trial.session_id == sid, Trial.position == 0))
            assert (t.status, t.abort_reason, t.outcome) == ("aborted", "experimenter", None)
        engine.dispose()
    finally:
        pg_cluster.drop_database(name)
