"""Bots: simulated participants that go through the same state machine and runner as people.

A bot is a participant flagged ``is_bot`` (and therefore ``is_pilot``): left out of balancing
and of default exports. It consents, fills the demographics form with synthetic answers, passes
the pre-study check with a synthetic report (stored flagged ``synthetic``), practises
until the practice time is used, reads the instructions, and then runs every trial with a
surrogate pilot (:class:`~study.runner.SurrogateInput`: the task's expert with a human model,
*uncorrupted* — the runner applies the study's corruption as for anyone) and answers every
questionnaire synthetically (stored with ``synthetic`` set). Answers are drawn from a generator
seeded by the trial's seed and lean on the trial's outcome, so a bot that is killed and resumed
gives the same answers.

``pace="fast"`` runs on a virtual clock (as fast as the simulator goes; ``sleep_per_frame``
slows it, for tests that must catch a trial in flight); ``pace="realtime"`` on the wall clock.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from sqlalchemy import Engine, select

from study.config import CheckConfig
from study.db import transaction
from study.errors import StateError
from study.models import Participant, StudySession, Trial
from study.pilots import HumanModel
from study.questionnaires import FormField, instrument_items
from study.runner import Clock, SurrogateInput, VirtualClock, WallClock
from study.session.check import synthetic_check
from study.session.flow import Flow
from study.session.owners import held_lease
from study.session.steps import (
    CHECK,
    CONSENT,
    DEMOGRAPHICS,
    DONE,
    INSTRUCTIONS,
    PRACTICE,
    QUESTIONNAIRE,
    TRIAL,
)
from study.session.trials import run_next_trial
from study.session.views import SessionView
from study.store import add_participant, get_study, study_config


class BotConfig(BaseModel):
    """How bots behave."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    human: Literal["imperfect", "perfect"] = "imperfect"
    #: A resolved pilot (:meth:`study.pilots.PilotConfig.as_dict`, e.g. ``--pilot calibrated``
    #: with ``--pilot-set``): its human model replaces ``human``'s; its corruption is not used
    #: (the runner applies the study's). Stored in each bot's ``participant-added`` event.
    pilot: dict[str, Any] | None = None
    pace: Literal["fast", "realtime"] = "fast"
    sleep_per_frame: float = Field(default=0.0, ge=0.0, le=1.0)
    max_steps: int = Field(default=100_000, ge=1)  # guards against a session that never ends

    def clock(self) -> Clock:
        return WallClock() if self.pace == "realtime" else VirtualClock(self.sleep_per_frame)

    def human_model(self, task: str) -> HumanModel:
        if self.pilot is not None:
            return HumanModel.from_dict(self.pilot["human"])
        return HumanModel.perfect() if self.human == "perfect" else HumanModel.for_task(task)

    def recorded(self, task: str) -> dict[str, Any]:
        """What a bot participant's event records of its pilot."""
        if self.pilot is not None:
            return {k: self.pilot[k] for k in ("kind", "human", "overrides") if k in self.pilot}
        kind = "clean" if self.human == "perfect" else "corrupted"  # the pilots with this human
        return {"kind": kind, "human": asdict(self.human_model(task)), "overrides": {}}


def synthetic_answers(
    instruments: list[str] | tuple[str, ...], outcome: str | None, seed: int
) -> dict[str, int]:
    """Plausible answers for ``instruments``: better after a success, with ±1 noise."""
    rng = np.random.default_rng([int(seed), 0xB07])
    good = outcome == "success"
    out: dict[str, int] = {}
    for name in instruments:
        for item in instrument_items(name):
            lo, hi = item.scale_min, item.scale_max
            favourable = 0.75 if good else 0.35  # where on the scale a "good" answer sits
            centre = favourable if item.better == "higher" else 1.0 - favourable
            value = round(lo + centre * (hi - lo)) + int(rng.integers(-1, 2))
            out[item.key] = int(min(hi, max(lo, value)))
    return out


def synthetic_demographics(form: tuple[FormField, ...], seed: int) -> dict[str, object]:
    """Synthetic demographics (each field declined with probability 0.1)."""
    rng = np.random.default_rng([int(seed), 0xDE40])
    out: dict[str, object] = {}
    for f in form:
        if rng.random() < 0.1 and not f.required:
            out[f.name] = None
        elif f.kind == "integer":
            lo = 19 if f.min is None else max(f.min, 19)
            hi = max(lo, 27 if f.max is None else min(f.max, 27))
            out[f.name] = int(rng.integers(lo, hi + 1))
        elif f.kind == "choice":
            out[f.name] = f.choices[int(rng.integers(len(f.choices)))].value
        else:
            out[f.name] = "synthetic"
    return out


@dataclass
class BotReport:
    """What a bot run did."""

    session_ids: list[int] = field(default_factory=list)
    trials_run: int = 0
    recovered: list[int] = field(default_factory=list)
    states: dict[int, str] = field(default_factory=dict)


def run_bot_session(
    flow: Flow,
    session_id: int,
    config: BotConfig | None = None,
    on_trial: Callable[[int, str], None] | None = None,
) -> SessionView:
    """Drive one session from wherever it is to ``done`` (stops early if it is paused)."""
    config = config or BotConfig()
    clock = config.clock()
    view = flow.view(session_id)
    task = _task(flow, view.study_id)
    source = SurrogateInput(task=task, human=config.human_model(task))
    for _ in range(config.max_steps):
        view = flow.view(session_id)
        state = view.state
        if state == DONE or view.paused:
            return view
        if state == CONSENT:
            flow.consent(session_id, True, actor="bot")
        elif state == DEMOGRAPHICS:
            answers = synthetic_demographics(view.demographics, seed=session_id)
            flow.submit_demographics(session_id, answers, synthetic=True, actor="bot")
        elif state == CHECK:
            report, network = synthetic_check(_check_config(flow, view.study_id))
            flow.submit_check(session_id, report, network, synthetic=True, actor="bot")
        elif state == PRACTICE:
            if view.practice_remaining_s <= 0:
                flow.finish_practice(session_id, actor="bot")
            else:
                _run(flow, session_id, source, clock, on_trial)
        elif state == INSTRUCTIONS:
            flow.acknowledge_instructions(session_id, actor="bot")
        elif state == TRIAL:
            _run(flow, session_id, source, clock, on_trial)
        elif state == QUESTIONNAIRE:
            assert view.trial is not None
            outcome, seed = _outcome_and_seed(flow.engine, view.trial.trial_id)
            answers = synthetic_answers(view.trial.questionnaires, outcome, seed)
            flow.submit_answers(
                session_id, view.trial.trial_id, answers, synthetic=True, actor="bot"
            )
        else:  # pragma: no cover - the state column has a CHECK constraint
            raise StateError(f"unknown session state {state!r}")
    raise StateError(f"bot session {session_id} did not finish within {config.max_steps} steps")


def _run(
    flow: Flow,
    session_id: int,
    source: SurrogateInput,
    clock: Clock,
    on_trial: Callable[[int, str], None] | None,
) -> None:
    if isinstance(clock, VirtualClock):
        clock = VirtualClock(clock.sleep_per_frame)  # each trial starts its own virtual time
    result = run_next_trial(flow, session_id, source, clock=clock, actor="bot")
    if on_trial is not None:
        on_trial(session_id, result.outcome or result.status)


def _task(flow: Flow, study_id: int) -> str:
    with transaction(flow.engine) as db:
        return get_study(db, study_id).task


def _check_config(flow: Flow, study_id: int) -> CheckConfig:
    with transaction(flow.engine) as db:
        return study_config(get_study(db, study_id)).check


def _outcome_and_seed(engine: Engine, trial_id: int) -> tuple[str | None, int]:
    with transaction(engine) as db:
        t = db.get(Trial, trial_id)
        assert t is not None
        return t.outcome, t.seed


def unfinished_bot_sessions(engine: Engine, study_id: int) -> list[int]:
    """Bot sessions of the study that are not done."""
    with transaction(engine) as db:
        q = (
            select(StudySession.id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .where(
                StudySession.study_id == study_id,
                Participant.is_bot.is_(True),
                StudySession.state != DONE,
            )
            .order_by(StudySession.id)
        )
        return list(db.scalars(q))


def run_bots(
    engine: Engine,
    study_id: int,
    participants: int = 1,
    config: BotConfig | None = None,
    resume: bool = False,
    on_trial: Callable[[int, str], None] | None = None,
    on_session: Callable[[int], None] | None = None,
) -> BotReport:
    """Run ``participants`` new bot participants through the study, one after another.

    ``resume``: first abort the trials a killed bot process left ``running`` (they are re-run as
    any aborted trial) and finish every unfinished bot session of the study.
    """
    if participants < 0:
        raise StateError(f"participants must be >= 0, got {participants}")
    config = config or BotConfig()
    with transaction(engine) as db:
        get_study(db, study_id)
    with held_lease(engine, "bots") as lease:  # the trials it runs are this run's
        return _run_bots(
            Flow(engine, lease=lease), study_id, participants, config, resume, on_trial, on_session
        )


def _run_bots(
    flow: Flow,
    study_id: int,
    participants: int,
    config: BotConfig,
    resume: bool,
    on_trial: Callable[[int, str], None] | None,
    on_session: Callable[[int], None] | None,
) -> BotReport:
    engine = flow.engine
    report = BotReport()
    todo: list[int] = []
    if resume:
        todo = unfinished_bot_sessions(engine, study_id)
        report.recovered = flow.recover_interrupted(session_ids=todo)
    task = _task(flow, study_id) if participants else ""
    for _ in range(participants):
        cred = add_participant(
            engine, study_id, is_bot=True, actor="bot", detail={"pilot": config.recorded(task)}
        )
        todo.append(flow.open_session(cred.participant_id).session_id)

    def counted(session: int, outcome: str) -> None:
        report.trials_run += 1
        if on_trial is not None:
            on_trial(session, outcome)

    for session_id in todo:
        if on_session is not None:
            on_session(session_id)
        view = run_bot_session(flow, session_id, config, on_trial=counted)
        report.session_ids.append(session_id)
        report.states[session_id] = view.state
    return report
