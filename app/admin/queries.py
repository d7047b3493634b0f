"""The database reads behind the admin pages and API: plain functions of an engine (or an open
session) returning rows as dicts, so the routes stay free of queries."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from sqlalchemy import Engine, func, select

from study.config import StudyConfig
from study.db import transaction
from study.models import Condition, Participant, Study, StudySession, Trajectory, Trial
from study.registry import engine_checkpoint_roots
from study.store import get_study, study_config

MAX_TRIALS_LISTED = 500


def studies_overview(engine: Engine) -> list[dict[str, Any]]:
    """Every study with its participant count, session counts by step and condition labels."""
    with transaction(engine) as db:
        counts: dict[int, dict[str, int]] = {}
        for study_id, state, n in db.execute(
            select(StudySession.study_id, StudySession.state, func.count()).group_by(
                StudySession.study_id, StudySession.state
            )
        ):
            counts.setdefault(study_id, {})[state] = n
        people = dict(
            db.execute(
                select(Participant.study_id, func.count()).group_by(Participant.study_id)
            ).all()
        )
        out = []
        for s in db.scalars(select(Study).order_by(Study.id)):
            out.append(
                {
                    "id": s.id,
                    "name": s.name,
                    "task": s.task,
                    "created_at": s.created_at.isoformat(timespec="seconds"),
                    "participants": int(people.get(s.id, 0)),
                    "sessions": counts.get(s.id, {}),
                    "conditions": [c.label for c in s.conditions if not c.is_practice],
                }
            )
        return out


def _condition_rows(study: Study, roots: tuple[Path, ...]) -> list[dict[str, Any]]:
    from policies.checkpoint_paths import CheckpointError, check_sha256
    from study.config import ConditionConfig
    from study.runner import checkpoint_path

    rows = []
    for c in study.conditions:
        cond = ConditionConfig.model_validate(c.params)
        problem = ""
        if cond.copilot != "none":
            try:  # a file outside the checkpoint folders is refused unlooked-at
                path = checkpoint_path(cond, study.task, roots)
                if path.is_file():
                    check_sha256(path, cond.checkpoint_sha256)
            except CheckpointError as exc:
                problem = f"{exc}: trials of this condition cannot run"
            else:
                if not path.is_file():
                    problem = f"checkpoint {path} is missing: trials of this condition cannot run"
        rows.append(
            {
                "label": c.label,
                "practice": c.is_practice,
                "copilot": c.copilot,
                "gamma": c.gamma,
                "rho": c.rho,
                "beta": c.beta,
                "seeding": c.seeding,
                "problem": problem,
            }
        )
    return rows


def _run_trials(db: Any, study_id: int) -> list[dict[str, Any]]:
    """The study's trials that ran (stored frames: they can be replayed), newest first."""
    q = (
        select(Trial, Participant.code, Condition.label, Trajectory.n_frames)
        .join(StudySession, StudySession.id == Trial.session_id)
        .join(Participant, Participant.id == StudySession.participant_id)
        .join(Condition, Condition.id == Trial.condition_id)
        .join(Trajectory, Trajectory.trial_id == Trial.id)
        .where(StudySession.study_id == study_id)
        .order_by(Trial.id.desc())
        .limit(MAX_TRIALS_LISTED)
    )
    return [
        {
            "id": t.id,
            "participant": code,
            "practice": bool(t.is_practice),
            "position": t.position,
            "condition": label,
            "goal": t.goal,
            "status": t.status,
            "outcome": t.outcome,
            "n_frames": n,
        }
        for t, code, label, n in db.execute(q)
    ]


def study_detail(engine: Engine, study_id: int) -> dict[str, Any]:
    """One study: its facts and config, conditions, participants and the trials that ran."""
    with transaction(engine) as db:
        study = get_study(db, study_id)
        n_trials = dict(
            db.execute(
                select(Trial.session_id, func.count())
                .join(StudySession, StudySession.id == Trial.session_id)
                .where(StudySession.study_id == study_id, Trial.is_practice.is_(False))
                .group_by(Trial.session_id)
            ).all()
        )
        participants = []
        q = (
            select(Participant, StudySession)
            .outerjoin(StudySession, StudySession.participant_id == Participant.id)
            .where(Participant.study_id == study_id)
            .order_by(Participant.id)
        )
        for p, s in db.execute(q):
            participants.append(
                {
                    "code": p.code,
                    "is_pilot": p.is_pilot,
                    "is_bot": p.is_bot,
                    "session_id": s.id if s else None,
                    "state": s.state if s else "not opened",
                    "position": s.position if s else None,
                    "n_trials": n_trials.get(s.id, 0) if s else None,
                    "paused": bool(s.paused) if s else False,
                    "ended_early": bool(s.ended_early) if s else False,
                    "source": p.source,
                    "withdrawn": p.withdrawn_at is not None,
                }
            )
        recruitment = study_config(study).recruitment
        return {
            "open_slug": study.open_slug if recruitment.open_link else None,
            "recruitment": recruitment.model_dump(),
            "link_participants": sum(
                1 for p in participants if p["source"] == "link" and not p["withdrawn"]
            ),
            "id": study.id,
            "name": study.name,
            "task": study.task,
            "seed": study.seed,
            "trials": _run_trials(db, study_id),
            "created_at": study.created_at.isoformat(timespec="seconds"),
            "code_version": study.code_version,
            "config": study.config,
            "conditions": _condition_rows(study, engine_checkpoint_roots(engine)),
            "participants": participants,
        }


def study_for_edit(engine: Engine, study_id: int) -> tuple[StudyConfig, int]:
    """A study's stored config and how many sessions it has (the edit form locks fields then)."""
    with transaction(engine) as db:
        stored = study_config(get_study(db, study_id))
        sessions = int(
            db.scalar(select(func.count()).where(StudySession.study_id == study_id)) or 0
        )
    return stored, sessions


def check_study(engine: Engine, study_id: int) -> None:
    """:class:`~study.errors.NotFoundError` (404) unless the study exists."""
    with transaction(engine) as db:
        get_study(db, study_id)


def finished_stutters(engine: Engine, session_ids: list[int]) -> dict[int, int]:
    """The stutters of each session's stored trials, summed (sessions without any: absent)."""
    with transaction(engine) as db:
        return dict(
            db.execute(
                select(Trial.session_id, func.sum(Trial.stutters))
                .where(Trial.session_id.in_(session_ids or [-1]))
                .group_by(Trial.session_id)
            ).all()
        )
