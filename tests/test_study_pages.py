"""The session state machine: steps in order, resumable, experimenter actions, aborted trials
re-run at the end of their round, idempotent and validated answers, balancing."""

from __future__ import annotations

import os
from collections.abc import Callable
from typing import Any

import pytest
from sqlalchemy import Engine, func, select

from study.db import open_database, transaction
from study.errors import AnswerError, NotAwaitingError, NotFoundError, StateError
from study.models import (
    SESSION_STATES,
    DemographicAnswer,
    Event,
    Response,
    StudySession,
    Trajectory,
    Trial,
)
from study.questionnaires import ECE, TLX
from study.runner import ScriptedInput
from study.session.flow import Flow
from study.session.steps import STEP_NAMES, STEPS, step_after
from study.session.trials import run_next_trial
from study.store import add_participant, create_study
from study.testing import LineWorld, quick_study

ECE_OK = {"ease": 4, "control": 3, "effect": 5}
TLX_OK = {"mental_demand": 2, "physical_demand": 1, "effort": 3, "performance": 6, "frustration": 7}


def _engine(db_url: str) -> Engine:
    return open_database(db_url)


def _session(engine: Engine, pilot: bool = False, **overrides: Any) -> tuple[Flow, int, int]:
    overrides.setdefault("corruption", {"kind": "none"})
    study_id = create_study(engine, quick_study(**overrides))
    cred = add_participant(engine, study_id, is_pilot=pilot)
    flow = Flow(engine)
    return flow, flow.open_session(cred.participant_id).session_id, study_id


def _run(flow: Flow, session_id: int, action: tuple = (1.0, 0.0), **kw: Any):
    return run_next_trial(
        flow, session_id, ScriptedInput([list(action)]), env_factory=lambda t: LineWorld(), **kw
    )


def _to_trials(flow: Flow, sid: int) -> None:
    flow.consent(sid, True)
    if flow.view(sid).state == "demographics":
        flow.submit_demographics(sid, {})
    if flow.view(sid).state == "practice":
        flow.finish_practice(sid, actor="admin")
    flow.acknowledge_instructions(sid)


def _answer(flow: Flow, sid: int) -> None:
    v = flow.view(sid)
    assert v.state == "questionnaire" and v.trial is not None
    answers = {**(ECE_OK if ECE in v.trial.questionnaires else {})}
    answers |= TLX_OK if TLX in v.trial.questionnaires else {}
    assert flow.submit_answers(sid, v.trial.trial_id, answers)


def test_the_step_table_is_the_stored_state_set_and_skips_what_a_study_lacks() -> None:
    # The stored values: sessions in existing databases carry them, and migration 0001's CHECK.
    assert (
        STEP_NAMES
        == SESSION_STATES
        == (
            "consent",
            "demographics",
            "check",
            "practice",
            "instructions",
            "trial",
            "questionnaire",
            "done",
        )
    )
    assert [s.name for s in STEPS if s.per_trial] == ["trial", "questionnaire"]
    full = quick_study(practice={"duration_s": 5})
    bare = quick_study(demographics=[])
    assert [step_after(full, n) for n in ("consent", "demographics", "practice")] == [
        "demographics",
        "practice",  # the pre-study check is off by default
        "instructions",
    ]
    checked = quick_study(check={"enabled": True})
    assert step_after(checked, "demographics") == "check"
    assert step_after(checked, "check") == "instructions"
    assert step_after(bare, "consent") == "instructions"
    assert step_after(bare, "instructions") == "trial"
    assert step_after(bare, "questionnaire") == "done"


def test_steps_run_in_order_and_resume_after_reconnect(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine, practice={"duration_s": 1.5})
    assert flow.view(sid).state == "consent"
    flow.consent(sid, True)
    assert flow.view(sid).state == "demographics"
    assert flow.submit_demographics(sid, {"age": 22, "robotics_experience": "novice"})
    v = flow.view(sid)
    assert v.state == "practice" and v.practice_remaining_s == 1.5
    with pytest.raises(StateError, match="practice has 1.5 s left"):
        flow.finish_practice(sid)
    result = _run(flow, sid)  # a practice trial: 10 frames, 1.0 s
    assert result.metrics["time_s"] == pytest.approx(1.0)
    assert flow.view(sid).practice_remaining_s == pytest.approx(0.5)
    _run(flow, sid)
    flow.finish_practice(sid)
    assert flow.view(sid).state == "instructions"
    flow.acknowledge_instructions(sid)
    v = flow.view(sid)
    assert (v.state, v.position, v.n_trials) == ("trial", 0, 6)
    assert v.trial is not None and v.trial.status == "pending"
    _run(flow, sid)
    v = flow.view(sid)
    assert v.state == "questionnaire" and v.trial is not None
    assert v.trial.questionnaires == (ECE, TLX)
    assert [i.key for i in v.trial.items][:3] == ["ease", "control", "effect"]
    # A reconnect (a fresh process, a fresh engine) lands on the same step.
    again = Flow(_engine(db_url)).view(sid)
    assert (again.state, again.position, again.trial.trial_id) == (
        "questionnaire",
        0,
        v.trial.trial_id,
    )
    _answer(flow, sid)
    assert (flow.view(sid).state, flow.view(sid).position) == ("trial", 1)
    with transaction(engine) as db:
        practice = list(db.scalars(select(Trial).where(Trial.is_practice.is_(True))))
        assert len(practice) == 2 and all(t.status == "completed" for t in practice)
        assert all(db.get(Trajectory, t.id) is not None for t in practice)
        assert db.scalar(select(func.count()).select_from(DemographicAnswer)) == 3


def test_declining_consent_ends_the_session(db_url: str) -> None:
    flow, sid, _ = _session(_engine(db_url))
    v = flow.consent(sid, False)
    assert v.state == "done" and v.ended_early
    with pytest.raises(StateError, match="not consent"):
        flow.consent(sid, True)


def test_demographics_are_validated_and_idempotent(db_url: str) -> None:
    flow, sid, _ = _session(_engine(db_url))
    with pytest.raises(NotAwaitingError, match="not demographics"):
        flow.submit_demographics(sid, {"age": 30})
    flow.consent(sid, True)
    assert flow.consent(sid, True).state == "demographics"  # a double click is harmless
    with pytest.raises(AnswerError, match="age: 150 is outside"):
        flow.submit_demographics(sid, {"age": 150})
    assert flow.submit_demographics(sid, {"age": 30, "sex": "female"})
    assert not flow.submit_demographics(sid, {"age": "30", "sex": "female"})
    with pytest.raises(NotAwaitingError, match="different demographics"):
        flow.submit_demographics(sid, {"age": 31})


def test_answers_are_idempotent_validated_and_only_for_a_trial_awaiting_them(
    db_url: str,
) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine)
    _to_trials(flow, sid)
    first = flow.view(sid).trial
    assert first is not None
    with pytest.raises(NotAwaitingError, match=f"trial {first.trial_id} is pending"):
        flow.submit_answers(sid, first.trial_id, ECE_OK | TLX_OK)
    _run(flow, sid)
    with pytest.raises(AnswerError, match="control: 9 is outside the scale 1–5"):
        flow.submit_answers(sid, first.trial_id, ECE_OK | TLX_OK | {"control": 9})
    with pytest.raises(AnswerError, match="missing answers"):
        flow.submit_answers(sid, first.trial_id, ECE_OK)
    assert flow.view(sid).state == "questionnaire"  # nothing was stored
    assert flow.submit_answers(sid, first.trial_id, ECE_OK | TLX_OK)
    assert not flow.submit_answers(sid, first.trial_id, ECE_OK | TLX_OK)  # the same, again
    with pytest.raises(NotAwaitingError, match="already has different answers"):
        flow.submit_answers(sid, first.trial_id, ECE_OK | TLX_OK | {"ease": 1})
    with transaction(engine) as db:
        rows = list(db.scalars(select(Response).where(Response.trial_id == first.trial_id)))
    assert len(rows) == 8
    frustration = next(r for r in rows if r.item == "frustration")
    assert (frustration.value, frustration.anchor_low, frustration.reversed_anchors) == (
        7,
        "Very high",
        True,
    )
    assert (frustration.scale_min, frustration.scale_max, frustration.better) == (1, 7, "higher")
    second = flow.view(sid).trial
    assert second is not None and flow.view(sid).position == 1
    with pytest.raises(NotAwaitingError, match="is pending"):
        flow.submit_answers(sid, second.trial_id, ECE_OK | TLX_OK)
    other_flow, other_sid, _ = _session(engine)
    with pytest.raises(NotFoundError, match="does not belong"):
        other_flow.submit_answers(other_sid, first.trial_id, ECE_OK | TLX_OK)


def _positions(engine: Engine, sid: int) -> list[tuple[int, int, int, str]]:
    with transaction(engine) as db:
        q = (
            select(Trial.position, Trial.planned_index, Trial.attempt, Trial.status)
            .where(Trial.session_id == sid, Trial.is_practice.is_(False))
            .order_by(Trial.position)
        )
        return [tuple(r) for r in db.execute(q).all()]


def test_an_aborted_trial_is_rerun_at_the_end_of_its_round(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine)
    _to_trials(flow, sid)
    plan = flow.prepare(sid)
    plan = flow.start(sid, plan)
    with pytest.raises(NotAwaitingError, match="is running"):
        flow.submit_answers(sid, plan.trial_id, ECE_OK | TLX_OK)
    rerun = flow.abort_trial(plan.trial_id, "input device unplugged")
    assert rerun is not None
    # Round 0 was planned 0, 1, 2; the re-run of planned 0 goes after planned 2, before round 1.
    assert _positions(engine, sid) == [
        (0, 0, 0, "aborted"),
        (1, 1, 0, "pending"),
        (2, 2, 0, "pending"),
        (3, 0, 1, "pending"),
        (4, 3, 0, "pending"),
        (5, 4, 0, "pending"),
        (6, 5, 0, "pending"),
    ]
    v = flow.view(sid)
    assert (v.state, v.position, v.n_trials) == ("trial", 1, 7)
    with pytest.raises(NotAwaitingError, match=r"was aborted \(input device unplugged\)"):
        flow.submit_answers(sid, plan.trial_id, ECE_OK | TLX_OK)
    with pytest.raises(StateError, match="only a running trial"):
        flow.abort_trial(plan.trial_id, "again")
    with transaction(engine) as db:
        kinds = list(db.scalars(select(Event.kind).where(Event.session_id == sid)))
        assert "trial-aborted" in kinds and "rerun-scheduled" in kinds
        t = db.get(Trial, rerun)
        assert t is not None and t.retry_of_id == plan.trial_id and t.goal == plan.goal


def test_reruns_stop_after_max_attempts_and_can_be_switched_off(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine, max_attempts=2, trials_per_condition=1)
    _to_trials(flow, sid)
    for _ in range(2):  # planned 0 aborted twice: its first re-run is the last of round 0
        while flow.view(sid).trial.trial_id is not None and _current_planned(engine, sid) != 0:
            _run(flow, sid)
            _answer(flow, sid)
        plan = flow.start(sid, flow.prepare(sid))
        flow.abort_trial(plan.trial_id, "test")
    attempts = [(p, a, s) for _, p, a, s in _positions(engine, sid) if p == 0]
    assert attempts == [(0, 0, "aborted"), (0, 1, "aborted")]
    assert flow.view(sid).state == "done"
    flow2, sid2, _ = _session(engine, rerun_aborted="never")
    _to_trials(flow2, sid2)
    plan = flow2.start(sid2, flow2.prepare(sid2))
    assert flow2.abort_trial(plan.trial_id, "no re-runs") is None
    assert flow2.view(sid2).n_trials == 6


def _current_planned(engine: Engine, sid: int) -> int | None:
    with transaction(engine) as db:
        s = db.get(StudySession, sid)
        return db.scalar(
            select(Trial.planned_index).where(
                Trial.session_id == sid, Trial.position == s.position, Trial.is_practice.is_(False)
            )
        )


def test_pause_abort_and_end_early(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine)
    _to_trials(flow, sid)
    flow.pause(sid, reason="fixing the gamepad")
    with pytest.raises(StateError, match="paused"):
        flow.prepare(sid)
    flow.resume(sid)
    _run(flow, sid)
    _answer(flow, sid)
    plan = flow.start(sid, flow.prepare(sid))
    v = flow.end_session(sid, reason="participant withdrew")
    assert v.state == "done" and v.ended_early
    with transaction(engine) as db:
        t = db.get(Trial, plan.trial_id)
        assert t.status == "aborted" and t.abort_reason == "session ended: participant withdrew"
        assert db.scalar(select(func.count()).where(Trial.retry_of_id == t.id)) == 0
        kinds = list(db.scalars(select(Event.kind).where(Event.session_id == sid)))
    assert {"paused", "resumed", "session-ended", "trial-aborted"} <= set(kinds)
    with pytest.raises(StateError, match="already done"):
        flow.end_session(sid, reason="twice")


def test_a_late_result_after_the_experimenter_aborted_is_discarded(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine)
    _to_trials(flow, sid)
    aborted: list[int] = []

    def experimenter_aborts(frame: int, *_: Any) -> None:
        if frame == 3 and not aborted:
            with transaction(engine) as db:
                trial_id = db.scalar(select(Trial.id).where(Trial.status == "running"))
            aborted.append(trial_id)
            flow.abort_trial(trial_id, "experimenter", actor="admin")

    result = _run(flow, sid, on_frame=experimenter_aborts)
    assert result.status == "aborted" and result.abort_reason == "superseded"
    with transaction(engine) as db:
        t = db.get(Trial, aborted[0])
        assert t.status == "aborted" and t.abort_reason == "experimenter" and t.outcome is None


def test_recovery_aborts_trials_of_dead_processes_only(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(engine)
    _to_trials(flow, sid)
    host = __import__("socket").gethostname()
    dead = flow.start(sid, flow.prepare(sid), runner=f"{host}:{2**22 + 12345}")
    flow2, sid2, _ = _session(engine)
    _to_trials(flow2, sid2)
    alive = flow2.start(sid2, flow2.prepare(sid2), runner=f"{host}:{os.getppid()}")
    assert Flow(engine).recover_interrupted() == [dead.trial_id]
    with transaction(engine) as db:
        assert db.get(Trial, dead.trial_id).abort_reason == "server crash"
        assert db.get(Trial, alive.trial_id).status == "running"
        assert db.scalar(select(func.count()).where(Trial.retry_of_id == dead.trial_id)) == 1
    assert Flow(engine).recover_interrupted() == []  # idempotent


def _complete(flow: Flow, sid: int) -> None:
    _to_trials(flow, sid)
    while flow.view(sid).state != "done":
        if flow.view(sid).state == "trial":
            _run(flow, sid)
        else:
            _answer(flow, sid)


def test_balancing_counts_completed_non_pilot_sessions(db_url: str) -> None:
    engine = _engine(db_url)
    study_id = create_study(
        engine, quick_study(trials_per_condition=1, order_scheme="latin-square")
    )
    flow = Flow(engine)

    def new(pilot: bool = False) -> int:
        cred = add_participant(engine, study_id, is_pilot=pilot)
        return flow.open_session(cred.participant_id).session_id

    def index(sid: int) -> int:
        with transaction(engine) as db:
            return db.get(StudySession, sid).participant_index

    first, pilot = new(), new(pilot=True)
    assert index(first) == index(pilot) == 0
    _complete(flow, pilot)
    assert index(new()) == 0  # a completed pilot does not count
    _complete(flow, first)
    ended = new()
    assert index(ended) == 1
    flow.end_session(ended, "no-show")
    assert index(new()) == 1  # nor does a session that ended early


def test_the_sequence_is_stored_and_reproducible(new_db_url: Callable[[], str]) -> None:
    sequences = []
    for _ in ("a", "b"):
        engine = open_database(new_db_url())
        study_id = create_study(engine, quick_study(seed=99))
        cred = add_participant(engine, study_id, code="P007")
        sid = Flow(engine).open_session(cred.participant_id).session_id
        with transaction(engine) as db:
            q = select(Trial.condition_id, Trial.goal, Trial.seed, Trial.round).where(
                Trial.session_id == sid
            )
            sequences.append([tuple(r) for r in db.execute(q.order_by(Trial.position))])
    assert sequences[0] == sequences[1] and len(sequences[0]) == 6


def test_nasa_tlx_every_block_and_no_questionnaire(db_url: str) -> None:
    engine = _engine(db_url)
    flow, sid, _ = _session(
        engine, order_scheme="blocked", questionnaires={"nasa_tlx": "every-block"}
    )
    _to_trials(flow, sid)
    due = []
    while flow.view(sid).state != "done":
        _run(flow, sid)
        due.append(flow.view(sid).trial.questionnaires)
        _answer(flow, sid)
    assert due == [(ECE,), (ECE, TLX)] * 3
    flow2, sid2, _ = _session(
        engine, questionnaires={"ease_control_effect": "never", "nasa_tlx": "never"}
    )
    _to_trials(flow2, sid2)
    _run(flow2, sid2)
    assert (flow2.view(sid2).state, flow2.view(sid2).position) == ("trial", 1)


def test_steps_out_of_order_are_refused(db_url: str) -> None:
    flow, sid, _ = _session(_engine(db_url))
    with pytest.raises(StateError, match="step 'consent'; no trial to run"):
        flow.prepare(sid)
    with pytest.raises(StateError, match="not instructions"):
        flow.acknowledge_instructions(sid)
    with pytest.raises(NotFoundError, match="no session with id 999"):
        flow.view(999)
