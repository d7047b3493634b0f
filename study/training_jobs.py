"""Training jobs in the database: queue one, list them, cancel one, and the restart rule.

A job (:class:`~study.models.TrainingJob`) trains a policy of one task on a demo set of that
task (``source="set:<id or name>"``) or on a dataset file or folder, with a recipe
(:class:`policies.recipe.JobRecipe`: the task's shipped recipe unless told otherwise). Its
status runs ``queued`` → ``running`` → ``completed`` | ``failed`` | ``cancelled``; a server's
supervisor (:mod:`study.job_supervisor`) runs it in a low-priority process of its own. Every
value is checked when the job is queued (:func:`queue_training`), so a job fails later only for
what cannot be known then (the disk filling up, the set changing under it, a crash).

Files: each job has a folder ``<jobs dir>/job-<id>/`` (:func:`jobs_dir_for`: ``DISCO_JOBS_DIR``,
else ``disco-jobs/`` beside a SQLite database file, else in the working directory) holding its
resumable state (``state.pt``, every ``save_every`` steps) and, once done, its checkpoint
(``<task>-<policy>-job<id>.pt``).

The restart rule (:func:`recover_jobs`, run by a server at start and at every lease renewal):
a ``running`` job whose runner is gone — its lease released or expired, or its process dead on
this machine, exactly as :func:`study.session.owners.orphan_reason` decides for trials — goes
back to the queue when its saved state is intact (it resumes from that step), and fails with
"the server stopped and no resumable state was saved" otherwise. An evaluation job has no state:
it goes back to the queue and starts again. A job whose cancel was requested is cancelled.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import select, update
from sqlalchemy.engine import Engine
from sqlalchemy.orm import Session

from core.settings import file_beside_database, get_settings
from policies.files import StateFileError, read_state_meta
from policies.recipe import JobRecipe, RecipeError, resolve_recipe
from sim.tasks import task_spec
from study.db import read_transaction, transaction
from study.demo_sets import resolve_set, set_info
from study.errors import NotFoundError, StateError, StudyError
from study.models import DemoSet, Event, RunnerLease, TrainingJob, utcnow
from study.session.owners import database_now, orphan_reason

JOBS_DIR_NAME = "disco-jobs"
STATE_FILE = "state.pt"
SET_PREFIX = "set:"
MIN_EPISODES = 2
"""Fewest episodes a job trains on: a floor against an empty or one-episode set picked by
mistake (one path, memorised), not a bar for a useful policy."""
ENDED = ("completed", "failed", "cancelled")
NO_STATE = "the server stopped and no resumable state was saved"


class TrainingJobError(StudyError):
    """A training job that cannot be queued or changed; the message says why."""


# ----------------------------------------------------------------------------------- files
def jobs_dir_for(database_url: str) -> Path:
    """The jobs' folder: ``$DISCO_JOBS_DIR``, else ``disco-jobs/`` beside a SQLite database file,
    else in the working directory (:func:`core.settings.file_beside_database`)."""
    configured = get_settings().jobs_dir
    if configured is not None:
        return configured
    return file_beside_database(database_url, JOBS_DIR_NAME)


def job_folder(jobs_dir: str | Path, job_id: int) -> Path:
    """The folder of job ``job_id``'s files."""
    return Path(jobs_dir) / f"job-{int(job_id)}"


def checkpoint_name(task: str, policy: str, job_id: int) -> str:
    """A trained job's checkpoint (and registry) name: ``<task>-<policy>-job<id>``."""
    return f"{task}-{policy}-job{int(job_id)}"


# ------------------------------------------------------------------------------------- rows
@dataclass(frozen=True)
class JobInfo:
    """One job as the pages, the API and ``disco jobs`` show it."""

    id: int
    kind: str
    task: str
    set_id: int | None
    set_name: str | None
    dataset: str
    recipe: dict[str, Any]
    status: str
    step: int
    total_steps: int
    loss_log: list[list[float]]
    paused_s: float
    error: str | None
    state_path: str | None
    checkpoint_id: int | None
    runner: str | None
    cancel_requested: bool
    created_at: datetime
    started_at: datetime | None
    updated_at: datetime
    ended_at: datetime | None
    events: list[dict[str, Any]] = field(default_factory=list)
    dataset_sha256: str | None = None  # known once the job loaded its data (not stored here)

    @property
    def policy(self) -> str:
        return str(self.recipe.get("policy", "diffusion"))

    @property
    def ended(self) -> bool:
        return self.status in ENDED

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (times in ISO 8601, UTC)."""

        def iso(t: datetime | None) -> str | None:
            return None if t is None else t.isoformat(timespec="seconds")

        return {
            "id": self.id,
            "kind": self.kind,
            "task": self.task,
            "policy": self.policy,
            "set_id": self.set_id,
            "set_name": self.set_name,
            "dataset": self.dataset,
            "recipe": self.recipe,
            "status": self.status,
            "step": self.step,
            "total_steps": self.total_steps,
            "loss_log": self.loss_log,
            "final_loss": self.loss_log[-1][1] if self.loss_log else None,
            "paused_s": round(self.paused_s, 1),
            "error": self.error,
            "state_saved": self.state_path is not None,
            "checkpoint_id": self.checkpoint_id,
            "runner": self.runner,
            "cancel_requested": self.cancel_requested,
            "created_at": iso(self.created_at),
            "started_at": iso(self.started_at),
            "updated_at": iso(self.updated_at),
            "ended_at": iso(self.ended_at),
            "events": self.events,
        }


def _info(job: TrainingJob, set_name: str | None, events: list[Event] | None = None) -> JobInfo:
    return JobInfo(
        id=job.id,
        kind=job.kind,
        task=job.task,
        set_id=job.set_id,
        set_name=set_name,
        dataset=job.dataset,
        recipe=dict(job.recipe or {}),
        status=job.status,
        step=int(job.step or 0),
        total_steps=int(job.total_steps or 0),
        loss_log=[list(x) for x in (job.loss_log or [])],
        paused_s=float(job.paused_s or 0.0),
        error=job.error,
        state_path=job.state_path,
        checkpoint_id=job.checkpoint_id,
        runner=job.runner,
        cancel_requested=bool(job.cancel_requested),
        created_at=job.created_at,
        started_at=job.started_at,
        updated_at=job.updated_at,
        ended_at=job.ended_at,
        events=[
            {"at": e.at.isoformat(timespec="seconds"), "kind": e.kind, **(e.detail or {})}
            for e in events or []
        ],
    )


def event(db: Session, kind: str, job_id: int, actor: str = "system", **detail: Any) -> None:
    """Add a ``training-job-<kind>`` event of job ``job_id`` (its history on ``disco jobs
    show``)."""
    db.add(Event(actor=actor, kind=f"training-job-{kind}", detail={"job_id": job_id, **detail}))


# ------------------------------------------------------------------------------ queueing
def load_dataset(path: str | Path, task: str) -> Any:
    """A dataset file (``.npz``) or folder (LeRobot) as :class:`sim.demos.Demos` for ``task``
    (:func:`sim.demos.load_any`); any defect, or another task's data, a
    :class:`TrainingJobError`."""
    from sim.demos import DemoFileError, load_any

    try:
        return load_any(Path(path), task)
    except DemoFileError as exc:
        raise TrainingJobError(str(exc)) from None


def check_set(engine: Engine, ref: str, task: str) -> tuple[int, str]:
    """Demo set ``ref`` (an id or a name) as a job's source: its id and the job's ``dataset``
    (``set:<id>``); it must hold ``task`` and at least :data:`MIN_EPISODES` kept episodes."""
    set_id = resolve_set(engine, ref)
    info = set_info(engine, set_id)
    if info.task != task:
        raise TrainingJobError(
            f"demo set {info.name!r} holds {info.task} demonstrations, not {task}"
        )
    if info.n_kept < MIN_EPISODES:
        raise TrainingJobError(
            f"demo set {info.name!r} has {info.n_kept} kept episode(s); a job needs at least "
            f"{MIN_EPISODES}"
        )
    return set_id, f"{SET_PREFIX}{set_id}"


def queue_training(
    engine: Engine,
    *,
    task: str,
    source: str,
    policy: str = "diffusion",
    steps: int | None = None,
    seed: int = 0,
    overrides: dict[str, Any] | None = None,
    save_every: int | None = None,
    actor: str = "admin",
) -> int:
    """Queue a job training ``policy`` for ``task`` on ``source`` (``"set:<id or name>"``, or a
    dataset file or folder); returns its id. The recipe is the task's shipped one with the given
    changes (:func:`policies.recipe.resolve_recipe`). Everything is checked now — the task, the
    set (it exists, holds this task, has :data:`MIN_EPISODES` kept episodes) or the dataset (it
    loads, holds this task), the steps, the seed, every override key (a
    :class:`~policies.diffusion.DiffusionConfig` field) and value — each problem a
    :class:`TrainingJobError` (or :class:`~study.errors.NotFoundError` for an unknown set)
    saying which."""
    task_spec(task)
    try:
        recipe = resolve_recipe(
            task, policy, steps=steps, seed=seed, overrides=overrides, save_every=save_every
        )
    except RecipeError as exc:
        raise TrainingJobError(str(exc)) from None
    source = str(source or "").strip()
    if not source:
        raise TrainingJobError("a job needs a source: set:<id or name>, or a dataset path")
    if source.startswith(SET_PREFIX):
        set_id, dataset = check_set(engine, source[len(SET_PREFIX) :], task)
    else:
        set_id, dataset = None, _check_path(source, task)
    with transaction(engine) as db:
        job = TrainingJob(
            kind="train",
            task=task,
            set_id=set_id,
            dataset=dataset,
            recipe=recipe.as_dict(),
            status="queued",
            step=0,
            total_steps=recipe.steps,
            loss_log=[],
            paused_s=0.0,
            cancel_requested=False,
        )
        db.add(job)
        db.flush()
        event(db, "queued", job.id, actor, task=task, dataset=dataset, recipe=recipe.as_dict())
        return int(job.id)


def _check_path(source: str, task: str) -> str:
    path = Path(source).expanduser()
    if not path.exists():
        raise TrainingJobError(f"no dataset at {source} (a demo set is given as set:<id or name>)")
    demos = load_dataset(path, task)
    if demos.n_episodes < MIN_EPISODES:
        raise TrainingJobError(
            f"{path} has {demos.n_episodes} episode(s); a job needs at least {MIN_EPISODES}"
        )
    return str(path.resolve())


def job_recipe(job: JobInfo) -> JobRecipe:
    """The job's stored recipe as a :class:`~policies.recipe.JobRecipe`."""
    return JobRecipe.from_dict(job.recipe)


# --------------------------------------------------------------------------------- reading
def _set_names(db: Session, ids: set[int]) -> dict[int, str]:
    if not ids:
        return {}
    rows = db.execute(select(DemoSet.id, DemoSet.name).where(DemoSet.id.in_(ids))).all()
    return {int(i): str(n) for i, n in rows}


def list_jobs(engine: Engine, limit: int = 100) -> list[JobInfo]:
    """The newest ``limit`` jobs, newest first."""
    with read_transaction(engine) as db:
        jobs = db.scalars(select(TrainingJob).order_by(TrainingJob.id.desc()).limit(limit)).all()
        names = _set_names(db, {j.set_id for j in jobs if j.set_id is not None})
        return [_info(j, names.get(j.set_id) if j.set_id else None) for j in jobs]


def get_job(engine: Engine, job_id: int, *, events: bool = False) -> JobInfo:
    """Job ``job_id`` (with its history of events when ``events``); :class:`NotFoundError`."""
    with read_transaction(engine) as db:
        job = db.get(TrainingJob, job_id)
        if job is None:
            raise NotFoundError(f"no training job {job_id}")
        names = _set_names(db, {job.set_id} if job.set_id else set())
        history = None
        if events:
            history = db.scalars(
                select(Event)
                .where(
                    Event.kind.like("training-job-%"),
                    Event.detail["job_id"].as_integer() == job_id,
                )
                .order_by(Event.id)
            ).all()
        return _info(job, names.get(job.set_id) if job.set_id else None, history)


# ------------------------------------------------------------------------------- cancelling
def cancel_job(engine: Engine, job_id: int, actor: str = "admin") -> JobInfo:
    """Cancel job ``job_id``: a queued one is cancelled at once; a running one is marked, and its
    supervisor stops its process within a step and deletes its partial state. An ended job is a
    :class:`~study.errors.StateError`."""
    with transaction(engine) as db:
        job = db.get(TrainingJob, job_id, with_for_update=True)
        if job is None:
            raise NotFoundError(f"no training job {job_id}")
        if job.status in ENDED:
            raise StateError(f"training job {job_id} is {job.status}; there is nothing to cancel")
        job.cancel_requested = True
        job.updated_at = utcnow()
        if job.status == "queued":
            job.status, job.ended_at = "cancelled", utcnow()
            event(db, "cancelled", job.id, actor, at_step=job.step)
        else:
            event(db, "cancel-requested", job.id, actor, at_step=job.step)
    return get_job(engine, job_id)


# ------------------------------------------------------------------------------- restarts
def state_step(path: str | None) -> int | None:
    """The step of an intact saved state at ``path`` (None: none there, or damaged)."""
    if not path:
        return None
    try:
        return int(read_state_meta(path)["step"])
    except StateFileError:
        return None


def recover_jobs(engine: Engine, lease_id: str | None) -> list[JobInfo]:
    """Apply the restart rule (module docstring) to every ``running`` job whose runner is gone
    (never those of ``lease_id``, this process's lease); returns the jobs it changed."""
    changed: list[int] = []
    with transaction(engine) as db:
        now = database_now(db)
        jobs = db.scalars(
            select(TrainingJob).where(TrainingJob.status == "running").with_for_update()
        ).all()
        for job in jobs:
            lease = db.get(RunnerLease, job.runner) if job.runner else None
            reason = orphan_reason(job.runner, lease, now, me=lease_id)
            if reason is None:
                continue
            changed.append(job.id)
            _recover(db, job, reason)
    return [get_job(engine, i) for i in changed]


def _recover(db: Session, job: TrainingJob, reason: str) -> None:
    runner = job.runner
    job.runner, job.updated_at = None, utcnow()
    if job.cancel_requested:
        job.status, job.ended_at = "cancelled", utcnow()
        remove_state(job.state_path)
        job.state_path = None
        event(db, "cancelled", job.id, runner=runner, reason=reason)
        return
    step = state_step(job.state_path)
    if job.kind == "evaluate" or step is not None:
        job.status = "queued"
        if step is not None:
            job.step = step
            job.loss_log = [x for x in (job.loss_log or []) if x[0] <= step]
        note = (
            f"its runner is gone ({reason}); it resumes from the state saved at step {step}"
            if step is not None
            else f"its runner is gone ({reason}); the evaluation starts again"
        )
        event(db, "requeued", job.id, runner=runner, reason=reason, from_step=step, note=note)
        return
    job.status, job.ended_at = "failed", utcnow()
    job.error = NO_STATE
    remove_state(job.state_path)
    job.state_path = None
    event(db, "failed", job.id, runner=runner, reason=reason, error=NO_STATE)


def remove_state(path: str | Path | None) -> None:
    """Delete a job's state file if there is one (and a part file left beside it)."""
    if not path:
        return
    from policies.files import part_path

    for p in (Path(path), part_path(path)):
        try:
            p.unlink(missing_ok=True)
        except OSError:
            pass


# ----------------------------------------------------------------------- the runner's writes
def claim_next_job(engine: Engine, lease_id: str) -> JobInfo | None:
    """The oldest queued job, now ``running`` under ``lease_id`` (None when there is none).
    Atomic: two supervisors sharing a database never claim one job twice."""
    with transaction(engine) as db:
        job = db.scalar(
            select(TrainingJob)
            .where(TrainingJob.status == "queued", TrainingJob.cancel_requested.is_(False))
            .order_by(TrainingJob.id)
            .limit(1)
            .with_for_update(skip_locked=True)
        )
        if job is None:
            return None
        job.status, job.runner = "running", lease_id
        job.started_at = job.started_at or utcnow()
        job.updated_at = utcnow()
        event(db, "started", job.id, runner=lease_id, from_step=job.step)
        job_id = job.id
    return get_job(engine, job_id)


def sync_progress(
    engine: Engine,
    job_id: int,
    lease_id: str,
    *,
    step: int,
    loss_log: list[list[float]],
    paused_s: float,
    state_path: str | None,
) -> str:
    """Write a running job's progress; returns ``"ok"``, ``"cancel"`` (its cancel was
    requested) or ``"lost"`` (it is no longer running under ``lease_id``: another server
    recovered it, so this one must stop it)."""
    with transaction(engine) as db:
        done = db.execute(
            update(TrainingJob)
            .where(
                TrainingJob.id == job_id,
                TrainingJob.status == "running",
                TrainingJob.runner == lease_id,
            )
            .values(
                step=int(step),
                loss_log=loss_log,
                paused_s=float(paused_s),
                state_path=state_path,
                updated_at=utcnow(),
            )
        )
        if done.rowcount != 1:
            return "lost"
        wanted = db.scalar(select(TrainingJob.cancel_requested).where(TrainingJob.id == job_id))
        return "cancel" if wanted else "ok"


def end_job(
    engine: Engine,
    job_id: int,
    lease_id: str,
    status: str,
    *,
    error: str | None = None,
    checkpoint_id: int | None = None,
    **detail: Any,
) -> None:
    """End a running job of ``lease_id`` as ``status`` (``completed``, ``failed``,
    ``cancelled``, or ``queued``: back to the queue, e.g. at a clean server stop); its state
    path is cleared unless it goes back to the queue. An event records it with ``detail``."""
    with transaction(engine) as db:
        job = db.get(TrainingJob, job_id, with_for_update=True)
        if job is None or job.status != "running" or job.runner != lease_id:
            return
        job.status, job.updated_at = status, utcnow()
        if status == "queued":
            job.runner = None
            event(db, "requeued", job.id, **detail)
            return
        job.ended_at, job.error = utcnow(), error
        if checkpoint_id is not None:
            job.checkpoint_id = checkpoint_id
        job.state_path = None
        event(db, status, job.id, error=error, checkpoint_id=checkpoint_id, **detail)
