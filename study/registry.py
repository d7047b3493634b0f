"""The checkpoint registry: policy files with where they came from and their evaluation.

A registered checkpoint is a row of ``policy_checkpoint`` (:class:`~study.models.PolicyCheckpoint`)
naming one file: a shipped one (``policies/checkpoints/``, not copied; :func:`register_shipped`,
run at server start) or a copy in the *registry folder* (``$DISCO_REGISTRY_DIR``, else
``disco-checkpoints/`` beside a SQLite database file, else in the working directory:
:func:`core.settings.registry_dir_for`). A copy is ``<name>.pt`` and never overwrites a
different file. The row holds the file's SHA-256 and what its provenance says (task, policy kind,
final loss, code and library versions, the recipe: steps, seed, config overrides).

A study condition names a registered checkpoint as ``checkpoint = "registry:NAME"``;
:mod:`study.registry_configs` resolves that where a study is created or edited.

Automatic evaluation (:func:`study.registry_eval.evaluate_checkpoint`) runs in the background
job runner; :func:`queue_evaluation` queues it as a ``training_job`` row of kind ``evaluate``.
Nothing here imports torch except reading a new file's provenance (:func:`register_checkpoint`,
:func:`register_shipped` for a shipped file not yet registered). Every defect is a
:class:`RegistryError` naming the file or entry.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from sqlalchemy import Engine, select
from sqlalchemy import exc as sa_exc

from core.settings import registry_dir_for
from policies.checkpoint_paths import (
    CHECKPOINT_NAME,
    SHIPPED_DIR,
    CheckpointError,
    checkpoint_roots,
    confine_checkpoint,
    file_sha256,
    registry_name,
)
from study.db import read_transaction, transaction
from study.errors import NotFoundError, StateError, StudyError
from study.models import PolicyCheckpoint, Study, TrainingJob

SOURCES: tuple[str, ...] = ("shipped", "trained", "file")
REGISTERED_SOURCES: tuple[str, ...] = ("trained", "file")
"""The sources :func:`register_checkpoint` takes (shipped entries: :func:`register_shipped`)."""
KINDS: tuple[str, ...] = ("diffusion", "state-based")
EVALUATED: tuple[str, ...] = ("autonomous", "no-copilot", "copilot")
"""The conditions of an automatic evaluation, in the order they run (study.registry_eval)."""
DEFAULT_EPISODES = 5
"""Episodes per repeat of each evaluated condition (measured cost: docs/checkpoints.md)."""
DEFAULT_REPEATS = 2
"""Repeats of each evaluated condition (each repeat is one batch; pauses fall between them)."""


class RegistryError(StudyError):
    """A registry request that cannot be done: a bad, corrupt or unfit file, a name clash."""


class UnknownCheckpointError(RegistryError, NotFoundError):
    """No registered checkpoint has that id or name."""


class CheckpointInUseError(RegistryError, StateError):
    """A registered checkpoint that a study's stored config still names."""


@dataclass(frozen=True)
class CheckpointInfo:
    """One registered checkpoint, as read (see :class:`~study.models.PolicyCheckpoint`)."""

    id: int
    name: str
    task: str
    kind: str
    path: str
    sha256: str
    source: str
    dataset: str | None
    dataset_sha256: str | None
    recipe: dict[str, Any]
    final_loss: float | None
    code_version: str | None
    libraries: dict[str, Any]
    evaluation_status: str
    evaluation: dict[str, Any] | None
    created_at: datetime

    @classmethod
    def of(cls, row: PolicyCheckpoint) -> CheckpointInfo:
        return cls(
            id=row.id,
            name=row.name,
            task=row.task,
            kind=row.kind,
            path=row.path,
            sha256=row.sha256,
            source=row.source,
            dataset=row.dataset,
            dataset_sha256=row.dataset_sha256,
            recipe=dict(row.recipe or {}),
            final_loss=row.final_loss,
            code_version=row.code_version,
            libraries=dict(row.libraries or {}),
            evaluation_status=row.evaluation_status,
            evaluation=None if row.evaluation is None else dict(row.evaluation),
            created_at=row.created_at,
        )

    @property
    def summary(self) -> dict[str, Any] | None:
        """The evaluation's headline rates (None until one is done)."""
        if self.evaluation_status != "done" or not self.evaluation:
            return None
        return self.evaluation.get("summary")

    def evaluation_line(self, job: str | None = None) -> str:
        """The evaluation in one line — ``alone, any goal 90% · No Copilot 30% → DiSCo 60% (10
        episodes)`` (the policy alone is not told the goal) — else its status, with the reason
        of a failure and ``job``: the status of a queued or running evaluation."""
        summary = self.summary
        if summary is not None:
            helped = "DiSCo" if summary["copilot"] == "disco" else "State-Based"
            return (
                f"alone, any goal {_percent(summary['autonomous_any_goal'])} · No Copilot "
                f"{_percent(summary['no_copilot_success'])} → {helped} "
                f"{_percent(summary['copilot_success'])} ({_episodes(summary['episodes'])})"
            )
        text = self.evaluation_status
        if self.evaluation_status == "failed" and self.evaluation:
            text += f": {self.evaluation.get('error', '')}"
        if job is not None:
            text += f" (evaluation {job})"
        return text

    def as_dict(self) -> dict[str, Any]:
        """JSON-ready (the creation time as ISO text)."""
        out = asdict(self)
        out["created_at"] = self.created_at.isoformat(timespec="seconds")
        return out


def _percent(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f}%"


def _episodes(n: int) -> str:
    return f"{n} episode{'' if n == 1 else 's'}"


# ----------------------------------------------------------------------------- folders
def engine_registry_dir(engine: Engine) -> Path:
    """The registry folder of the database behind ``engine`` (:func:`registry_dir_for`)."""
    return registry_dir_for(engine.url.render_as_string(hide_password=False))


def engine_checkpoint_roots(engine: Engine) -> tuple[Path, ...]:
    """The checkpoint folders a study in ``engine``'s database may name: the shipped one,
    ``$DISCO_CHECKPOINT_DIR`` and that database's registry folder."""
    return checkpoint_roots(engine_registry_dir(engine))


def shipped_files() -> dict[str, Path]:
    """``{name: file}`` of every checkpoint shipped in ``policies/checkpoints/``: the file's
    stem, with its subfolder appended (``epsilon/drawers-diffusion.pt`` is
    ``drawers-diffusion-epsilon``)."""
    out = {}
    for path in sorted(SHIPPED_DIR.rglob("*.pt")):
        parts = path.relative_to(SHIPPED_DIR).with_suffix("").parts
        out["-".join((parts[-1], *parts[:-1]))] = path
    return out


# ----------------------------------------------------------------------------- registering
def check_name(name: str) -> str:
    """``name`` when it can name a registered checkpoint, else :class:`RegistryError`."""
    if not CHECKPOINT_NAME.match(name) or name.isdigit():
        raise RegistryError(
            f"checkpoint name {name!r}: use 1-120 letters, digits, '.', '_' or '-', starting with "
            "a letter or digit, and not only digits"
        )
    return name


def _provenance(path: Path) -> tuple[str, str, dict[str, Any], dict[str, Any]]:
    """``(task, kind, provenance, recipe)`` of the checkpoint at ``path``, read and checked with
    :func:`policies.checkpoint.load_checkpoint` (its dimensions must fit its task)."""
    from policies.checkpoint import load_checkpoint
    from policies.diffusion.configuration import DiffusionConfig
    from sim.tasks import TASK_NAMES, task_spec

    try:
        ckpt = load_checkpoint(path)
    except CheckpointError as exc:
        raise RegistryError(str(exc)) from None
    task = ckpt.task
    if task not in TASK_NAMES:
        raise RegistryError(
            f"checkpoint {path} does not say which task it was trained for (provenance task "
            f"{task!r}; expected one of {list(TASK_NAMES)})"
        )
    spec = task_spec(task)
    config = ckpt.config
    if (config.obs_dim, config.action_dim) != (spec.obs_dim, spec.action_dim):
        raise RegistryError(
            f"checkpoint {path} expects obs_dim {config.obs_dim} and action_dim "
            f"{config.action_dim}; task {task} has {spec.obs_dim} and {spec.action_dim}"
        )
    default = DiffusionConfig.for_kind(config.kind, config.obs_dim, config.action_dim).to_dict()
    overrides = {k: v for k, v in config.to_dict().items() if default.get(k) != v}
    prov = ckpt.provenance
    recipe = {
        "kind": config.kind,
        "steps": prov.get("steps"),
        "seed": prov.get("seed"),
        "overrides": overrides,
    }
    return task, config.kind, prov, recipe


def _copy_into(source: Path, dest: Path, sha256: str) -> bool:
    """Copy ``source`` to ``dest`` without ever replacing a file there; True when this call
    made ``dest``. An identical ``dest`` is kept; a different one is a :class:`RegistryError`."""
    dest.parent.mkdir(parents=True, exist_ok=True)
    try:
        out = dest.open("xb")  # exclusive: fails if dest exists, so nothing is overwritten
    except FileExistsError:
        if file_sha256(dest) == sha256:
            return False
        raise RegistryError(
            f"the registry folder already holds a different {dest.name} ({dest}); choose "
            "another name"
        ) from None
    try:
        with out, source.open("rb") as src:
            for chunk in iter(lambda: src.read(1 << 20), b""):
                out.write(chunk)
            out.flush()
            os.fsync(out.fileno())
    except BaseException:
        dest.unlink(missing_ok=True)
        raise
    if file_sha256(dest) != sha256:  # the source changed while it was copied
        dest.unlink(missing_ok=True)
        raise RegistryError(f"{source} changed while it was copied; register it again")
    return True


def _existing(db: Any, name: str, sha256: str, name_given: bool) -> int | None:
    """The id a registration of (``name``, ``sha256``) returns without a new row, or None;
    :class:`RegistryError` for a name taken by another file (or, with a name given, a file
    registered under another name)."""
    row = db.scalar(select(PolicyCheckpoint).where(PolicyCheckpoint.name == name))
    if row is not None:
        if row.sha256 == sha256:
            return int(row.id)
        raise RegistryError(
            f"the name {name!r} is taken by another checkpoint (id {row.id}, {row.path}); "
            "choose another name"
        )
    same = db.scalars(
        select(PolicyCheckpoint)
        .where(PolicyCheckpoint.sha256 == sha256)
        .order_by(PolicyCheckpoint.id)
    ).first()
    if same is not None:
        if not name_given:
            return int(same.id)
        raise RegistryError(
            f"this file is already registered as {same.name!r} (id {same.id}); name it "
            f"registry:{same.name}"
        )
    return None


def register_checkpoint(
    engine: Engine,
    path: str | Path,
    *,
    name: str | None = None,
    source: str = "file",
    dataset: str | None = None,
    dataset_sha256: str | None = None,
    recipe: dict[str, Any] | None = None,
    copy: bool = True,
    confine: bool = True,
) -> int:
    """Register the checkpoint file at ``path``; returns its entry's id.

    The file is read and checked (:func:`policies.checkpoint.load_checkpoint`; its dimensions
    must fit the task its provenance names) and, with ``copy``, copied into the registry folder
    as ``<name>.pt`` (a file already in that folder stays where it is). ``confine``: ``path``
    must lie inside the checkpoint folders (what the admin page registers; the command line
    passes False); without ``copy`` it always must, since studies will load it from there.
    ``name`` defaults to the file's stem and the first 8 digits of its SHA-256. The row gets the
    task, policy kind, final loss, code and library versions from the provenance, and
    ``recipe`` (default: its steps, seed and config overrides); ``dataset_sha256`` defaults to
    the provenance's demo file SHA-256.

    The same file again (same SHA-256 and name, or no name given) returns the existing id; a
    name that another file has, or a new name for a file already registered, is a
    :class:`RegistryError`, as is a missing, corrupt or unfit file.
    """
    if source not in REGISTERED_SOURCES:
        raise RegistryError(
            f"unknown source {source!r}; expected one of {list(REGISTERED_SOURCES)} (shipped "
            "checkpoints register themselves)"
        )
    name_given = name is not None
    if name is not None:
        check_name(name)
        if source != "shipped" and name in shipped_files():
            raise RegistryError(f"{name!r} is the name of a shipped checkpoint; choose another")
    registry = engine_registry_dir(engine)
    roots = checkpoint_roots(registry)
    try:
        if confine or not copy:
            resolved = confine_checkpoint(path, roots)
        else:
            resolved = Path(path).expanduser().resolve()
    except CheckpointError as exc:
        raise RegistryError(str(exc)) from None
    if not resolved.is_file():
        raise RegistryError(f"checkpoint not found: {resolved}")
    sha256 = file_sha256(resolved)
    if name is None:
        stem = resolved.stem if CHECKPOINT_NAME.match(resolved.stem) else "checkpoint"
        name = check_name(f"{stem[:110]}-{sha256[:8]}")
    with read_transaction(engine) as db:
        found = _existing(db, name, sha256, name_given)
    if found is not None:
        return found
    task, kind, prov, made_recipe = _provenance(resolved)
    made = False
    dest = resolved
    if copy and not resolved.is_relative_to(registry.resolve()):
        dest = registry.resolve() / f"{name}.pt"
        made = _copy_into(resolved, dest, sha256)
    row = PolicyCheckpoint(
        name=name,
        task=task,
        kind=kind,
        path=str(dest),
        sha256=sha256,
        source=source,
        dataset=dataset,
        dataset_sha256=dataset_sha256 or prov.get("demo_sha256"),
        recipe=recipe if recipe is not None else made_recipe,
        final_loss=None if prov.get("final_loss") is None else float(prov["final_loss"]),
        code_version=None if prov.get("code_version") is None else str(prov["code_version"])[:80],
        libraries=dict(prov.get("libraries") or {}),
        evaluation_status="pending",
    )
    try:
        with transaction(engine) as db:
            db.add(row)
            db.flush()
            return int(row.id)
    except sa_exc.IntegrityError:  # the same name, registered at this moment by another caller
        if made:
            dest.unlink(missing_ok=True)
        with read_transaction(engine) as db:
            found = _existing(db, name, sha256, name_given=True)
        if found is None:
            raise RegistryError(f"{name!r} could not be registered; try again") from None
        return found


def register_shipped(engine: Engine) -> list[int]:
    """Make every shipped checkpoint (``policies/checkpoints/``, ``epsilon/`` too) an entry
    with source ``shipped`` pointing at the shipped file (not copied); returns their ids.

    Idempotent and cheap when nothing changed (one SHA-256 per file; torch is imported only for
    a file not registered yet). A shipped file whose content changed (a new release) gets its
    entry updated and its evaluation reset; studies stored with the old SHA-256 then refuse to
    run it, which is the point of storing it.
    """
    ids = []
    for name, path in shipped_files().items():
        sha256 = file_sha256(path)
        with read_transaction(engine) as db:
            row = db.scalar(select(PolicyCheckpoint).where(PolicyCheckpoint.name == name))
            current = None if row is None else (row.id, row.sha256, row.path, row.source)
        if current is not None and current[3] != "shipped":
            raise RegistryError(
                f"the shipped checkpoint {name!r} cannot be registered: entry {current[0]} has "
                "that name; delete or rename it"
            )
        if current is not None and current[1] == sha256:
            if current[2] != str(path):  # the installation moved
                with transaction(engine) as db:
                    moved = db.get(PolicyCheckpoint, current[0])
                    if moved is not None:
                        moved.path = str(path)
            ids.append(int(current[0]))
            continue
        task, kind, prov, recipe = _provenance(path)
        values = {
            "task": task,
            "kind": kind,
            "path": str(path),
            "sha256": sha256,
            "source": "shipped",
            "dataset": None,
            "dataset_sha256": prov.get("demo_sha256"),
            "recipe": recipe,
            "final_loss": None if prov.get("final_loss") is None else float(prov["final_loss"]),
            "code_version": None
            if prov.get("code_version") is None
            else str(prov["code_version"])[:80],
            "libraries": dict(prov.get("libraries") or {}),
            "evaluation_status": "pending",
            "evaluation": None,
        }
        try:
            with transaction(engine) as db:
                row = db.scalar(select(PolicyCheckpoint).where(PolicyCheckpoint.name == name))
                if row is None:
                    row = PolicyCheckpoint(name=name, **values)
                    db.add(row)
                elif row.sha256 != sha256:
                    for key, value in values.items():
                        setattr(row, key, value)
                db.flush()
                ids.append(int(row.id))
        except sa_exc.IntegrityError:  # another server registered it at this moment
            with read_transaction(engine) as db:
                ids.append(
                    int(db.scalar(select(PolicyCheckpoint.id).where(PolicyCheckpoint.name == name)))
                )
    return ids


# ----------------------------------------------------------------------------- reading
def list_checkpoints(
    engine: Engine, task: str | None = None, kind: str | None = None
) -> list[CheckpointInfo]:
    """The registered checkpoints (of ``task`` / policy ``kind`` when given), by task, then
    shipped before the others, then by id. An unknown task or kind is a :class:`RegistryError`."""
    from sim.tasks import TASK_NAMES

    if task is not None and task not in TASK_NAMES:
        raise RegistryError(f"unknown task {task!r}; expected one of {list(TASK_NAMES)}")
    if kind is not None and kind not in KINDS:
        raise RegistryError(f"unknown policy kind {kind!r}; expected one of {list(KINDS)}")
    q = select(PolicyCheckpoint)
    if task is not None:
        q = q.where(PolicyCheckpoint.task == task)
    if kind is not None:
        q = q.where(PolicyCheckpoint.kind == kind)
    with read_transaction(engine) as db:
        rows = [CheckpointInfo.of(r) for r in db.scalars(q)]
    return sorted(rows, key=lambda c: (c.task, c.source != "shipped", c.id))


def _find(db: Any, id_or_name: int | str) -> PolicyCheckpoint:
    from study.models import MAX_ID

    row = None
    if isinstance(id_or_name, int) or str(id_or_name).isdigit():
        if 1 <= int(id_or_name) <= MAX_ID:
            row = db.get(PolicyCheckpoint, int(id_or_name))
    else:
        row = db.scalar(select(PolicyCheckpoint).where(PolicyCheckpoint.name == str(id_or_name)))
    if row is None:
        raise UnknownCheckpointError(f"no registered checkpoint {id_or_name!r}")
    return row


def get_checkpoint(engine: Engine, id_or_name: int | str) -> CheckpointInfo:
    """The entry with id ``id_or_name`` (an int, or a string of digits) or that name;
    :class:`UnknownCheckpointError` when there is none."""
    with read_transaction(engine) as db:
        return CheckpointInfo.of(_find(db, id_or_name))


def studies_using(engine: Engine, path: str | Path) -> list[int]:
    """The ids of the studies whose stored config (any condition, practice too) names the
    checkpoint file ``path`` (compared after resolving both)."""
    target = Path(path).resolve()
    out = []
    with read_transaction(engine) as db:
        for study_id, config in db.execute(select(Study.id, Study.config).order_by(Study.id)):
            conditions = [
                *config.get("conditions", []),
                config.get("practice", {}).get("condition"),
            ]
            for cond in conditions:
                given = (cond or {}).get("checkpoint")
                if given and registry_name(given) is None and Path(given).resolve() == target:
                    out.append(int(study_id))
                    break
    return out


def delete_checkpoint(engine: Engine, id_or_name: int | str) -> CheckpointInfo:
    """Remove an entry (and its copy in the registry folder, unless another entry names that
    file); returns what was removed. Refused with :class:`CheckpointInUseError` while a study's
    stored config names its file, and for a shipped checkpoint (part of the code)."""
    info = get_checkpoint(engine, id_or_name)
    if info.source == "shipped":
        raise RegistryError(f"{info.name!r} is a shipped checkpoint: it cannot be deleted")
    users = studies_using(engine, info.path)
    if users:
        raise CheckpointInUseError(
            f"checkpoint {info.name!r} is used by {'study' if len(users) == 1 else 'studies'} "
            f"{', '.join(map(str, users))}: it cannot be deleted while a study names it"
        )
    with transaction(engine) as db:
        row = db.get(PolicyCheckpoint, info.id)
        if row is not None:
            db.delete(row)
        others = db.scalar(
            select(PolicyCheckpoint.id).where(
                PolicyCheckpoint.path == info.path, PolicyCheckpoint.id != info.id
            )
        )
    path = Path(info.path)
    if others is None and path.is_relative_to(engine_registry_dir(engine).resolve()):
        path.unlink(missing_ok=True)
    return info


# ----------------------------------------------------------------------------- evaluation jobs
def evaluation_batches(repeats: int) -> int:
    """How many batches (one repeat of one condition each) an evaluation of ``repeats`` runs:
    a job's ``total_steps``."""
    return len(EVALUATED) * repeats


def queue_evaluation(
    engine: Engine,
    checkpoint_id: int,
    *,
    episodes: int = DEFAULT_EPISODES,
    repeats: int = DEFAULT_REPEATS,
    seed: int = 0,
) -> int:
    """Queue an automatic evaluation of ``checkpoint_id`` for the background job runner: a
    ``training_job`` row of kind ``evaluate`` with status ``queued`` and ``recipe`` = episodes,
    repeats, seed (the runner calls :func:`study.registry_eval.evaluate_checkpoint` with them);
    returns the job's id. While one is queued or running for that checkpoint its id is
    returned instead (pressing "evaluate" twice queues one)."""
    for n, what in ((episodes, "episodes"), (repeats, "repeats")):
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise RegistryError(f"{what} must be a whole number >= 1, got {n!r}")
    with transaction(engine) as db:
        row = _find(db, checkpoint_id)
        waiting = db.scalar(
            select(TrainingJob.id).where(
                TrainingJob.kind == "evaluate",
                TrainingJob.checkpoint_id == row.id,
                TrainingJob.status.in_(("queued", "running")),
            )
        )
        if waiting is not None:
            return int(waiting)
        job = TrainingJob(
            kind="evaluate",
            task=row.task,
            dataset=row.dataset or "",
            recipe={"episodes": episodes, "repeats": repeats, "seed": seed},
            status="queued",
            total_steps=evaluation_batches(repeats),
            checkpoint_id=row.id,
        )
        db.add(job)
        db.flush()
        return int(job.id)


def evaluation_jobs(engine: Engine) -> dict[int, str]:
    """``{checkpoint id: status}`` of the evaluations queued or running now."""
    with read_transaction(engine) as db:
        rows = db.execute(
            select(TrainingJob.checkpoint_id, TrainingJob.status).where(
                TrainingJob.kind == "evaluate",
                TrainingJob.status.in_(("queued", "running")),
                TrainingJob.checkpoint_id.is_not(None),
            )
        ).all()
    return {int(cid): status for cid, status in rows}
