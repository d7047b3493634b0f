"""Named pilots: fitting one to a study's own trials, storing it, and resolving any pilot name.

``disco pilots fit --study ID`` reads the study's completed trials of one condition (default
"No Copilot") from participants who have not withdrawn (people and pilot participants; bots only
when asked), turns them into fit targets — the outcome rates, the mean time and collisions, and
the input statistics of the recorded raw input (:mod:`study.pilot_fit`) — fits the human model
under the study's own corruption and stores it as a :class:`~study.models.PilotModel`.

:func:`resolve_pilot` is the one place a pilot name becomes a :class:`~study.pilots.PilotConfig`:
a built-in kind (``clean``, ``corrupted``, ``broken-pedal``, ``calibrated``), else a stored name.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from core.kinds import PILOT_KINDS
from sim.tasks import task_spec
from sim.version import code_version
from study.corruption import CorruptionConfig
from study.db import read_transaction, transaction
from study.errors import NotFoundError
from study.models import Condition, Participant, PilotModel, StudySession, Trajectory, Trial
from study.pilot_fit import FitResult, fit_human_model, fit_plan, input_statistics
from study.pilots import HumanModel, PilotConfig, PilotConfigError
from study.store import get_study, study_config
from study.trajectory import Frames

#: The condition a study fit reads by default.
NO_COPILOT_LABEL = "No Copilot"
#: Fewer completed trials than this cannot pin a rate down; the fit refuses.
MIN_TRIALS = 5


class _Fitted(NamedTuple):
    """One completed trial a study fit reads."""

    trial_id: int
    participant: int
    goal: str
    outcome: str | None
    time_s: float | None
    collisions: int | None
    correct_drawer: bool | None
    correct_object: bool | None
    raw: np.ndarray | None  # the recorded raw input, (frames, action_dim)


class PilotStoreError(ValueError):
    """A pilot name that is taken or unknown, or a study without usable trials."""


def study_targets(
    engine: Engine,
    study_id: int,
    condition: str = NO_COPILOT_LABEL,
    include_bots: bool = False,
) -> dict[str, Any]:
    """The fit targets of ``study_id``'s completed ``condition`` trials: ``task``, ``targets``,
    ``corruption`` (the study's), ``goals`` (of those trials), ``trials``, ``participants``."""
    with read_transaction(engine) as db:
        study = get_study(db, study_id)
        cfg = study_config(study)
        cond = db.scalars(
            select(Condition).where(
                Condition.study_id == study_id,
                Condition.label == condition,
                Condition.is_practice.is_(False),
            )
        ).first()
        if cond is None:
            labels = db.scalars(
                select(Condition.label).where(
                    Condition.study_id == study_id, Condition.is_practice.is_(False)
                )
            ).all()
            raise PilotStoreError(
                f"study {study_id} has no condition {condition!r}; it has {list(labels)}"
            )
        query = (
            select(Trial, Trajectory, Participant.id)
            .join(StudySession, StudySession.id == Trial.session_id)
            .join(Participant, Participant.id == StudySession.participant_id)
            .outerjoin(Trajectory, Trajectory.trial_id == Trial.id)
            .where(
                Trial.condition_id == cond.id,
                Trial.status == "completed",
                Trial.is_practice.is_(False),
                Participant.withdrawn_at.is_(None),
            )
            .order_by(Trial.id)
        )
        if not include_bots:
            query = query.where(Participant.is_bot.is_(False))
        rows = db.execute(query).all()
        task = study.task
        corruption = cfg.corruption.runtime()
        records = [
            _Fitted(
                t.id,
                p,
                t.goal,
                t.outcome,
                t.time_s,
                t.collisions,
                t.correct_drawer,
                t.correct_object,
                None if tr is None else Frames.decode(tr.data, tr.encoding).raw,
            )
            for t, tr, p in rows
        ]
    if len(records) < MIN_TRIALS:
        raise PilotStoreError(
            f"study {study_id} has {len(records)} completed {condition!r} trials "
            f"(participants who withdrew{'' if include_bots else ' and bots'} left out); "
            f"a fit needs at least {MIN_TRIALS}"
        )
    outcomes = [r.outcome for r in records]
    n = len(records)
    # The timeout rate is what the other outcomes leave; it is not a target of its own.
    targets: dict[str, float] = {
        "success_rate": outcomes.count("success") / n,
        "wrong_rate": outcomes.count("wrong") / n,
    }
    if task == "intersection":
        targets["crash_rate"] = outcomes.count("crash") / n
    for key, values in (
        ("mean_time_s", [r.time_s for r in records]),
        ("mean_collisions", [r.collisions for r in records]),
    ):
        known = [float(v) for v in values if v is not None]
        if known:
            targets[key] = float(np.mean(known))
    if task == "drawers":
        for key, values in (
            ("correct_drawer_rate", [r.correct_drawer for r in records]),
            ("correct_object_rate", [r.correct_object for r in records]),
        ):
            known = [float(bool(v)) for v in values if v is not None]
            if known:
                targets[key] = float(np.mean(known))
    stats = input_statistics([r.raw for r in records if r.raw is not None], task)
    targets.update({k: v for k, v in stats.items() if v is not None})
    return {
        "task": task,
        "targets": targets,
        "corruption": corruption,
        "goals": [r.goal for r in records],
        "trials": n,
        "trial_ids": [r.trial_id for r in records],
        "participants": len({r.participant for r in records}),
        "condition": condition,
    }


def fit_study_pilot(
    engine: Engine,
    study_id: int,
    *,
    condition: str = NO_COPILOT_LABEL,
    include_bots: bool = False,
    free: list[str] | None = None,
    episodes: int | None = None,
    seed: int = 0,
    max_evaluations: int = 60,
    design_points: int = 12,
    on_evaluation: Callable[[int, float], None] | None = None,
) -> tuple[dict[str, Any], FitResult]:
    """Fit the human model to a study's trials (see the module docstring); (data, fit).
    ``episodes`` per evaluation default: the number of trials (at least 20), cycling through
    their goals."""
    data = study_targets(engine, study_id, condition, include_bots)
    goals = data["goals"]
    n = max(len(goals), 20) if episodes is None else episodes
    sim_goals = [goals[i % len(goals)] for i in range(n)]
    result = fit_human_model(
        data["task"],
        data["targets"],
        corruption=data["corruption"],
        plan=fit_plan(data["task"], free),
        episodes=n,
        seed=seed,
        max_evaluations=max_evaluations,
        design_points=design_points,
        goals=sim_goals,
        on_evaluation=on_evaluation,
    )
    return data, result


def save_pilot(engine: Engine, name: str, result: FitResult, source: dict[str, Any]) -> PilotModel:
    """Store a fitted pilot under ``name`` (unique; built-in kinds are reserved)."""
    name = check_name_free(engine, name)
    try:
        return _insert(engine, name, result, source)
    except IntegrityError:  # stored by another process since the check
        raise PilotStoreError(f"a pilot named {name!r} exists; choose another name") from None


def check_name_free(engine: Engine, name: str) -> str:
    """``name`` stripped, if a new pilot may take it (before a fit spends minutes on it)."""
    name = name.strip()
    if not name or len(name) > 120 or not name.isprintable():
        raise PilotStoreError("a pilot name must be 1-120 printable characters")
    if name in PILOT_KINDS:
        raise PilotStoreError(f"{name!r} is a built-in pilot kind; choose another name")
    with read_transaction(engine) as db:
        if db.scalars(select(PilotModel).where(PilotModel.name == name)).first() is not None:
            raise PilotStoreError(f"a pilot named {name!r} exists; choose another name")
    return name


def _insert(engine: Engine, name: str, result: FitResult, source: dict[str, Any]) -> PilotModel:
    with transaction(engine) as db:
        row = PilotModel(
            name=name,
            task=result.task,
            human=result.human,
            corruption=result.corruption,
            source=source,
            fit={k: v for k, v in result.as_dict().items() if k not in ("human", "corruption")},
            code_version=code_version(),
        )
        db.add(row)
        db.flush()
        db.expunge(row)
    return row


def list_pilots(engine: Engine) -> list[dict[str, Any]]:
    """Every stored pilot's summary, oldest first."""
    with read_transaction(engine) as db:
        rows = db.scalars(select(PilotModel).order_by(PilotModel.id)).all()
        return [pilot_summary(r) for r in rows]


def pilot_summary(row: PilotModel) -> dict[str, Any]:
    """What ``disco pilots list`` shows of a stored pilot."""
    return {
        "name": row.name,
        "task": row.task,
        "human": row.human,
        "corruption": row.corruption,
        "source": row.source,
        "objective": row.fit.get("objective"),
        "residuals": row.fit.get("residuals"),
        "created_at": row.created_at.isoformat(),
    }


def _find(db: Session, name: str) -> PilotModel:
    row = db.scalars(select(PilotModel).where(PilotModel.name == name)).first()
    if row is None:
        raise NotFoundError(f"no stored pilot named {name!r} (disco pilots list)")
    return row


def get_pilot(engine: Engine, name: str) -> PilotModel:
    """The stored pilot ``name`` (detached), else :class:`NotFoundError`."""
    with read_transaction(engine) as db:
        row = _find(db, name)
        db.expunge(row)
        return row


def delete_pilot(engine: Engine, name: str) -> None:
    """Delete the stored pilot ``name`` (results that used it keep its full config)."""
    with transaction(engine) as db:
        db.delete(_find(db, name))


def resolve_pilot(
    name: str,
    task: str,
    overrides: dict[str, float] | None = None,
    engine_factory: Callable[[], Engine] | None = None,
) -> PilotConfig:
    """The pilot ``name`` names for ``task``: a built-in kind, else a stored pilot (looked up
    through ``engine_factory()``, called only then) — with ``overrides`` applied."""
    task = task_spec(task).name
    if name in PILOT_KINDS:
        return PilotConfig.named(name, task, overrides)
    if engine_factory is None:
        raise PilotConfigError(f"unknown pilot {name!r}; expected one of {list(PILOT_KINDS)}")
    try:
        row = get_pilot(engine_factory(), name)
    except NotFoundError:
        raise PilotConfigError(
            f"unknown pilot {name!r}: not one of {list(PILOT_KINDS)} and not stored "
            "(disco pilots list)"
        ) from None
    if row.task != task:
        raise PilotConfigError(f"pilot {name!r} was fitted on {row.task}, not {task}")
    base = PilotConfig(name, HumanModel.from_dict(row.human), CorruptionConfig(**row.corruption))
    return base.with_overrides(overrides or {})
