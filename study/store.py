"""Creating studies and participants, and finding them again.

A study row stores the *resolved* config (every task default and the seed filled in) and the
task's facts (goals, observation / action fields, control period), so a study means the same
thing after the code's defaults change. Participant access tokens are random (192 bits) and only
their SHA-256 is stored; the plain token is returned once, at creation.
"""

from __future__ import annotations

import hashlib
import secrets
from dataclasses import dataclass
from typing import Any

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from sim.version import code_version
from study.config import ConditionConfig, StudyConfig, task_facts
from study.db import transaction
from study.errors import NotFoundError, StateError, StudyError
from study.models import MAX_ID, Condition, Event, Participant, Study, StudySession


def hash_token(token: str) -> str:
    """The stored form of an access token."""
    return hashlib.sha256(token.encode("utf-8")).hexdigest()


def _condition_row(index: int, cond: ConditionConfig, practice: bool) -> Condition:
    return Condition(
        index=index,
        is_practice=practice,
        label=cond.label,
        copilot=cond.copilot,
        gamma=cond.gamma,
        rho=cond.rho,
        beta=cond.beta,
        seeding=cond.seeding,
        params=cond.model_dump(mode="json"),
    )


def _resolve_checkpoints(engine: Engine, config: StudyConfig) -> StudyConfig:
    from study.registry_configs import resolve_study_checkpoints

    return resolve_study_checkpoints(engine, config)


def create_study(engine: Engine, config: StudyConfig, actor: str = "admin") -> int:
    """Store a new study (its resolved config and conditions); returns its id. A condition's
    ``registry:NAME`` checkpoint is stored as that file's path and SHA-256
    (:func:`study.registry_configs.resolve_study_checkpoints`)."""
    from study.registry import engine_checkpoint_roots

    resolved = _resolve_checkpoints(engine, config).resolved(engine_checkpoint_roots(engine))
    facts = task_facts(resolved.task)
    with transaction(engine) as db:
        study = Study(
            name=resolved.name,
            task=resolved.task,
            seed=int(resolved.seed or 0),
            config=resolved.snapshot(),
            task_facts=facts,
            code_version=code_version(),
        )
        study.conditions = [
            _condition_row(i, c, False) for i, c in enumerate(resolved.conditions)
        ] + [_condition_row(0, resolved.practice.condition, True)]
        _ensure_open_link(study, resolved)
        db.add(study)
        db.flush()
        db.add(Event(study_id=study.id, actor=actor, kind="study-created", detail={}))
        return study.id


def _ensure_open_link(study: Study, config: StudyConfig) -> None:
    """Give ``study`` its open link's slug and key when ``config`` enables the link (once: a
    link that was switched off and on again keeps its address)."""
    if config.recruitment.open_link and study.open_slug is None:
        from study.recruitment import new_open_link

        study.open_slug, study.open_secret = new_open_link()


EDITABLE_WITH_SESSIONS: frozenset[str] = frozenset({"name", "recruitment"})
"""What may change once a session exists: the name, and the recruitment settings (the link,
its cap and the redirects decide nothing about a session's trials)."""


def update_study(
    engine: Engine, study_id: int, config: StudyConfig, actor: str = "admin"
) -> list[str]:
    """Replace a study's stored config with ``config`` (resolved; the stored seed is kept when
    ``config`` gives none); returns the top-level fields that changed.

    Before any participant opened their link (no session) every field may change and the
    conditions are rebuilt. Once a session exists its planned trials, seeds and data depend on
    the config, so only :data:`EDITABLE_WITH_SESSIONS` may change; anything else raises
    :class:`StateError` naming the fields and nothing is written. Registered checkpoints are
    resolved as by :func:`create_study`.
    """
    from study.registry import engine_checkpoint_roots

    config = _resolve_checkpoints(engine, config)  # before the write lock: it reads the registry
    roots = engine_checkpoint_roots(engine)
    with transaction(engine) as db:
        study = get_study(db, study_id, lock=True)
        if config.seed is None:
            config = config.model_copy(update={"seed": int(study.seed)})
        resolved = config.resolved(roots)
        new = resolved.snapshot()
        # the stored config as it is read (study_config): a section added to the config after
        # the study was stored reads as its default, which an edit that leaves it alone keeps
        old = study_config(study).snapshot()
        changed = sorted(k for k in set(new) | set(old) if new.get(k) != old.get(k))
        if not changed:
            return []
        sessions = int(
            db.scalar(select(func.count()).where(StudySession.study_id == study_id)) or 0
        )
        locked = [k for k in changed if k not in EDITABLE_WITH_SESSIONS]
        if sessions and locked:
            raise StateError(
                f"study {study_id} has {sessions} session(s) already, so only its name (and "
                f"[recruitment]) can be changed (this edit changes {', '.join(locked)}); create "
                "a new study instead"
            )
        study.name, study.task, study.seed = resolved.name, resolved.task, int(resolved.seed or 0)
        study.config = new
        study.task_facts = task_facts(resolved.task)
        _ensure_open_link(study, resolved)
        if not sessions and ({"conditions", "practice", "task"} & set(changed)):
            study.conditions.clear()
            db.flush()  # the old rows go before the new ones take their (study, index) slots
            study.conditions.extend(
                [_condition_row(i, c, False) for i, c in enumerate(resolved.conditions)]
                + [_condition_row(0, resolved.practice.condition, True)]
            )
        db.add(
            Event(study_id=study_id, actor=actor, kind="study-edited", detail={"changed": changed})
        )
        return changed


STUDY_LOCK = {"key_share": True}  # FOR NO KEY UPDATE


def get_study(db: Session, study_id: int, lock: bool = False) -> Study:
    """The study row; :class:`NotFoundError` if there is none. ``lock``: lock it for the
    transaction (PostgreSQL: ``SELECT ... FOR NO KEY UPDATE``, which still lets other
    transactions insert rows that refer to the study), so writers of the study's participants,
    sessions and config go one at a time, on PostgreSQL as on SQLite. An id no row can have
    (the CLI's ``--study 99999999999999999999``) is not found, not a driver error."""
    if not 0 < study_id <= MAX_ID:
        raise NotFoundError(f"no study with id {study_id}")
    study = db.get(Study, study_id, with_for_update=STUDY_LOCK if lock else None)
    if study is None:
        raise NotFoundError(f"no study with id {study_id}")
    return study


def study_config(study: Study) -> StudyConfig:
    """The stored (resolved) config of ``study``."""
    return StudyConfig.model_validate(study.config)


@dataclass(frozen=True)
class Credentials:
    """A new participant: ids, the code the experimenter sees, and the one-time plain token."""

    participant_id: int
    study_id: int
    code: str
    token: str


def add_participant(
    engine: Engine,
    study_id: int,
    code: str | None = None,
    is_pilot: bool = False,
    is_bot: bool = False,
    actor: str = "admin",
    detail: dict[str, Any] | None = None,
) -> Credentials:
    """Register a participant in ``study_id`` (bots are always also pilots); ``detail`` is
    added to the ``participant-added`` event (a bot's pilot)."""
    token = secrets.token_urlsafe(24)
    with transaction(engine) as db:
        get_study(db, study_id, lock=True)  # codes are numbered one participant at a time
        return insert_participant(db, study_id, token, code, is_pilot, is_bot, actor, detail=detail)


def insert_participant(
    db: Session,
    study_id: int,
    token: str,
    code: str | None = None,
    is_pilot: bool = False,
    is_bot: bool = False,
    actor: str = "admin",
    source: str | None = None,
    external_id: str | None = None,
    recruitment: dict[str, str] | None = None,
    detail: dict[str, Any] | None = None,
) -> Credentials:
    """Add a participant with access ``token`` inside ``db``'s transaction, which must hold the
    study row's lock (:func:`get_study` ``lock=True``): codes are numbered one at a time.
    ``source`` defaults to ``bot`` or ``admin``; the open link passes ``link``."""
    is_pilot = is_pilot or is_bot
    if code is not None and not (1 <= len(code) <= 40 and code.isprintable()):
        raise StudyError(f"participant code must be 1-40 printable characters, got {code!r}")
    if code is None:
        n = db.scalar(select(func.count()).where(Participant.study_id == study_id)) or 0
        prefix = "B" if is_bot else ("X" if is_pilot else "P")
        while True:
            n += 1
            code = f"{prefix}{n:03d}"
            taken = db.scalar(
                select(Participant.id).where(
                    Participant.study_id == study_id, Participant.code == code
                )
            )
            if taken is None:
                break
    elif db.scalar(
        select(Participant.id).where(Participant.study_id == study_id, Participant.code == code)
    ):
        raise StudyError(f"participant code {code!r} is already used in study {study_id}")
    p = Participant(
        study_id=study_id,
        code=code,
        token_hash=hash_token(token),
        is_pilot=is_pilot,
        is_bot=is_bot,
        source=source or ("bot" if is_bot else "admin"),
        external_id=external_id,
        recruitment=recruitment,
    )
    db.add(p)
    db.flush()
    db.add(
        Event(
            study_id=study_id,
            actor=actor,
            kind="participant-added",
            detail={
                **(detail or {}),
                "participant": code,
                "is_pilot": is_pilot,
                "is_bot": is_bot,
                "source": p.source,
            },
        )
    )
    return Credentials(p.id, study_id, code, token)
