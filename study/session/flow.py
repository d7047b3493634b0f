"""The session state machine: what a participant does, in the order of
:data:`study.session.steps.STEPS`, stored server-side.

Every step is one database transaction, and the step and the position (the index of the current
main trial) live in the ``study_session`` row, so a reconnecting participant resumes exactly
where they were. Steps that have nothing to ask are skipped (an empty demographics form, a
practice period of 0 s, a trial with no questionnaire due).

* The whole trial sequence is planned (:mod:`study.order`) and stored when the session is
  created; the balancing slot ``participant_index`` counts completed, non-pilot sessions
  (of participants who have not withdrawn: their data is in no analysis).
* A trial is *prepared* (its :class:`~study.runner.TrialPlan`, nothing written), *started*
  (``running``, with the lease id of the process that runs it: :mod:`study.session.owners`),
  then either *completed* — outcome, metrics and
  trajectory in one transaction, session moved to its questionnaire — or *aborted* with a reason
  (experimenter, disconnect, error, or a crash found on restart by
  :meth:`Flow.recover_interrupted`).
  An aborted main trial gets one re-run, inserted at the end of its round by default
  (``rerun_aborted``), up to ``max_attempts`` attempts: never lost, never duplicated (the re-run
  points at the trial it replaces, and that link is unique).
* Answers are validated against the trial's due instruments; submitting the same answers twice
  stores them once; anything for a trial that is not awaiting answers is rejected with why.
* The experimenter can pause (no new trial starts until resumed), abort the running trial, skip
  practice, and end a session early. Every such action goes to the event log.
* Practice trials run under the practice condition, are stored with ``is_practice`` and have no
  questionnaire; practice ends once their simulated time reaches ``practice.duration_s``.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import replace
from typing import Any

import numpy as np
from sqlalchemy import Engine, func, select, update
from sqlalchemy.orm import Session

from analysis.columns import NETWORK_COLUMNS
from study.config import ConditionConfig, StudyConfig
from study.db import read_transaction, transaction
from study.errors import NotAwaitingError, NotFoundError, StateError, WithdrawnError
from study.models import (
    Condition,
    DemographicAnswer,
    Event,
    Participant,
    Response,
    RunnerLease,
    Study,
    StudySession,
    Trajectory,
    Trial,
    utcnow,
)
from study.order import plan_sequence
from study.questionnaires import ECE, ITEMS_BY_KEY, TLX, check_answers, check_demographics
from study.registry import engine_checkpoint_roots
from study.runner import TrialPlan, TrialResult
from study.session.check import (
    SCREEN_OUT_PREFIX,
    CheckNetwork,
    CheckOutcome,
    CheckReport,
    Failure,
    attempt_record,
    evaluate,
    screen_out_reason,
)
from study.session.owners import Lease, database_now, orphan_reason, runner_id
from study.session.seeds import derive_order_seed, main_trial_seed, practice_trial_seed
from study.session.steps import (
    CHECK,
    CONSENT,
    DEMOGRAPHICS,
    DONE,
    INSTRUCTIONS,
    PRACTICE,
    QUESTIONNAIRE,
    TRIAL,
    step_after,
)
from study.session.views import SessionView, TrialView, item_views
from study.store import get_study
from study.trajectory import ENCODING


def _jsonable(value: Any) -> Any:
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    return value


def _opt_bool(value: Any) -> bool | None:
    return None if value is None else bool(value)


def _opt_int(value: Any) -> int | None:
    return None if value is None else int(value)


def _store_network(t: Trial, result: TrialResult | None) -> None:
    """The trial's network-quality columns from ``result.extra["network"]`` (the web layer's
    measurement of the input channel, :mod:`app.input.network`), when it has one."""
    net = (result.extra or {}).get("network") if result is not None else None
    if not net:
        return
    for name in NETWORK_COLUMNS:
        value = net.get(name)
        setattr(t, name, _opt_int(value) if name == "input_late_frames" else value)


CONSENT_DECLINED = "consent declined"
"""The ``end_reason`` of a session whose participant did not agree to the consent text."""


# --- the flow ------------------------------------------------------------------------------


class Flow:
    """The state machine over one database, in the order of :data:`~study.session.steps.STEPS`.

    Methods are thread-safe and safe across processes and servers sharing the database: each is
    one transaction that first locks the row it changes — the study row to add a participant or
    a session, else the session row — and reads everything it decides on after that lock
    (PostgreSQL: ``SELECT … FOR [NO KEY] UPDATE``; SQLite's ``BEGIN IMMEDIATE`` serializes the
    writers anyway).

    ``lease``: this process's :class:`~study.session.owners.Lease`; the trials it starts are its
    (without one they are this ``host:pid``'s).
    """

    def __init__(self, engine: Engine, lease: Lease | None = None) -> None:
        self.engine = engine
        self.lease = lease
        self._configs: dict[int, StudyConfig] = {}

    @property
    def runner_id(self) -> str:
        """What the trials this flow starts store as their runner."""
        return self.lease.id if self.lease is not None else runner_id()

    # -- helpers ------------------------------------------------------------------------

    def _config(self, db: Session, study_id: int) -> StudyConfig:
        if study_id not in self._configs:
            study = db.get(Study, study_id)
            if study is None:
                raise NotFoundError(f"no study with id {study_id}")
            self._configs[study_id] = StudyConfig.model_validate(study.config)
        return self._configs[study_id]

    def _session(self, db: Session, session_id: int) -> StudySession:
        """The session row, locked for this transaction (read fresh, after the lock)."""
        s = db.scalar(
            select(StudySession)
            .where(StudySession.id == session_id)
            .with_for_update()
            .execution_options(populate_existing=True)
        )
        if s is None:
            raise NotFoundError(f"no session with id {session_id}")
        return s

    def _locked_trial(self, db: Session, trial_id: int) -> tuple[StudySession, Trial]:
        """A trial and its session, the session locked and the trial read after the lock (so
        a change another process committed meanwhile, e.g. an abort, is seen)."""
        t = self._trial(db, trial_id)
        s = self._session(db, t.session_id)
        db.refresh(t)
        return s, t

    def _trial(self, db: Session, trial_id: int) -> Trial:
        t = db.get(Trial, trial_id)
        if t is None:
            raise NotFoundError(f"no trial with id {trial_id}")
        return t

    def _current(self, db: Session, s: StudySession) -> Trial | None:
        return db.scalar(
            select(Trial).where(
                Trial.session_id == s.id, Trial.is_practice.is_(False), Trial.position == s.position
            )
        )

    def _n_main(self, db: Session, s: StudySession) -> int:
        q = select(func.count()).where(Trial.session_id == s.id, Trial.is_practice.is_(False))
        return int(db.scalar(q) or 0)

    def _event(
        self,
        db: Session,
        s: StudySession,
        kind: str,
        actor: str,
        trial: Trial | None = None,
        **detail: Any,
    ) -> None:
        db.add(
            Event(
                study_id=s.study_id,
                session_id=s.id,
                trial_id=trial.id if trial is not None else None,
                actor=actor,
                kind=kind,
                detail=_jsonable(detail),
            )
        )

    def _to_trial_or_done(self, db: Session, s: StudySession) -> None:
        """The trial loop: the main trial at ``s.position``, or done when none is left."""
        if s.position >= self._n_main(db, s):
            s.state, s.completed_at = DONE, utcnow()
        else:
            s.state = TRIAL

    def _advance(self, db: Session, s: StudySession) -> None:
        """Move past the current main trial: the next one, or done."""
        s.position += 1
        self._to_trial_or_done(db, s)

    # -- sessions -----------------------------------------------------------------------

    def open_session(self, participant_id: int, order_seed: int | None = None) -> SessionView:
        """The participant's session, created (with its fixed trial sequence) on first open."""
        with transaction(self.engine) as db:
            p = db.get(Participant, participant_id)
            if p is None:
                raise NotFoundError(f"no participant with id {participant_id}")
            if p.withdrawn_at is not None:
                raise WithdrawnError(f"participant {p.code} has withdrawn from the study")
            # The study row's lock makes session creation one at a time per study: the
            # participant's session exists once, and the balancing count below is exact.
            study = get_study(db, p.study_id, lock=True)
            existing = db.scalar(
                select(StudySession.id).where(StudySession.participant_id == participant_id)
            )
            if existing is not None:
                return self._view(db, existing)
            cfg = self._config(db, study.id)
            completed = db.scalar(
                select(func.count())
                .select_from(StudySession)
                .join(Participant, Participant.id == StudySession.participant_id)
                .where(
                    StudySession.study_id == study.id,
                    StudySession.state == DONE,
                    StudySession.ended_early.is_(False),
                    Participant.is_pilot.is_(False),
                    Participant.withdrawn_at.is_(None),  # their data is in no analysis
                )
            )
            index = int(completed or 0)
            seed = derive_order_seed(study.seed, p.code) if order_seed is None else order_seed
            goals = tuple(cfg.goals or ())
            plan = plan_sequence(
                cfg.order_scheme,
                len(cfg.conditions),
                goals,
                cfg.trials_per_condition,
                seed,
                participant_index=index,
            )
            cond_ids = dict(
                db.execute(
                    select(Condition.index, Condition.id).where(
                        Condition.study_id == study.id, Condition.is_practice.is_(False)
                    )
                ).all()
            )
            s = StudySession(
                study_id=study.id,
                participant_id=p.id,
                order_seed=int(seed),
                participant_index=index,
                state=CONSENT,
                position=0,
                paused=False,
                ended_early=False,
                practice_s=0.0,
            )
            db.add(s)
            db.flush()
            for pt in plan:
                db.add(
                    Trial(
                        session_id=s.id,
                        condition_id=cond_ids[pt.condition],
                        is_practice=False,
                        planned_index=pt.index,
                        attempt=0,
                        position=pt.index,
                        round=pt.round,
                        repetition=pt.repetition,
                        task=study.task,
                        goal=pt.goal,
                        seed=main_trial_seed(seed, pt.index, 0),
                        status="pending",
                        questionnaires=[],
                    )
                )
            self._event(
                db,
                s,
                "session-created",
                "system",
                order_seed=int(seed),
                participant_index=index,
                scheme=cfg.order_scheme,
            )
            db.flush()
            return self._view(db, s.id)

    def view(self, session_id: int) -> SessionView:
        """The session's current step (what a reconnecting page renders; a read: no lock)."""
        with read_transaction(self.engine) as db:
            return self._view(db, session_id)

    def _view(self, db: Session, session_id: int) -> SessionView:
        s = db.get(StudySession, session_id)
        if s is None:
            raise NotFoundError(f"no session with id {session_id}")
        cfg = self._config(db, s.study_id)
        p = db.get(Participant, s.participant_id)
        assert p is not None
        trial_view = None
        if s.state in (TRIAL, QUESTIONNAIRE):
            t = self._current(db, s)
            if t is not None:
                due = list(t.questionnaires or []) if s.state == QUESTIONNAIRE else []
                trial_view = TrialView(
                    t.id, t.position, t.round, t.goal, t.status, False, tuple(due), item_views(due)
                )
        elif s.state == PRACTICE:
            t = db.scalar(
                select(Trial).where(
                    Trial.session_id == s.id, Trial.is_practice.is_(True), Trial.status == "running"
                )
            )
            if t is not None:
                trial_view = TrialView(t.id, None, None, t.goal, t.status, True)
        return SessionView(
            session_id=s.id,
            study_id=s.study_id,
            participant=p.code,
            is_pilot=p.is_pilot,
            state=s.state,
            paused=s.paused,
            ended_early=s.ended_early,
            end_reason=s.end_reason,
            position=s.position,
            n_trials=self._n_main(db, s),
            trial=trial_view,
            practice_s=s.practice_s,
            practice_remaining_s=max(0.0, cfg.practice.duration_s - s.practice_s),
            demographics=tuple(cfg.demographics),
            consent_text=cfg.consent.text,
            instructions=cfg.instructions,
        )

    # -- consent, demographics, instructions --------------------------------------------

    def consent(self, session_id: int, agree: bool, actor: str = "participant") -> SessionView:
        """Record consent (or its refusal, which ends the session)."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            cfg = self._config(db, s.study_id)
            if s.state != CONSENT:
                if agree and s.consented_at is not None:
                    return self._view(db, s.id)  # a repeated click
                raise StateError(f"session {s.id} is at step {s.state!r}, not consent")
            if agree:
                s.consented_at = utcnow()
                s.consent_version = cfg.consent.version
                s.state = step_after(cfg, CONSENT)
                self._event(db, s, "consented", actor, version=cfg.consent.version)
            else:
                s.state, s.ended_early, s.completed_at = DONE, True, utcnow()
                s.end_reason = CONSENT_DECLINED
                self._event(db, s, "consent-declined", actor)
            return self._view(db, s.id)

    def submit_demographics(
        self,
        session_id: int,
        answers: Mapping[str, object],
        synthetic: bool = False,
        actor: str = "participant",
    ) -> bool:
        """Store the demographics page; returns False when it repeats what is stored."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            cfg = self._config(db, s.study_id)
            checked = check_demographics(cfg.demographics, answers)
            stored = {
                r.item: r.value
                for r in db.scalars(
                    select(DemographicAnswer).where(DemographicAnswer.session_id == s.id)
                )
            }
            if stored:
                if stored == checked:
                    return False
                raise NotAwaitingError(
                    f"session {s.id} already has different demographics; they cannot be changed"
                )
            if s.state != DEMOGRAPHICS:
                raise NotAwaitingError(f"session {s.id} is at step {s.state!r}, not demographics")
            for item, value in checked.items():
                db.add(
                    DemographicAnswer(session_id=s.id, item=item, value=value, synthetic=synthetic)
                )
            s.state = step_after(cfg, DEMOGRAPHICS)
            return True

    def submit_check(
        self,
        session_id: int,
        report: CheckReport,
        network: CheckNetwork,
        synthetic: bool = False,
        actor: str = "participant",
    ) -> CheckOutcome:
        """One attempt of the pre-study check: the study's thresholds applied here
        (:func:`study.session.check.evaluate`), the attempt stored in ``check_result`` and the
        event log. A pass moves on; a failure stays for another attempt, or — with
        ``on_failure = "screen-out"`` or the attempts used up — ends the session with reason
        ``screened out: pre-study check failed (<codes>)``. Raises
        :class:`~study.errors.NotAwaitingError` when the session is not at the check."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            cfg = self._config(db, s.study_id)
            if s.state != CHECK:
                raise NotAwaitingError(f"session {s.id} is at step {s.state!r}, not the check")
            attempts = list(dict(s.check_result or {}).get("attempts", []))
            limit = cfg.check.max_attempts
            if len(attempts) >= limit:
                # used up by an earlier attempt whose screen-out did not commit: end it now
                failures = [Failure(code, "") for code in attempts[-1]["failures"]]
                passed, screen_out = False, True
            else:
                failures = evaluate(cfg.check, report, network)
                record = attempt_record(report, network, failures, utcnow().isoformat(), synthetic)
                attempts.append(record)
                s.check_result = {"passed": not failures, "attempts": attempts}
                kind = "check-failed" if failures else "check-passed"
                self._event(db, s, kind, actor, attempt=len(attempts), **record)
                passed = not failures
                if passed:
                    s.state = step_after(cfg, CHECK)
                repeat = cfg.check.on_failure == "retry" and len(attempts) < limit
                screen_out = not passed and not repeat
            state, left = s.state, max(0, limit - len(attempts))
        if screen_out:
            try:
                state = self.end_session(session_id, screen_out_reason(failures), actor).state
            except StateError:  # ended meanwhile (the experimenter): that end stands
                state = self.view(session_id).state
        return CheckOutcome(passed, tuple(failures), len(attempts), left, screen_out, state)

    def check_status(self, session_id: int) -> dict[str, Any]:
        """The stored check (``check_result``: ``passed``, ``attempts``) with the study's
        ``max_attempts`` (what the check page shows); ``{}`` stored becomes no attempts."""
        with read_transaction(self.engine) as db:
            s = db.get(StudySession, session_id)
            if s is None:
                raise NotFoundError(f"no session with id {session_id}")
            cfg = self._config(db, s.study_id)
            stored = dict(s.check_result or {})
            attempts = list(stored.get("attempts", []))
            return {
                "passed": bool(stored.get("passed", False)),
                "attempts": attempts,
                "max_attempts": cfg.check.max_attempts,
                "attempts_left": max(0, cfg.check.max_attempts - len(attempts)),
                "screened_out": (s.end_reason or "").startswith(SCREEN_OUT_PREFIX),
            }

    def acknowledge_instructions(self, session_id: int, actor: str = "participant") -> SessionView:
        """The participant has read the instructions: the trials begin."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            if s.state != INSTRUCTIONS:
                raise StateError(f"session {s.id} is at step {s.state!r}, not instructions")
            self._to_trial_or_done(db, s)  # position 0: the first trial
            return self._view(db, s.id)

    def finish_practice(self, session_id: int, actor: str = "participant") -> SessionView:
        """End practice: the participant once its time is used up, the experimenter any time."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            cfg = self._config(db, s.study_id)
            if s.state != PRACTICE:
                raise StateError(f"session {s.id} is at step {s.state!r}, not practice")
            running = db.scalar(
                select(Trial.id).where(
                    Trial.session_id == s.id, Trial.is_practice.is_(True), Trial.status == "running"
                )
            )
            if running is not None:
                raise StateError(f"practice trial {running} is still running")
            left = cfg.practice.duration_s - s.practice_s
            if left > 0 and actor != "admin":
                raise StateError(f"practice has {left:.1f} s left")
            if left > 0:
                self._event(db, s, "practice-skipped", actor, remaining_s=left)
            s.state = step_after(cfg, PRACTICE)
            return self._view(db, s.id)

    # -- trials -------------------------------------------------------------------------

    def _plan_for(
        self,
        db: Session,
        s: StudySession,
        trial_id: int | None,
        goal: str,
        seed: int,
        cond: ConditionConfig,
        is_practice: bool,
    ) -> TrialPlan:
        cfg = self._config(db, s.study_id)
        study = db.get(Study, s.study_id)
        assert study is not None
        return TrialPlan(
            trial_id=trial_id,
            task=study.task,
            goal=goal,
            seed=seed,
            condition=cond,
            corruption=cfg.corruption.runtime(),
            time_limit_s=float(cfg.time_limit_s or study.task_facts["time_limit_s"]),
            control_dt=float(study.task_facts["control_dt"]),
            is_practice=is_practice,
            checkpoint_roots=engine_checkpoint_roots(self.engine),
            view=cfg.view,
        )

    def prepare(self, session_id: int) -> TrialPlan:
        """The plan of the trial to run next (practice or main); writes nothing."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            cfg = self._config(db, s.study_id)
            if s.paused:
                raise StateError(f"session {s.id} is paused")
            if s.state == PRACTICE:
                k = int(
                    db.scalar(
                        select(func.count()).where(
                            Trial.session_id == s.id, Trial.is_practice.is_(True)
                        )
                    )
                    or 0
                )
                goals = tuple(cfg.goals or ())
                goal = goals[(k + s.order_seed) % len(goals)]
                seed = practice_trial_seed(s.order_seed, k)
                return self._plan_for(db, s, None, goal, seed, cfg.practice.condition, True)
            if s.state != TRIAL:
                raise StateError(f"session {s.id} is at step {s.state!r}; no trial to run")
            t = self._current(db, s)
            if t is None:
                raise StateError(f"session {s.id} has no trial at position {s.position}")
            if t.status != "pending":
                raise StateError(f"trial {t.id} is {t.status}, not pending")
            cond = ConditionConfig.model_validate(t.condition.params)
            return self._plan_for(db, s, t.id, t.goal, t.seed, cond, False)

    def start(self, session_id: int, plan: TrialPlan, runner: str | None = None) -> TrialPlan:
        """Mark the prepared trial ``running`` (practice trials are created here)."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            if s.paused:
                raise StateError(f"session {s.id} is paused")
            owner = runner or self.runner_id
            if plan.is_practice:
                if s.state != PRACTICE:
                    raise StateError(f"session {s.id} is at step {s.state!r}, not practice")
                running = db.scalar(
                    select(Trial.id).where(
                        Trial.session_id == s.id,
                        Trial.is_practice.is_(True),
                        Trial.status == "running",
                    )
                )
                if running is not None:
                    raise StateError(f"practice trial {running} is already running")
                cond_id = db.scalar(
                    select(Condition.id).where(
                        Condition.study_id == s.study_id, Condition.is_practice.is_(True)
                    )
                )
                t = Trial(
                    session_id=s.id,
                    condition_id=cond_id,
                    is_practice=True,
                    attempt=0,
                    task=plan.task,
                    goal=plan.goal,
                    seed=plan.seed,
                    status="running",
                    runner=owner,
                    started_at=utcnow(),
                    questionnaires=[],
                )
                db.add(t)
                db.flush()
                return replace(plan, trial_id=t.id)
            t = self._current(db, s)
            if s.state != TRIAL or t is None or t.id != plan.trial_id:
                raise StateError(f"trial {plan.trial_id} is not the session's current trial")
            if t.status != "pending":
                raise StateError(f"trial {t.id} is {t.status}, not pending")
            t.status, t.runner, t.started_at = "running", owner, utcnow()
            return plan

    def complete_trial(self, trial_id: int, result: TrialResult) -> SessionView:
        """Commit a finished trial — outcome, metrics, frames — and move to its questionnaire."""
        if result.status != "completed":
            raise StateError(f"result of trial {trial_id} is {result.status}, not completed")
        with transaction(self.engine) as db:
            s, t = self._locked_trial(db, trial_id)
            if t.status != "running":
                raise StateError(f"trial {t.id} is {t.status}, not running; result discarded")
            m = _jsonable(result.metrics)
            t.status, t.ended_at = "completed", utcnow()
            t.outcome = result.outcome
            t.time_s = None if m.get("time_s") is None else float(m["time_s"])
            t.collisions = _opt_int(m.get("collisions"))
            t.correct_drawer = _opt_bool(m.get("correct_drawer"))
            t.correct_object = _opt_bool(m.get("correct_object"))
            t.reached_goal = m.get("reached_goal")
            t.n_frames, t.stutters, t.metrics = result.n_frames, result.stutters, m
            _store_network(t, result)
            db.add(
                Trajectory(
                    trial_id=t.id,
                    encoding=ENCODING,
                    n_frames=result.n_frames,
                    data=result.frames.encode(),
                )
            )
            if t.is_practice:
                s.practice_s += float(t.time_s or 0.0)
                return self._view(db, s.id)
            cfg = self._config(db, s.study_id)
            due = self._due(db, s, t, cfg)
            t.questionnaires = due
            if due:
                s.state = QUESTIONNAIRE
            else:
                self._advance(db, s)
            return self._view(db, s.id)

    def _due(self, db: Session, s: StudySession, t: Trial, cfg: StudyConfig) -> list[str]:
        due = []
        if cfg.questionnaires.ease_control_effect == "every-trial":
            due.append(ECE)
        tlx = cfg.questionnaires.nasa_tlx
        if tlx == "every-trial":
            due.append(TLX)
        elif tlx == "every-block":
            later = db.scalar(
                select(func.count()).where(
                    Trial.session_id == s.id,
                    Trial.is_practice.is_(False),
                    Trial.round == t.round,
                    Trial.position > t.position,
                )
            )
            if not later:
                due.append(TLX)
        return due

    def abort_trial(
        self,
        trial_id: int,
        reason: str,
        actor: str = "admin",
        result: TrialResult | None = None,
    ) -> int | None:
        """Record a running trial as aborted; returns the id of its re-run, if one is scheduled."""
        if not reason or not reason.strip():
            raise StateError("an abort needs a reason")
        with transaction(self.engine) as db:
            s, t = self._locked_trial(db, trial_id)
            return self._abort(db, s, t, reason, actor, result)

    def _abort(
        self,
        db: Session,
        s: StudySession,
        t: Trial,
        reason: str,
        actor: str,
        result: TrialResult | None = None,
        rerun: bool = True,
    ) -> int | None:
        if t.status != "running":
            raise StateError(f"trial {t.id} is {t.status}; only a running trial can be aborted")
        t.status, t.abort_reason, t.ended_at = "aborted", reason, utcnow()
        _store_network(t, result)
        if result is not None and result.n_frames:
            t.n_frames = result.n_frames
            db.add(
                Trajectory(
                    trial_id=t.id,
                    encoding=ENCODING,
                    n_frames=result.n_frames,
                    data=result.frames.encode(),
                )
            )
        self._event(db, s, "trial-aborted", actor, trial=t, reason=reason)
        if t.is_practice:
            return None
        new_id = self._schedule_rerun(db, s, t, actor) if rerun else None
        if s.state == TRIAL and s.position == t.position:
            self._advance(db, s)
        return new_id

    def _schedule_rerun(self, db: Session, s: StudySession, t: Trial, actor: str) -> int | None:
        cfg = self._config(db, s.study_id)
        if cfg.rerun_aborted == "never":
            return None
        if t.attempt + 1 >= cfg.max_attempts:
            self._event(db, s, "rerun-skipped", "system", trial=t, attempts=t.attempt + 1)
            return None
        mains = select(func.max(Trial.position)).where(
            Trial.session_id == s.id, Trial.is_practice.is_(False)
        )
        if cfg.rerun_aborted == "end-of-round":
            mains = mains.where(Trial.round == t.round)
        last = int(db.scalar(mains) or 0)
        db.execute(
            update(Trial)
            .where(Trial.session_id == s.id, Trial.is_practice.is_(False), Trial.position > last)
            .values(position=Trial.position + 1)
        )
        assert t.planned_index is not None
        new = Trial(
            session_id=s.id,
            condition_id=t.condition_id,
            is_practice=False,
            planned_index=t.planned_index,
            attempt=t.attempt + 1,
            retry_of_id=t.id,
            position=last + 1,
            round=t.round,
            repetition=t.repetition,
            task=t.task,
            goal=t.goal,
            seed=main_trial_seed(s.order_seed, t.planned_index, t.attempt + 1),
            status="pending",
            questionnaires=[],
        )
        db.add(new)
        db.flush()
        self._event(db, s, "rerun-scheduled", "system", trial=t, rerun_trial=new.id)
        return new.id

    # -- questionnaires -----------------------------------------------------------------

    def submit_answers(
        self,
        session_id: int,
        trial_id: int,
        answers: Mapping[str, object],
        synthetic: bool = False,
        actor: str = "participant",
    ) -> bool:
        """Store the answers for ``trial_id``; returns False when they repeat what is stored.

        Raises :class:`~study.errors.AnswerError` (unknown, missing or out-of-range item) or
        :class:`~study.errors.NotAwaitingError` (the trial is not awaiting answers, and why).
        """
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            t = self._trial(db, trial_id)
            if t.session_id != s.id:
                raise NotFoundError(f"trial {t.id} does not belong to session {s.id}")
            if t.is_practice:
                raise NotAwaitingError(f"trial {t.id} is a practice trial; it has no questionnaire")
            stored = {
                r.item: r.value
                for r in db.scalars(select(Response).where(Response.trial_id == t.id))
            }
            if stored:
                if stored == check_answers(list(t.questionnaires), answers):
                    return False
                raise NotAwaitingError(
                    f"trial {t.id} already has different answers; answers cannot be changed"
                )
            if t.status == "aborted":
                raise NotAwaitingError(
                    f"trial {t.id} was aborted ({t.abort_reason}); it has no questionnaire"
                )
            if t.status != "completed":
                raise NotAwaitingError(f"trial {t.id} is {t.status}, not awaiting answers")
            if s.state != QUESTIONNAIRE or s.position != t.position:
                raise NotAwaitingError(
                    f"session {s.id} is at step {s.state!r} (position {s.position}), "
                    f"not awaiting answers for trial {t.id}"
                )
            checked = check_answers(list(t.questionnaires), answers)
            now = utcnow()
            for key, value in checked.items():
                item = ITEMS_BY_KEY[key]
                db.add(
                    Response(
                        session_id=s.id,
                        trial_id=t.id,
                        instrument=item.instrument,
                        item=key,
                        value=value,
                        synthetic=synthetic,
                        answered_at=now,
                        **item.scale(),
                    )
                )
            t.answered_at = now
            self._advance(db, s)
            return True

    # -- the experimenter ---------------------------------------------------------------

    def pause(self, session_id: int, reason: str = "", actor: str = "admin") -> SessionView:
        """Pause: no trial starts until :meth:`resume` (a running trial runs to its end)."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            if s.state == DONE:
                raise StateError(f"session {s.id} is done")
            if not s.paused:
                s.paused = True
                self._event(db, s, "paused", actor, reason=reason)
            return self._view(db, s.id)

    def resume(self, session_id: int, actor: str = "admin") -> SessionView:
        """Undo :meth:`pause`."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            if s.paused:
                s.paused = False
                self._event(db, s, "resumed", actor)
            return self._view(db, s.id)

    def end_session(self, session_id: int, reason: str, actor: str = "admin") -> SessionView:
        """End a session early; a running trial is recorded as aborted (not re-run)."""
        if not reason or not reason.strip():
            raise StateError("ending a session needs a reason")
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            if s.state == DONE:
                raise StateError(f"session {s.id} is already done")
            for t in db.scalars(
                select(Trial).where(Trial.session_id == s.id, Trial.status == "running")
            ):
                self._abort(db, s, t, f"session ended: {reason}", actor, rerun=False)
            s.state, s.ended_early, s.end_reason, s.completed_at = DONE, True, reason, utcnow()
            self._event(db, s, "session-ended", actor, reason=reason)
            return self._view(db, s.id)

    def log_event(
        self, session_id: int, kind: str, actor: str, trial_id: int | None = None, **detail: Any
    ) -> None:
        """Append to the event log (e.g. the web layer's ``disconnect`` / ``reconnect``)."""
        with transaction(self.engine) as db:
            s = self._session(db, session_id)
            trial = self._trial(db, trial_id) if trial_id is not None else None
            self._event(db, s, kind, actor, trial=trial, **detail)

    def recover_interrupted(
        self, session_ids: list[int] | None = None, reason: str = "server crash"
    ) -> list[int]:
        """Abort every ``running`` trial whose runner is gone — its process dead, its lease
        expired or released (:func:`~study.session.owners.orphan_reason`) — and return their
        ids. A server calls this at start and at every renewal of its lease.

        Each gets its re-run as any aborted trial does, so nothing is lost or run twice: every
        trial is recovered in its own transaction, under its session's lock, after checking
        again that it is still running under the same runner and that runner still gone, so two
        servers recovering at once record it once.
        """
        me = self.lease.id if self.lease is not None else None
        with transaction(self.engine) as db:
            q = select(Trial.id, Trial.runner).where(Trial.status == "running").order_by(Trial.id)
            if session_ids is not None:
                q = q.where(Trial.session_id.in_(session_ids))
            running = [(int(i), r) for i, r in db.execute(q)]
            if not running:
                return []
            now = database_now(db)
            leases = self._leases(db, {r for _, r in running if r})
            suspects = [
                (i, r) for i, r in running if orphan_reason(r, leases.get(r or ""), now, me)
            ]
        aborted: list[int] = []
        for trial_id, runner in suspects:
            with transaction(self.engine) as db:
                s, t = self._locked_trial(db, trial_id)
                if t.status != "running" or t.runner != runner:
                    continue  # it ended, or another process recovered it, meanwhile
                lease = self._leases(db, {runner} if runner else set()).get(runner or "")
                why = orphan_reason(runner, lease, database_now(db), me)
                if why is None:
                    continue  # its runner renewed its lease meanwhile
                self._abort(db, s, t, reason, "system")
                self._event(
                    db, s, "recovered", "system", trial=t, runner=runner, why=why, by=self.runner_id
                )
                aborted.append(trial_id)
        return aborted

    def _leases(self, db: Session, ids: set[str]) -> dict[str, RunnerLease]:
        if not ids:
            return {}
        rows = db.scalars(select(RunnerLease).where(RunnerLease.id.in_(ids)))
        return {row.id: row for row in rows}


def server_start(url: str | None = None) -> tuple[Engine, Flow, list[int]]:
    """What the web server calls when it starts: upgrade the schema to the code's head, register
    this server's lease (renewing it is the caller's: :meth:`Lease.start`), then abort (and
    schedule re-runs of) the trials a crashed process left ``running``."""
    from study.db import open_database

    engine = open_database(url, upgrade_schema=True)
    flow = Flow(engine, lease=Lease(engine, "server").register())
    return engine, flow, flow.recover_interrupted()
