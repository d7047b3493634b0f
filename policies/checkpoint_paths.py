"""Where policy checkpoints may live, without importing torch (study configs check this).

A study condition names its policy file (``checkpoint = "..."``), and the admin pages show
whether that file is ready. A path that could point anywhere would let whoever writes a study
config probe the server's file system (``/etc/passwd`` shown as "ready") or load a file from
anywhere. So a condition's checkpoint must lie inside one of the *checkpoint folders*
(:func:`checkpoint_roots`): the shipped ``policies/checkpoints/`` and ``$DISCO_CHECKPOINT_DIR``
when set. :func:`confine_checkpoint` is the one check, against any list of folders, made after
symbolic links and ``..`` are resolved; outside them it raises :class:`CheckpointError` and
says nothing about the file (not whether it exists).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from core.settings import env_name, get_settings

CHECKPOINT_DIR_ENV = env_name("checkpoint_dir")
SHIPPED_DIR = Path(__file__).resolve().parent / "checkpoints"


class CheckpointError(ValueError):
    """A checkpoint file that is missing, unreadable, outside the checkpoint folders, or does
    not fit what the caller needs."""


def checkpoint_roots() -> tuple[Path, ...]:
    """The folders a study's checkpoint may be in: the shipped one, then
    ``$DISCO_CHECKPOINT_DIR`` when set (read now, through :mod:`core.settings`)."""
    roots = [SHIPPED_DIR]
    extra = get_settings().checkpoint_dir
    if extra is not None:
        roots.append(extra)
    return tuple(roots)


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
        f"put the file in one of them, or point {CHECKPOINT_DIR_ENV} at its folder"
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
