"""The code and library versions stamped into every artefact (demos, checkpoints, results)."""

from __future__ import annotations

import subprocess
from functools import cache
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path


@cache
def code_version() -> str:
    """``<package version>+g<commit>[.dirty]`` when run from a git checkout, else the version."""
    try:
        base = version("disco-study")
    except PackageNotFoundError:
        base = "0+unknown"
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():  # an installed wheel: site-packages is no checkout
        return base
    try:
        sha = subprocess.run(
            ["git", "-C", str(root), "rev-parse", "--short", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return base
    return f"{base}+g{sha}{'.dirty' if dirty else ''}" if sha else base


#: The libraries whose numerics decide what a recording or a training run produces: MuJoCo and
#: mink (with its QP solver) step the arm, numpy draws the noise, torch trains the network.
NUMERIC_LIBRARIES = ("numpy", "mujoco", "mink", "qpsolvers", "daqp", "torch")


@cache
def library_versions() -> dict[str, str]:
    """Installed versions of :data:`NUMERIC_LIBRARIES` (``"missing"`` for one not installed).

    Recorded beside :func:`code_version` because a fresh install of a newer MuJoCo or mink can
    change a demo file made with the same command and seed (measured: the Drawers demos).
    """
    out: dict[str, str] = {}
    for name in NUMERIC_LIBRARIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = "missing"
    return out
