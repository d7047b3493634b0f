"""The demonstration file format, written by ``disco demos`` and read by training.

One ``.npz`` file (numpy's zip of arrays, compressed) holding every episode back to back, as in
Diffusion Policy's replay buffer:

- ``obs``: float32 ``(T_total, obs_dim)`` — goal-free observations, fields in the task's order;
- ``actions``: float32 ``(T_total, action_dim)`` — the expert's action label for that frame, in
  [-1, 1] (with noise injection, the *executed* action differs; the label stays the expert's);
- ``episode_ends``: int64 ``(E,)`` — exclusive end index of each episode in the two arrays above;
- ``goals``: str ``(E,)``; ``seeds``: int64 ``(E,)``; ``outcomes``: str ``(E,)``;
- ``meta``: a 0-d string array holding JSON: ``format`` (``"disco-demos/1"``), ``task``,
  ``obs_fields``, ``action_fields``, ``seed``, ``episodes``, ``noise``, ``code_version``,
  ``created``;
- optional ``extra.<name>``: the per-frame extras (:attr:`Demos.extras`), ``(T_total,)`` or
  ``(T_total, k)``, numeric or bool, in their own dtype. Readers of ``disco-demos/1`` that
  predate extras ignore these arrays, so the format name is unchanged, and files without them
  load with no extras.

Extras are named as LeRobot features (:mod:`sim.lerobot` writes each as one): ``action.executed``
(the action actually executed — the label plus the executed-action noise, so it differs from
``actions`` when that noise is on; the recorder and sets made by people both carry it),
``disco.t_s`` (loop time since the episode started, s), ``disco.input_seq`` and
``disco.input_t`` (the input sample a frame used and its source's timestamp).

:func:`load_any` reads either format: a file is this one, a directory a LeRobot dataset.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

FORMAT = "disco-demos/1"
EXTRA_PREFIX = "extra."
#: The extra every recorded set carries: the executed action (see the module docstring).
EXECUTED = "action.executed"
#: Feature names an extra may not take: the observation, the label, and LeRobot's own columns.
RESERVED_NAMES = frozenset(
    {
        "observation.state",
        "action",
        "timestamp",
        "frame_index",
        "episode_index",
        "index",
        "task_index",
    }
)


class DemoFileError(ValueError):
    """A demo file that is missing, truncated, or not in this format."""


def extras_problem(extras: dict[str, np.ndarray], n_frames: int) -> str | None:
    """What makes ``extras`` unfit for a set of ``n_frames`` frames, or None if nothing.

    Each extra needs a name that is a usable LeRobot feature name (not empty, no ``/``, not one
    of :data:`RESERVED_NAMES`) and a numeric or bool array of ``n_frames`` rows, 1-D or 2-D.
    """
    for name, value in extras.items():
        if not name or "/" in name or name in RESERVED_NAMES:
            return f"extra name {name!r} is empty, holds '/', or is reserved"
        arr = np.asarray(value)
        if arr.dtype.kind not in "biuf":
            return f"extra {name!r} has dtype {arr.dtype}, not a number or bool"
        if arr.ndim not in (1, 2) or arr.shape[0] != n_frames:
            return f"extra {name!r} has shape {arr.shape}, want ({n_frames},) or ({n_frames}, k)"
    return None


@dataclass
class Demos:
    """Episodes of (observation, action) pairs plus how they were made.

    ``extras``: further per-frame arrays by name, in frame order like ``obs`` (see the module
    docstring for the names in use).
    """

    obs: np.ndarray
    actions: np.ndarray
    episode_ends: np.ndarray
    goals: np.ndarray
    seeds: np.ndarray
    outcomes: np.ndarray
    meta: dict = field(default_factory=dict)
    extras: dict[str, np.ndarray] = field(default_factory=dict)

    @property
    def n_episodes(self) -> int:
        return int(len(self.episode_ends))

    def episode(self, i: int) -> tuple[np.ndarray, np.ndarray]:
        """Observations and actions of episode ``i``."""
        start = 0 if i == 0 else int(self.episode_ends[i - 1])
        end = int(self.episode_ends[i])
        return self.obs[start:end], self.actions[start:end]

    def save(self, path: str | Path) -> Path:
        """Write the set as one ``.npz`` file (the module docstring's layout); returns ``path``."""
        problem = extras_problem(self.extras, len(self.obs))
        if problem:
            raise ValueError(f"cannot save demos to {path}: {problem}")
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        meta = {"format": FORMAT, **self.meta}
        extras = {EXTRA_PREFIX + k: np.asarray(v) for k, v in self.extras.items()}
        with path.open("wb") as fh:
            np.savez_compressed(
                fh,
                obs=self.obs.astype(np.float32),
                actions=self.actions.astype(np.float32),
                episode_ends=self.episode_ends.astype(np.int64),
                goals=np.asarray(self.goals, dtype=str),
                seeds=np.asarray(self.seeds, dtype=np.int64),
                outcomes=np.asarray(self.outcomes, dtype=str),
                meta=np.asarray(json.dumps(meta)),
                **extras,
            )
        return path

    @classmethod
    def from_episodes(
        cls,
        episodes: list[tuple[np.ndarray, np.ndarray]],
        goals: list[str],
        seeds: list[int],
        outcomes: list[str],
        meta: dict,
        extras: list[dict[str, np.ndarray]] | None = None,
    ) -> Demos:
        """One set from per-episode ``(obs, actions)`` pairs and, optionally, per-episode
        extras (the same names in every episode)."""
        lengths = [len(o) for o, _ in episodes]
        names = list(extras[0]) if extras else []
        if extras and any(list(e) != names for e in extras):
            raise ValueError("every episode's extras need the same names")
        return cls(
            obs=np.concatenate([o for o, _ in episodes]).astype(np.float32),
            actions=np.concatenate([a for _, a in episodes]).astype(np.float32),
            episode_ends=np.cumsum(lengths).astype(np.int64),
            goals=np.asarray(goals, dtype=str),
            seeds=np.asarray(seeds, dtype=np.int64),
            outcomes=np.asarray(outcomes, dtype=str),
            meta=meta,
            extras={k: np.concatenate([np.asarray(e[k]) for e in extras]) for k in names},
        )


def load_demos(path: str | Path) -> Demos:
    """Read a demo file, raising :class:`DemoFileError` naming the file for any defect."""
    path = Path(path)
    if not path.is_file():
        raise DemoFileError(f"demo file not found: {path}")
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except (OSError, ValueError, zipfile.BadZipFile, EOFError) as exc:
        raise DemoFileError(f"demo file {path} is corrupt or truncated: {exc}") from None
    required = ("obs", "actions", "episode_ends", "goals", "seeds", "outcomes", "meta")
    missing = [k for k in required if k not in arrays]
    if missing:
        raise DemoFileError(f"demo file {path} lacks arrays {missing}")
    try:
        meta = json.loads(str(arrays["meta"]))
    except json.JSONDecodeError as exc:
        raise DemoFileError(f"demo file {path} has unreadable metadata: {exc}") from None
    if meta.get("format") != FORMAT:
        raise DemoFileError(f"demo file {path} has format {meta.get('format')!r}, want {FORMAT!r}")
    demos = Demos(
        obs=arrays["obs"],
        actions=arrays["actions"],
        episode_ends=arrays["episode_ends"],
        goals=arrays["goals"],
        seeds=arrays["seeds"],
        outcomes=arrays["outcomes"],
        meta=meta,
        extras={k[len(EXTRA_PREFIX) :]: v for k, v in arrays.items() if k.startswith(EXTRA_PREFIX)},
    )
    n = len(demos.obs)
    ends = demos.episode_ends
    if (
        demos.actions.shape[0] != n
        or demos.obs.ndim != 2
        or demos.actions.ndim != 2
        or len(ends) == 0
        or int(ends[-1]) != n
        or np.any(np.diff(ends) <= 0)
        or len(demos.goals) != len(ends)
    ):
        raise DemoFileError(f"demo file {path} is inconsistent (array lengths do not match)")
    if not (np.isfinite(demos.obs).all() and np.isfinite(demos.actions).all()):
        raise DemoFileError(f"demo file {path} contains NaN or inf")
    problem = extras_problem(demos.extras, n)
    if problem:
        raise DemoFileError(f"demo file {path} is inconsistent: {problem}")
    return demos


def load_any(path: str | Path, task: str | None = None) -> Demos:
    """Read a demo set: a directory as a LeRobot dataset (:func:`sim.lerobot.read_lerobot`), a
    file as this module's ``.npz``.

    ``task``: the task the set must hold; a set that names another raises
    :class:`DemoFileError`. A foreign LeRobot dataset names none, so it needs ``task``.
    """
    path = Path(path)
    if path.is_dir():
        from sim.lerobot import read_lerobot  # pyarrow only for datasets that need it

        return read_lerobot(path, task)
    demos = load_demos(path)
    held = demos.meta.get("task")
    if task is not None and held is not None and held != task:
        raise DemoFileError(f"demo file {path} holds task {held!r}, not {task!r}")
    return demos
