"""Where policy checkpoints may live, without importing torch (study configs check this).

A study condition names its policy file (``checkpoint = "..."``), and the admin pages show
whether that file is ready. A path that could point anywhere would let whoever writes a study
config probe the server's file system (``/etc/passwd`` shown as "ready") or load a file from
anywhere. So a condition's checkpoint must lie inside one of the *checkpoint folders*
(:func:`checkpoint_roots`): the shipped ``policies/checkpoints/``, ``$DISCO_CHECKPOINT_DIR``
when set, and the checkpoint registry's folder (``$DISCO_REGISTRY_DIR``, else
``disco-checkpoints/`` beside a SQLite database: :func:`core.settings.registry_dir_for`).
:func:`confine_checkpoint` is the one check, against any list of folders, made after symbolic
links and ``..`` are resolved; outside them it raises :class:`CheckpointError` and says nothing
about the file (not whether it exists).

The registry folder's default depends on the database, which this layer does not know: code
that holds a database passes its folder (``checkpoint_roots(registry_dir)``; the study layer's
:func:`study.registry.engine_checkpoint_roots`); without one the folder of the settings'
``$DISCO_DATABASE_URL`` is used. A condition may also name a registered checkpoint as
``registry:NAME`` (:data:`REGISTRY_PREFIX`); the study layer resolves that to the file's path
and SHA-256 when the study is stored, and :func:`check_sha256` holds the file to it.
"""

from __future__ import annotations

import hashlib
import re
from collections.abc import Sequence
from pathlib import Path

from core.settings import env_name, get_settings, registry_dir_for

CHECKPOINT_DIR_ENV = env_name("checkpoint_dir")
REGISTRY_DIR_ENV = env_name("registry_dir")
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"
REGISTRY_PREFIX = "registry:"
CHECKPOINT_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,119}$")
"""A registered checkpoint's name: letters, digits, ``.``, ``_``, ``-`` (1–120, not starting
with a dot or dash), so ``registry:NAME`` and ``NAME.pt`` are safe everywhere."""


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, outside the checkpoint folders, or does
    not fit what the caller needs."""


def checkpoint_roots(registry_dir: Path | None = None) -> tuple[Path, ...]:
    """The folders a study's checkpoint may be in: the shipped one, ``$DISCO_CHECKPOINT_DIR``
    when set, then the registry folder — ``registry_dir`` when given (the folder of the
    database in use), else :func:`core.settings.registry_dir_for` of the settings (read now)."""
    settings = get_settings()
    roots = [SHIPPED_DIR]
    if settings.checkpoint_dir is not None:
        roots.append(settings.checkpoint_dir)
    roots.append(registry_dir if registry_dir is not None else registry_dir_for(None, settings))
    return tuple(roots)


def registry_name(checkpoint: str | None) -> str | None:
    """``NAME`` of a condition's ``checkpoint = "registry:NAME"``; None for a path (or None)."""
    if checkpoint is None or not checkpoint.startswith(REGISTRY_PREFIX):
        return None
    return checkpoint[len(REGISTRY_PREFIX) :]


def file_sha256(path: str | Path) -> str:
    """The SHA-256 of the file at ``path`` (hex), read in 1 MiB chunks."""
    h = hashlib.sha256()
    with Path(path).open("rb") as fh:
        for chunk in iter(lambda: fh.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def check_sha256(path: Path, expected: str | None) -> Path:
    """``path`` when its content has SHA-256 ``expected`` (None: no check).

    A study stores the SHA-256 of a registered checkpoint with its path, so its trials run the
    weights it was created with; a file replaced since raises :class:`CheckpointError`."""
    if expected is None:
        return path
    try:
        got = file_sha256(path)
    except OSError as exc:
        raise CheckpointError(f"checkpoint {path} cannot be read: {exc.strerror}") from None
    if got != expected:
        raise CheckpointError(
            f"checkpoint {path} has changed since the study stored it (SHA-256 {got[:12]}…, "
            f"the study's {expected[:12]}…): restore that file, or register the new one and "
            "create a new study"
        )
    return path


def confine_checkpoint(path: str | Path, roots: Sequence[Path]) -> Path:
    """``path`` made absolute (a relative one from the working directory) with symbolic links
    and ``..`` resolved, when that lies inside one of ``roots`` (each resolved the same way).

    Raises :class:`CheckpointError` otherwise, naming the folders; the message is the same
    whether or not the file exists.
    """
    folders = ", ".join(str(r) for r in roots) or "none"
    relative = "" if Path(path).is_absolute() else f" (from the working directory {Path.cwd()})"
    refused = CheckpointError(
        f"checkpoint {str(path)!r}{relative} is outside the checkpoint folders ({folders}): "
        f"put the file in one of them (or register it: disco checkpoints register), or point "
        f"{CHECKPOINT_DIR_ENV} at its folder"
    )
    try:
        resolved = Path(path).resolve()
        allowed = [Path(r).resolve() for r in roots]
    except (OSError, RuntimeError, ValueError):  # a link loop, a NUL byte
        raise refused from None
    if any(resolved.is_relative_to(root) for root in allowed):
        return resolved
    raise refused


def policy_kind_for(copilot: str) -> str:
    """The policy a copilot kind runs: DiSCo a sequence model, State-Based a one-step model."""
    return "diffusion" if copilot == "disco" else "state-based"


def default_checkpoint_path(task: str, policy: str) -> Path:
    """Where the checkpoint of ``policy`` for ``task`` lives unless told otherwise.

    ``$DISCO_CHECKPOINT_DIR/<task>-<policy>.pt`` when that variable is set, else the checkpoint
    shipped in the package (``policies/checkpoints/``), made by ``scripts/make_checkpoints.sh``.
    """
    base = get_settings().checkpoint_dir
    return (base or SHIPPED_DIR) / f"{task}-{policy}.pt"
