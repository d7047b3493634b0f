"""Policy checkpoints: one small file per trained policy, loadable with ``weights_only=True``.

The file is ``torch.save`` of a plain dict (tensors, dicts, lists, numbers, strings):

- ``format``: ``"disco-policy/1"``; ``kind``: ``"diffusion"`` or ``"state-based"``;
- ``config``: :class:`DiffusionConfig` as a dict;
- ``normalizer``: the obs/action min-max stats;
- ``state_dict``: the EMA weights of the :class:`DiffusionModel` (no optimizer state);
- ``provenance``: task, demo file sha256, seed, steps, final loss, the loss log as
  ``[(step, loss), …]``, code version, creation time.

Anything wrong with a file — missing, truncated, not a checkpoint, an unknown format version,
the wrong policy kind or dimensions for the caller's task, weights that do not fit the config —
raises :class:`CheckpointError` naming the file. Where checkpoints may live (and the default
file of a task) is :mod:`policies.checkpoint_paths`, which needs no torch.
"""

from __future__ import annotations

import datetime as _dt
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from policies.checkpoint_paths import (  # re-exported: the file format's module names them too
    CHECKPOINT_DIR_ENV,
    SHIPPED_DIR,
    CheckpointError,
    default_checkpoint_path,
    policy_kind_for,
)
from policies.diffusion.configuration import DiffusionConfig
from policies.diffusion.modeling import DiffusionModel, DiffusionPolicy
from policies.files import torch_bytes, write_atomic
from policies.normalize import Normalizer

FORMAT = "disco-policy/1"
__all__ = [
    "CHECKPOINT_DIR_ENV",
    "FORMAT",
    "SHIPPED_DIR",
    "Checkpoint",
    "CheckpointError",
    "default_checkpoint_path",
    "load_checkpoint",
    "policy_kind_for",
    "save_checkpoint",
]


def _now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")


@dataclass
class Checkpoint:
    """A trained policy: config, normalizer stats, EMA weights and where they came from."""

    config: DiffusionConfig
    normalizer: Normalizer
    state_dict: dict[str, torch.Tensor]
    provenance: dict[str, Any] = field(default_factory=dict)
    path: Path | None = None

    @property
    def kind(self) -> str:
        return self.config.kind

    @property
    def task(self) -> str | None:
        return self.provenance.get("task")

    def model(self) -> DiffusionModel:
        """A fresh :class:`DiffusionModel` holding these weights, in eval mode."""
        model = DiffusionModel(self.config)
        model.load_state_dict(self.state_dict, strict=True)
        return model.eval()

    def policy(self, *, fast: bool = True, threads: int | None = None) -> DiffusionPolicy:
        """The :class:`DiffusionPolicy` for these weights (fast = frozen TorchScript body)."""
        return DiffusionPolicy(
            self.config, self.normalizer, self.model(), fast=fast, threads=threads
        )

    def save(self, path: str | Path) -> Path:
        return save_checkpoint(path, self)


def save_checkpoint(path: str | Path, checkpoint: Checkpoint) -> Path:
    """Write ``checkpoint`` to ``path`` whole or not at all (parents created); returns the path.
    A failed write raises :class:`policies.files.WriteError` ("out of disk space writing PATH"
    on a full disk) and leaves no partial file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    prov = dict(checkpoint.provenance)
    prov.setdefault("created", _now())
    payload = {
        "format": FORMAT,
        "kind": checkpoint.config.kind,
        "config": checkpoint.config.to_dict(),
        "normalizer": checkpoint.normalizer.state_dict(),
        "state_dict": {
            k: v.detach().to(torch.float32).clone().contiguous()
            if v.is_floating_point()
            else v.detach().clone()
            for k, v in checkpoint.state_dict.items()
        },
        "provenance": prov,
    }
    write_atomic(path, torch_bytes(payload))
    checkpoint.path = path
    return path


def load_checkpoint(
    path: str | Path,
    *,
    kind: str | None = None,
    obs_dim: int | None = None,
    action_dim: int | None = None,
    task: str | None = None,
) -> Checkpoint:
    """Read and check a checkpoint; the keyword arguments say what the caller requires."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint not found: {path}")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises RuntimeError, EOFError, UnpicklingError, …
        raise CheckpointError(f"checkpoint {path} is corrupt or truncated: {exc}") from None
    if not isinstance(data, dict) or "format" not in data:
        raise CheckpointError(f"{path} is not a disco policy checkpoint")
    if data["format"] != FORMAT:
        raise CheckpointError(
            f"checkpoint {path} has format {data['format']!r}; this code reads {FORMAT!r}"
        )
    missing = [
        k for k in ("kind", "config", "normalizer", "state_dict", "provenance") if k not in data
    ]
    if missing:
        raise CheckpointError(f"checkpoint {path} lacks {missing}")
    try:
        config = DiffusionConfig.from_dict(dict(data["config"]))
        normalizer = Normalizer.from_state_dict(data["normalizer"])
    except (ValueError, TypeError) as exc:
        raise CheckpointError(f"checkpoint {path} has a bad config or normalizer: {exc}") from None
    if data["kind"] != config.kind:
        raise CheckpointError(f"checkpoint {path}: kind {data['kind']!r} != config {config.kind!r}")
    prov = dict(data["provenance"])
    if kind is not None and config.kind != kind:
        raise CheckpointError(
            f"checkpoint {path} holds a {config.kind!r} policy, but a {kind!r} policy is needed"
        )
    if obs_dim is not None and config.obs_dim != obs_dim:
        raise CheckpointError(
            f"checkpoint {path} expects obs_dim {config.obs_dim}, the task has {obs_dim}"
        )
    if action_dim is not None and config.action_dim != action_dim:
        raise CheckpointError(
            f"checkpoint {path} expects action_dim {config.action_dim}, the task has {action_dim}"
        )
    if task is not None and prov.get("task") not in (None, task):
        raise CheckpointError(
            f"checkpoint {path} was trained for task {prov.get('task')!r}, not {task!r}"
        )
    if normalizer.obs.dim != config.obs_dim or normalizer.action.dim != config.action_dim:
        raise CheckpointError(f"checkpoint {path}: normalizer dims do not match its config")
    ckpt = Checkpoint(config, normalizer, dict(data["state_dict"]), prov, path)
    try:
        ckpt.model()
    except (RuntimeError, ValueError) as exc:
        raise CheckpointError(f"checkpoint {path}: weights do not fit its config: {exc}") from None
    return ckpt
