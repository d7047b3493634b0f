"""Registered checkpoints in study configs: ``checkpoint = "registry:NAME"`` resolved.

:func:`resolve_study_checkpoints` (called where a study is created or edited,
:mod:`study.store`) replaces each copilot condition's ``registry:NAME`` with that entry's file
path and SHA-256 (``checkpoint_sha256``), so the stored study says exactly which weights it runs
and its trials refuse a file that changed since. A checkpoint for another task, or of the wrong
policy kind for the condition's copilot (DiSCo: diffusion, State-Based: state-based), is a
:class:`~study.errors.StudyConfigError` naming the condition; registration already checked that
the policy's sizes fit its task. A condition that names a registered file by its path gets the
same checks and its SHA-256 too; an unregistered path is left to the checkpoint folders' check.
:func:`resolve_with` does the same against entries already read (the study form).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from pathlib import Path

from sqlalchemy import Engine

from policies.checkpoint_paths import file_sha256, policy_kind_for, registry_name
from study.config import ConditionConfig, StudyConfig
from study.errors import StudyConfigError
from study.registry import CheckpointInfo, list_checkpoints, register_shipped, shipped_files

Finder = Callable[[str], CheckpointInfo | None]


def _fit(where: str, info: CheckpointInfo, cond: ConditionConfig, task: str) -> str | None:
    """Why ``info`` cannot serve ``cond`` in a study of ``task`` (None: it can)."""
    want = policy_kind_for(cond.copilot)
    who = "DiSCo" if cond.copilot == "disco" else "State-Based"
    if info.task != task:
        return (
            f"{where}.checkpoint: registered checkpoint {info.name!r} was trained for task "
            f"{info.task!r}, not this study's {task!r}"
        )
    if info.kind != want:
        return (
            f"{where}.checkpoint: {who} needs a {want} checkpoint; registered checkpoint "
            f"{info.name!r} holds a {info.kind} policy"
        )
    if cond.checkpoint_sha256 is not None and cond.checkpoint_sha256 != info.sha256:
        return (
            f"{where}.checkpoint_sha256: {cond.checkpoint_sha256[:12]}… is not the SHA-256 of "
            f"registered checkpoint {info.name!r} ({info.sha256[:12]}…)"
        )
    return None


def resolve_with(
    config: StudyConfig,
    by_name: Finder,
    by_path: Finder,
    *,
    verify_files: bool = True,
) -> StudyConfig:
    """``config`` with each copilot condition's ``registry:NAME`` replaced by that entry's
    path and SHA-256, and a path that is a registered file given its SHA-256; each checked to
    fit (task, policy kind). ``by_name`` / ``by_path`` find entries (None: not registered);
    ``verify_files``: the file must still have the entry's SHA-256. Raises
    :class:`StudyConfigError` naming every condition at fault."""
    problems: list[str] = []

    def change(where: str, cond: ConditionConfig) -> ConditionConfig:
        if cond.copilot == "none" or cond.checkpoint is None:
            return cond
        name = registry_name(cond.checkpoint)
        if name is not None:
            info = by_name(name)
            if info is None:
                problems.append(
                    f"{where}.checkpoint: no registered checkpoint {name!r} (see `disco "
                    "checkpoints list` or the admin page's Checkpoints)"
                )
                return cond
        else:
            try:
                info = by_path(str(Path(cond.checkpoint).resolve()))
            except (OSError, RuntimeError, ValueError):
                info = None
            if info is None:
                return cond  # an unregistered path: checked against the folders as before
        problem = _fit(where, info, cond, config.task)
        if problem is None and verify_files:
            try:
                same = file_sha256(info.path) == info.sha256
            except OSError:
                same = False
            if not same:
                problem = (
                    f"{where}.checkpoint: the file of registered checkpoint {info.name!r} "
                    f"({info.path}) is missing or changed since it was registered"
                )
        if problem is not None:
            problems.append(problem)
            return cond
        return cond.model_copy(update={"checkpoint": info.path, "checkpoint_sha256": info.sha256})

    out = config.with_conditions(change)
    if problems:
        raise StudyConfigError("invalid study config: " + "; ".join(problems))
    return out


def finders(entries: Iterable[CheckpointInfo]) -> tuple[Finder, Finder]:
    """``(by_name, by_path)`` over a list of entries (what the study form already read)."""
    names = {e.name: e for e in entries}
    paths: dict[str, CheckpointInfo] = {}
    for e in names.values():
        paths.setdefault(str(Path(e.path).resolve()), e)
    return names.get, paths.get


def resolve_study_checkpoints(engine: Engine, config: StudyConfig) -> StudyConfig:
    """:func:`resolve_with` against ``engine``'s registry (what creating or editing a study
    stores). A shipped checkpoint's name works before the server ever ran: a name not found
    registers the shipped checkpoints first."""
    named = [
        c.checkpoint for _, c in config.named_conditions() if c.copilot != "none" and c.checkpoint
    ]
    if not named:
        return config
    wanted = [registry_name(c) for c in named]
    entries = list_checkpoints(engine)
    known = {e.name for e in entries}
    if any(n is not None and n not in known and n in shipped_files() for n in wanted):
        register_shipped(engine)
        entries = list_checkpoints(engine)
    by_name, by_path = finders(entries)
    return resolve_with(config, by_name, by_path)
