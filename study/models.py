"""The study's database models (SQLAlchemy 2, typed). Alembic migrations in ``migrations/``
create exactly this schema; a test compares the two.

Entities: a *study* (snapshot of its resolved config and the task facts), its *conditions*
(main ones and the practice condition), *participants* (code, hashed access token, pilot / bot
flags), one *session* per participant (order seed, state, position), its *trials* (the planned
sequence, created with the session, plus practice trials and re-runs), one *trajectory* blob per
run trial, questionnaire *responses*, *demographic answers*, an *event* log, and one *runner
lease* per process that runs trials (a ``disco serve`` or a bot run: who owns a running trial).

Trajectories are one compressed blob per trial (see :mod:`study.trajectory` for the format):
a trial's frames are always read and written whole, and rows per frame would be ~1000 rows per
Drawers trial for no query anyone runs.

Times are stored as naive UTC and read back as aware UTC datetimes.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    CheckConstraint,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    MetaData,
    String,
    Text,
    UniqueConstraint,
)
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column, relationship
from sqlalchemy.types import TypeDecorator

from study.session.steps import STEP_NAMES

NAMING_CONVENTION = {
    "ix": "ix_%(column_0_label)s",
    "uq": "uq_%(table_name)s_%(column_0_N_name)s",
    "ck": "ck_%(table_name)s_%(constraint_name)s",
    "fk": "fk_%(table_name)s_%(column_0_name)s_%(referred_table_name)s",
    "pk": "pk_%(table_name)s",
}

SESSION_STATES: tuple[str, ...] = STEP_NAMES  # the stored values; never rename one
TRIAL_STATUSES: tuple[str, ...] = ("pending", "running", "completed", "aborted")
MAX_ID = 2**31 - 1
"""The largest row id: ids are ``Integer`` columns, 32-bit signed on PostgreSQL (64-bit on
SQLite), and a bound value that does not fit is a driver error, not "no such row"."""


def utcnow() -> datetime:
    """Now, as an aware UTC datetime."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Aware UTC datetimes stored naive (SQLite keeps no zone)."""

    impl = DateTime
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:
        if value is None:
            return None
        if value.tzinfo is None:
            raise ValueError("naive datetime given to a UTC column")
        return value.astimezone(UTC).replace(tzinfo=None)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:
        return None if value is None else value.replace(tzinfo=UTC)


class Base(DeclarativeBase):
    """Declarative base holding the study metadata (what ``migrations/env.py`` targets)."""

    metadata = MetaData(naming_convention=NAMING_CONVENTION)
    type_annotation_map = {datetime: UTCDateTime, dict[str, Any]: JSON, list[str]: JSON}


def _in(column: str, values: tuple[str, ...]) -> str:
    return f"{column} IN ({', '.join(repr(v) for v in values)})"


class Study(Base):
    """A study: the resolved config it was created with, frozen."""

    __tablename__ = "study"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(200), default="")
    task: Mapped[str] = mapped_column(String(40))
    seed: Mapped[int] = mapped_column(BigInteger)
    config: Mapped[dict[str, Any]] = mapped_column(JSON)
    task_facts: Mapped[dict[str, Any]] = mapped_column(JSON)
    code_version: Mapped[str] = mapped_column(String(80))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    # The open link /s/<open_slug> (made when the config enables it) and the key that derives
    # a link participant's access token from their platform id (study.recruitment).
    open_slug: Mapped[str | None] = mapped_column(String(40), unique=True)
    open_secret: Mapped[str | None] = mapped_column(String(64))

    conditions: Mapped[list[Condition]] = relationship(
        back_populates="study", order_by="Condition.index", cascade="all, delete-orphan"
    )


class Condition(Base):
    """One condition of a study (``is_practice`` marks the practice condition)."""

    __tablename__ = "condition"
    __table_args__ = (UniqueConstraint("study_id", "is_practice", "index"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"), index=True)
    index: Mapped[int] = mapped_column(Integer)
    is_practice: Mapped[bool] = mapped_column(Boolean, default=False)
    label: Mapped[str] = mapped_column(String(80))
    copilot: Mapped[str] = mapped_column(String(20))
    gamma: Mapped[float | None] = mapped_column(Float)
    rho: Mapped[float | None] = mapped_column(Float)
    beta: Mapped[float | None] = mapped_column(Float)
    seeding: Mapped[str | None] = mapped_column(String(20))
    params: Mapped[dict[str, Any]] = mapped_column(JSON)  # the full ConditionConfig

    study: Mapped[Study] = relationship(back_populates="conditions")


PARTICIPANT_SOURCES: tuple[str, ...] = ("admin", "link", "bot")


class Participant(Base):
    """A participant: a code the experimenter sees and the hash of their access token.

    ``source``: made on the admin page or the CLI (``admin``), by the open link (``link``: with
    the platform's ``external_id`` when the study names its parameter, and the stored URL
    parameters in ``recruitment``) or as a bot. ``withdrawn_at``: when they withdrew; a
    withdrawn participant is in no export or analysis (with ``[consent] withdrawal =
    "delete"`` their session is gone and ``external_id`` holds only its hash).
    """

    __tablename__ = "participant"
    __table_args__ = (
        UniqueConstraint("study_id", "code"),
        UniqueConstraint("study_id", "external_id"),
        CheckConstraint(_in("source", PARTICIPANT_SOURCES), name="source"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"), index=True)
    code: Mapped[str] = mapped_column(String(40))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    is_pilot: Mapped[bool] = mapped_column(Boolean, default=False)
    is_bot: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    source: Mapped[str] = mapped_column(String(20), default="admin", server_default="admin")
    external_id: Mapped[str | None] = mapped_column(String(200))
    recruitment: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    withdrawn_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class StudySession(Base):
    """A participant's session: where they are in the state machine and their fixed sequence.

    ``position`` is the index (``Trial.position``) of the current main trial; ``participant_index``
    is the balancing slot (completed non-pilot sessions when this one was created).
    """

    __tablename__ = "study_session"
    __table_args__ = (CheckConstraint(_in("state", SESSION_STATES), name="state"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    study_id: Mapped[int] = mapped_column(ForeignKey("study.id", ondelete="CASCADE"), index=True)
    participant_id: Mapped[int] = mapped_column(
        ForeignKey("participant.id", ondelete="CASCADE"), unique=True
    )
    order_seed: Mapped[int] = mapped_column(BigInteger)
    participant_index: Mapped[int] = mapped_column(Integer)
    state: Mapped[str] = mapped_column(String(20))
    position: Mapped[int] = mapped_column(Integer, default=0)
    paused: Mapped[bool] = mapped_column(Boolean, default=False)
    ended_early: Mapped[bool] = mapped_column(Boolean, default=False)
    end_reason: Mapped[str | None] = mapped_column(Text)
    consent_version: Mapped[str | None] = mapped_column(String(40))
    consented_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    practice_s: Mapped[float] = mapped_column(Float, default=0.0)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow, onupdate=utcnow)
    completed_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    # The pre-study check (revision 0005): {"passed": bool, "attempts": [one per attempt, see
    # study.session.check.attempt_record]}; null when the session had no check (yet)
    check_result: Mapped[dict[str, Any] | None] = mapped_column(JSON)

    participant: Mapped[Participant] = relationship()


class Trial(Base):
    """One trial: planned (``pending``), ``running``, ``completed`` with metrics, or ``aborted``.

    Main trials have a ``position`` (their place in the session; shifted when a re-run is
    inserted), ``planned_index`` (their place in the original plan) and ``attempt`` (0, then
    1, 2, ... for re-runs of an aborted trial, which point at it through ``retry_of_id``).
    Practice trials have ``is_practice`` set and no position.
    """

    __tablename__ = "trial"
    __table_args__ = (
        UniqueConstraint("session_id", "planned_index", "attempt"),
        Index("ix_trial_session_position", "session_id", "position"),
        Index("ix_trial_status", "status"),  # the running trials, looked up every lease renewal
        CheckConstraint(_in("status", TRIAL_STATUSES), name="status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("study_session.id", ondelete="CASCADE"), index=True
    )
    condition_id: Mapped[int] = mapped_column(ForeignKey("condition.id", ondelete="CASCADE"))
    is_practice: Mapped[bool] = mapped_column(Boolean, default=False)
    planned_index: Mapped[int | None] = mapped_column(Integer)
    attempt: Mapped[int] = mapped_column(Integer, default=0)
    retry_of_id: Mapped[int | None] = mapped_column(
        ForeignKey("trial.id", ondelete="SET NULL"), unique=True
    )
    position: Mapped[int | None] = mapped_column(Integer)
    round: Mapped[int | None] = mapped_column(Integer)
    repetition: Mapped[int | None] = mapped_column(Integer)
    task: Mapped[str] = mapped_column(String(40))
    goal: Mapped[str] = mapped_column(String(40))
    seed: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(20), default="pending")
    abort_reason: Mapped[str | None] = mapped_column(Text)
    # Who runs it: a RunnerLease id (or host:pid, written before revision 0002 / without a lease)
    runner: Mapped[str | None] = mapped_column(String(120))
    questionnaires: Mapped[list[str]] = mapped_column(JSON, default=list)  # instruments due
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    answered_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    outcome: Mapped[str | None] = mapped_column(String(20))
    time_s: Mapped[float | None] = mapped_column(Float)
    collisions: Mapped[int | None] = mapped_column(Integer)
    correct_drawer: Mapped[bool | None] = mapped_column(Boolean)
    correct_object: Mapped[bool | None] = mapped_column(Boolean)
    reached_goal: Mapped[str | None] = mapped_column(String(40))
    n_frames: Mapped[int | None] = mapped_column(Integer)
    stutters: Mapped[int | None] = mapped_column(Integer)
    metrics: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    # The input channel's network quality during the trial (revision 0005; measured by the
    # server, app.input.network): round trips p50 / p95, accepted input frames per second, and
    # input frames that reached the server over one control period after they were sampled
    input_rtt_p50_ms: Mapped[float | None] = mapped_column(Float)
    input_rtt_p95_ms: Mapped[float | None] = mapped_column(Float)
    input_msgs_per_s: Mapped[float | None] = mapped_column(Float)
    input_late_frames: Mapped[int | None] = mapped_column(Integer)

    condition: Mapped[Condition] = relationship()


class Trajectory(Base):
    """All frames of one run trial as one compressed blob (format: :mod:`study.trajectory`)."""

    __tablename__ = "trajectory"

    trial_id: Mapped[int] = mapped_column(
        ForeignKey("trial.id", ondelete="CASCADE"), primary_key=True
    )
    encoding: Mapped[str] = mapped_column(String(20))
    n_frames: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Response(Base):
    """One questionnaire answer: the raw value with the item's scale, anchors and direction."""

    __tablename__ = "response"
    __table_args__ = (UniqueConstraint("trial_id", "item"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(
        ForeignKey("study_session.id", ondelete="CASCADE"), index=True
    )
    trial_id: Mapped[int] = mapped_column(ForeignKey("trial.id", ondelete="CASCADE"))
    instrument: Mapped[str] = mapped_column(String(40))
    item: Mapped[str] = mapped_column(String(40))
    value: Mapped[int] = mapped_column(Integer)
    scale_min: Mapped[int] = mapped_column(Integer)
    scale_max: Mapped[int] = mapped_column(Integer)
    anchor_low: Mapped[str] = mapped_column(String(80))
    anchor_high: Mapped[str] = mapped_column(String(80))
    better: Mapped[str] = mapped_column(String(10))
    reversed_anchors: Mapped[bool] = mapped_column(Boolean)
    synthetic: Mapped[bool] = mapped_column(Boolean, default=False)
    answered_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class DemographicAnswer(Base):
    """One demographics field of a session (``value`` None: the participant declined)."""

    __tablename__ = "demographic_answer"
    __table_args__ = (UniqueConstraint("session_id", "item"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    session_id: Mapped[int] = mapped_column(ForeignKey("study_session.id", ondelete="CASCADE"))
    item: Mapped[str] = mapped_column(String(40))
    value: Mapped[str | None] = mapped_column(Text)
    synthetic: Mapped[bool] = mapped_column(Boolean, default=False)
    answered_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Event(Base):
    """The event log: admin actions, disconnects, aborted trials, recoveries."""

    __tablename__ = "event"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    study_id: Mapped[int | None] = mapped_column(
        ForeignKey("study.id", ondelete="CASCADE"), index=True
    )
    session_id: Mapped[int | None] = mapped_column(
        ForeignKey("study_session.id", ondelete="CASCADE")
    )
    trial_id: Mapped[int | None] = mapped_column(ForeignKey("trial.id", ondelete="CASCADE"))
    actor: Mapped[str] = mapped_column(String(20))  # admin | participant | bot | system
    kind: Mapped[str] = mapped_column(String(40))
    detail: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)


class RunnerLease(Base):
    """A process that runs trials (``kind``: ``server`` or ``bots``) and its lease.

    The process renews ``expires_at`` (on the database's clock) while it lives and sets
    ``stopped_at`` when it stops cleanly. A ``running`` trial whose runner's lease expired or was
    released, or whose process is gone (checked directly where the process is visible: the same
    ``machine``, i.e. boot and PID namespace), is recovered by any other process
    (:mod:`study.session.owners`). ``pid_start`` is the process's start time (Linux clock ticks
    since boot), so a reused PID is not mistaken for the runner.
    """

    __tablename__ = "runner_lease"

    id: Mapped[str] = mapped_column(String(40), primary_key=True)
    kind: Mapped[str] = mapped_column(String(20))
    host: Mapped[str] = mapped_column(String(255))
    machine: Mapped[str] = mapped_column(String(120))
    pid: Mapped[int] = mapped_column(Integer)
    pid_start: Mapped[int | None] = mapped_column(BigInteger)
    started_at: Mapped[datetime] = mapped_column(UTCDateTime)
    renewed_at: Mapped[datetime] = mapped_column(UTCDateTime)
    expires_at: Mapped[datetime] = mapped_column(UTCDateTime)
    stopped_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


# ------------------------------------------------------------------ demonstrations and policies
DEMO_SOURCES: tuple[str, ...] = ("browser", "expert", "import")
DEMO_EPISODE_STATUSES: tuple[str, ...] = ("kept", "discarded")
JOB_STATUSES: tuple[str, ...] = ("queued", "running", "completed", "failed", "cancelled")
JOB_KINDS: tuple[str, ...] = ("train", "evaluate")
EVALUATION_STATUSES: tuple[str, ...] = ("pending", "running", "done", "failed", "skipped")


class DemoSet(Base):
    """A set of demonstrations of one task: recorded in the browser, by the scripted expert, or
    imported. ``episodes_per_goal`` is the recording target per goal; ``noise`` the std of the
    Gaussian noise added to the executed action (the stored label stays the demonstrator's);
    ``seed`` the first start's seed (episode ``n`` of the set starts from ``seed + n``, counted
    by ``next_seed``, so every attempt has a start of its own)."""

    __tablename__ = "demo_set"
    __table_args__ = (CheckConstraint(_in("source", DEMO_SOURCES), name="source"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    task: Mapped[str] = mapped_column(String(40))
    source: Mapped[str] = mapped_column(String(20), default="browser")
    episodes_per_goal: Mapped[int] = mapped_column(Integer)
    time_limit_s: Mapped[float] = mapped_column(Float)
    noise: Mapped[float] = mapped_column(Float, default=0.0)
    seed: Mapped[int] = mapped_column(BigInteger, default=0)
    next_seed: Mapped[int] = mapped_column(Integer, default=0)
    meta: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    code_version: Mapped[str] = mapped_column(String(80))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class Demonstrator(Base):
    """Someone who records into a demo set through a link: a code and the hash of the token."""

    __tablename__ = "demonstrator"
    __table_args__ = (UniqueConstraint("set_id", "code"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    set_id: Mapped[int] = mapped_column(ForeignKey("demo_set.id", ondelete="CASCADE"), index=True)
    code: Mapped[str] = mapped_column(String(40))
    token_hash: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class DemoEpisode(Base):
    """One recorded episode of a set, committed when it ended (with its frames, in
    :class:`DemoFrames`). ``status``: ``kept`` (goes into training and exports) or
    ``discarded``; a successful episode is kept unless the demonstrator discards it."""

    __tablename__ = "demo_episode"
    __table_args__ = (
        UniqueConstraint("set_id", "index"),
        CheckConstraint(_in("status", DEMO_EPISODE_STATUSES), name="status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    set_id: Mapped[int] = mapped_column(ForeignKey("demo_set.id", ondelete="CASCADE"), index=True)
    demonstrator_id: Mapped[int | None] = mapped_column(
        ForeignKey("demonstrator.id", ondelete="SET NULL")
    )
    index: Mapped[int] = mapped_column(Integer)
    goal: Mapped[str] = mapped_column(String(40))
    seed: Mapped[int] = mapped_column(BigInteger)
    status: Mapped[str] = mapped_column(String(20))
    outcome: Mapped[str | None] = mapped_column(String(20))
    time_s: Mapped[float | None] = mapped_column(Float)
    n_frames: Mapped[int] = mapped_column(Integer)
    metrics: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    ended_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class DemoFrames(Base):
    """All frames of one demo episode as one blob, in a trial trajectory's format
    (:mod:`study.trajectory`): observation, raw device input, executed action, timing."""

    __tablename__ = "demo_frames"

    episode_id: Mapped[int] = mapped_column(
        ForeignKey("demo_episode.id", ondelete="CASCADE"), primary_key=True
    )
    encoding: Mapped[str] = mapped_column(String(20))
    n_frames: Mapped[int] = mapped_column(Integer)
    data: Mapped[bytes] = mapped_column(LargeBinary)


class PolicyCheckpoint(Base):
    """A registered checkpoint: a policy file in the registry folder (or a shipped one) with
    where it came from and, once run, its automatic evaluation."""

    __tablename__ = "policy_checkpoint"
    __table_args__ = (
        CheckConstraint(_in("evaluation_status", EVALUATION_STATUSES), name="evaluation_status"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    task: Mapped[str] = mapped_column(String(40))
    kind: Mapped[str] = mapped_column(String(20))  # diffusion | state-based
    path: Mapped[str] = mapped_column(Text)
    sha256: Mapped[str] = mapped_column(String(64), index=True)
    source: Mapped[str] = mapped_column(String(20))  # shipped | trained | file
    dataset: Mapped[str | None] = mapped_column(Text)
    dataset_sha256: Mapped[str | None] = mapped_column(String(64))
    recipe: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    final_loss: Mapped[float | None] = mapped_column(Float)
    code_version: Mapped[str | None] = mapped_column(String(80))
    libraries: Mapped[dict[str, Any]] = mapped_column(JSON, default=dict)
    evaluation_status: Mapped[str] = mapped_column(String(20), default="pending")
    evaluation: Mapped[dict[str, Any] | None] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)


class TrainingJob(Base):
    """A background job in its own low-priority process: ``train`` a policy on a demo set (or a
    dataset folder), or ``evaluate`` a registered checkpoint (``checkpoint_id``).

    ``recipe``: steps, seed, policy kind and config overrides; ``step`` / ``loss_log``: progress
    (``[[step, loss], …]``); ``state_path``: the resumable state (weights, EMA, optimizer, random
    state) written every few hundred steps; ``runner``: the lease of the server that runs it."""

    __tablename__ = "training_job"
    __table_args__ = (
        CheckConstraint(_in("status", JOB_STATUSES), name="status"),
        CheckConstraint(_in("kind", JOB_KINDS), name="kind"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    kind: Mapped[str] = mapped_column(String(20), default="train")
    task: Mapped[str] = mapped_column(String(40))
    set_id: Mapped[int | None] = mapped_column(ForeignKey("demo_set.id", ondelete="SET NULL"))
    dataset: Mapped[str] = mapped_column(Text)
    recipe: Mapped[dict[str, Any]] = mapped_column(JSON)
    status: Mapped[str] = mapped_column(String(20), default="queued")
    step: Mapped[int] = mapped_column(Integer, default=0)
    total_steps: Mapped[int] = mapped_column(Integer)
    loss_log: Mapped[list[Any]] = mapped_column(JSON, default=list)
    paused_s: Mapped[float] = mapped_column(Float, default=0.0)
    error: Mapped[str | None] = mapped_column(Text)
    state_path: Mapped[str | None] = mapped_column(Text)
    checkpoint_id: Mapped[int | None] = mapped_column(
        ForeignKey("policy_checkpoint.id", ondelete="SET NULL")
    )
    runner: Mapped[str | None] = mapped_column(String(120))
    cancel_requested: Mapped[bool] = mapped_column(Boolean, default=False)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    started_at: Mapped[datetime | None] = mapped_column(UTCDateTime)
    updated_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
    ended_at: Mapped[datetime | None] = mapped_column(UTCDateTime)


class PilotModel(Base):
    """A named surrogate pilot fitted to a study's trials (``disco pilots fit --study``): its
    human model and the corruption of the data it was fitted to, with the fit (targets,
    simulated measures, residuals, optimiser, seed) and where the data came from."""

    __tablename__ = "pilot_model"

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    name: Mapped[str] = mapped_column(String(120), unique=True)
    task: Mapped[str] = mapped_column(String(40))
    human: Mapped[dict[str, Any]] = mapped_column(JSON)
    corruption: Mapped[dict[str, Any]] = mapped_column(JSON)
    source: Mapped[dict[str, Any]] = mapped_column(JSON)
    fit: Mapped[dict[str, Any]] = mapped_column(JSON)
    code_version: Mapped[str | None] = mapped_column(String(80))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime, default=utcnow)
