"""Reading a LeRobotDataset v3.0 directory — ours or anyone's — as a demo set.

Only the state-based part is read: ``observation.state``, ``action`` and the other numeric
scalar or vector features (they become :attr:`sim.demos.Demos.extras`); images, videos and
strings are skipped. Every defect raises :class:`sim.demos.DemoFileError` naming the directory.
"""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from sim.demos import DemoFileError, Demos
from sim.instructions import goal_from_text, instruction
from sim.lerobot.layout import (
    DEFAULT_FEATURES,
    DISCO_FORMAT,
    DISCO_PATH,
    INFO_PATH,
    TASKS_PATH,
    TIMESTAMP_TOLERANCE_S,
)
from sim.tasks import TaskSpec, UnknownTaskError, task_spec

_CORE = ("observation.state", "action")


class _Reading:
    """One read of one directory: its path for messages, and the steps of the read."""

    def __init__(self, root: Path) -> None:
        self.root = root

    def error(self, problem: str) -> DemoFileError:
        return DemoFileError(f"LeRobot dataset {self.root}: {problem}")

    def json(self, rel: str, required: bool) -> dict[str, Any] | None:
        path = self.root / rel
        if not path.is_file():
            if required:
                raise self.error(f"lacks {rel}")
            return None
        try:
            obj = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise self.error(f"{rel} is unreadable: {exc}") from None
        if not isinstance(obj, dict):
            raise self.error(f"{rel} does not hold a JSON object")
        return obj

    def table(self, path: Path, columns: list[str] | None = None) -> pa.Table:
        rel = path.relative_to(self.root).as_posix()
        if not path.is_file():
            raise self.error(f"lacks {rel}")
        try:
            names = pq.read_schema(path).names
            missing = [c for c in columns or [] if c not in names]
            if missing:
                raise self.error(f"{rel} lacks the columns {missing}")
            return pq.read_table(path, columns=columns)
        except (pa.ArrowException, OSError) as exc:
            raise self.error(f"{rel} is unreadable (truncated or not parquet): {exc}") from None

    def tables(self, folder: str, columns: list[str] | None = None) -> pa.Table:
        """Every ``folder/*/*.parquet`` in path order (as LeRobot loads them), concatenated."""
        files = sorted((self.root / folder).glob("*/*.parquet"))
        if not files:
            raise self.error(f"has no {folder}/*/*.parquet files")
        parts = [self.table(f, columns) for f in files]
        if columns is None:  # the episodes: leave out the statistics
            parts = [
                t.select([c for c in t.column_names if not c.startswith("stats/")]) for t in parts
            ]
        try:
            return pa.concat_tables(parts)
        except pa.ArrowInvalid as exc:
            raise self.error(f"the files in {folder}/ have different columns: {exc}") from None

    def values(self, table: pa.Table, name: str, width: int) -> np.ndarray:
        """A column as ``(T,)`` (width 1) or ``(T, width)``, from a scalar or list column."""
        col = table.column(name).combine_chunks()
        if col.null_count:
            raise self.error(f"column {name!r} has missing values")
        listed = pa.types.is_fixed_size_list(col.type) or pa.types.is_list(col.type)
        item = col.type.value_type if listed else col.type
        if not (
            pa.types.is_integer(item) or pa.types.is_floating(item) or pa.types.is_boolean(item)
        ):
            raise self.error(f"column {name!r} holds {col.type}, not numbers")
        if listed:
            lengths = pc.list_value_length(col).to_numpy(zero_copy_only=False)
            if np.any(lengths != width):
                raise self.error(f"column {name!r} holds lists that are not {width} long")
            flat = col.flatten().to_numpy(zero_copy_only=False).reshape(len(col), width)
            return flat[:, 0] if width == 1 else flat
        if width != 1:
            raise self.error(f"column {name!r} holds scalars, but its feature has {width} values")
        return col.to_numpy(zero_copy_only=False)


def read_lerobot(path: Path, task: str | None = None) -> Demos:
    """Read the LeRobotDataset v3 directory ``path`` (layout: :mod:`sim.lerobot`) as demos.

    ``task``: the task the set holds. Ours name it in ``meta/disco.json`` (then ``task``, if
    given, must agree); a foreign set needs it. The state and action sizes and the frame rate
    must be the task's. Goals come from our ``goal`` column, else from each episode's
    natural-language task matched to the task's instructions (:mod:`sim.instructions`); seeds
    and outcomes from our ``seed`` / ``outcome`` columns, else -1 and ``"unknown"``.
    """
    r = _Reading(Path(path))
    if not r.root.is_dir():
        raise DemoFileError(f"LeRobot dataset {r.root} not found (no such directory)")
    info = r.json(INFO_PATH, required=True)
    _check_version(r, info)
    disco = r.json(DISCO_PATH, required=False)
    spec, meta = _task_and_meta(r, info, disco, task)
    features = _check_features(r, info, spec, disco is not None)
    extras = [k for k, ft in features.items() if k not in _CORE and _numeric_vector(ft)]
    extras = [k for k in extras if k not in DEFAULT_FEATURES]
    frames = r.tables("data", [*_CORE, *extras, *DEFAULT_FEATURES])
    episodes = r.tables("meta/episodes")
    if "episode_index" not in episodes.column_names:
        raise r.error("the episodes in meta/episodes/ lack the column 'episode_index'")
    episodes = episodes.sort_by("episode_index")
    ends = _check_frames(r, info, frames, episodes)
    width = {k: int(features[k]["shape"][0]) for k in (*_CORE, *extras)}
    obs = r.values(frames, "observation.state", width["observation.state"]).astype(np.float32)
    actions = r.values(frames, "action", width["action"]).astype(np.float32)
    if not (np.isfinite(obs).all() and np.isfinite(actions).all()):
        raise r.error("observation.state or action holds NaN or inf")
    ndims = (disco or {}).get("extras", {})
    extra_values = {}
    for name in extras:
        arr = r.values(frames, name, width[name])
        extra_values[name] = arr[:, None] if arr.ndim == 1 and _ndim(ndims, name) == 2 else arr
    n_ep = len(ends)
    seeds = _episode_column(r, episodes, "seed") or [-1] * n_ep
    outcomes = _episode_column(r, episodes, "outcome") or ["unknown"] * n_ep
    meta.setdefault("episodes", n_ep)
    return Demos(
        obs=obs,
        actions=actions,
        episode_ends=ends,
        goals=np.asarray(_goals(r, spec, episodes), dtype=str),
        seeds=np.asarray(seeds, dtype=np.int64),
        outcomes=np.asarray(outcomes, dtype=str),
        meta=meta,
        extras=extra_values,
    )


def _check_version(r: _Reading, info: dict[str, Any]) -> None:
    version = str(info.get("codebase_version"))
    match = re.fullmatch(r"v(\d+)\.(\d+)", version)
    if match is None or int(match.group(1)) != 3:
        raise r.error(
            f"has codebase_version {version!r}; only v3 datasets are read (LeRobot converts "
            "v2.1 ones with lerobot.scripts.convert_dataset_v21_to_v30)"
        )


def _task_and_meta(
    r: _Reading, info: dict[str, Any], disco: dict[str, Any] | None, task: str | None
) -> tuple[TaskSpec, dict[str, Any]]:
    if disco is not None:
        if disco.get("format") != DISCO_FORMAT or not isinstance(disco.get("meta"), dict):
            raise r.error(f"{DISCO_PATH} is not in the format {DISCO_FORMAT!r}")
        meta = dict(disco["meta"])
        held = meta.get("task")
        if task is not None and held is not None and held != task:
            raise r.error(f"holds task {held!r}, not {task!r}")
        name = held if held is not None else task
    else:
        name = task
        meta = {"source": "lerobot", "robot_type": info.get("robot_type"), "fps": info.get("fps")}
    if name is None:
        raise r.error(
            f"is not a disco-study dataset (no {DISCO_PATH}), so the task it holds must be named "
            "(read_lerobot's task, the command's --task)"
        )
    try:
        spec = task_spec(name)
    except UnknownTaskError as exc:
        raise r.error(str(exc)) from None
    meta["task"] = name
    meta.setdefault("obs_fields", list(spec.obs_fields))
    meta.setdefault("action_fields", list(spec.action_fields))
    return spec, meta


def _episode_column(r: _Reading, episodes: pa.Table, name: str) -> list[Any] | None:
    """One of our per-episode columns as a list (None if the set lacks it)."""
    if name not in episodes.column_names:
        return None
    column = episodes.column(name)
    if column.null_count:
        raise r.error(f"the episodes' column {name!r} has missing values")
    return column.to_pylist()


def _numeric_vector(ft: Any) -> bool:
    """A feature stored as numbers in the data files: numeric dtype, shape (k,)."""
    if not isinstance(ft, dict) or len(ft.get("shape") or ()) != 1:
        return False
    if not isinstance(ft.get("dtype"), str):
        return False
    try:
        return np.dtype(ft.get("dtype")).kind in "biuf"
    except TypeError:  # image, video, string, language
        return False


def _ndim(ndims: Any, name: str) -> int:
    entry = ndims.get(name) if isinstance(ndims, dict) else None
    return int(entry.get("ndim", 1)) if isinstance(entry, dict) else 1


def _check_features(
    r: _Reading, info: dict[str, Any], spec: TaskSpec, ours: bool
) -> dict[str, Any]:
    features = info.get("features")
    if not isinstance(features, dict):
        raise r.error(f"{INFO_PATH} has no features")
    for key, fields in (("observation.state", spec.obs_fields), ("action", spec.action_fields)):
        ft = features.get(key)
        if ft is None:
            raise r.error(f"has no {key!r} feature (a demo set needs observation.state and action)")
        if not _numeric_vector(ft) or np.dtype(ft["dtype"]).kind != "f":
            raise r.error(f"feature {key!r} is not a float vector: {ft}")
        if list(ft["shape"]) != [len(fields)]:
            raise r.error(
                f"feature {key!r} has shape {ft['shape']}, but task {spec.name} has "
                f"{len(fields)} ({', '.join(fields)})"
            )
        if ours and ft.get("names") != list(fields):
            raise r.error(f"feature {key!r} names {ft.get('names')}, not task {spec.name}'s fields")
    fps = info.get("fps")
    want = 1.0 / spec.control_dt
    if not isinstance(fps, int | float) or abs(float(fps) - want) > 1e-6:
        raise r.error(
            f"runs at fps {fps!r}, but task {spec.name} runs at {want:g} "
            f"(control_dt {spec.control_dt} s)"
        )
    return features


def _check_frames(
    r: _Reading, info: dict[str, Any], frames: pa.Table, episodes: pa.Table
) -> np.ndarray:
    """Check the frames against the episodes (sorted by index) and info.json; returns the
    episode ends."""
    need = ["episode_index", "length", "dataset_from_index", "dataset_to_index"]
    missing = [c for c in need if c not in episodes.column_names]
    if missing:
        raise r.error(f"the episodes in meta/episodes/ lack the columns {missing}")
    if any(episodes.column(c).null_count for c in need):
        raise r.error(f"the episodes' columns {need} have missing values")
    ep = {c: episodes.column(c).to_numpy(zero_copy_only=False) for c in need}
    n_ep, n = episodes.num_rows, frames.num_rows
    if info.get("total_episodes") != n_ep or info.get("total_frames") != n:
        raise r.error(
            f"{INFO_PATH} counts {info.get('total_episodes')} episodes and "
            f"{info.get('total_frames')} frames, the files hold {n_ep} and {n}"
        )
    starts, ends, lengths = ep["dataset_from_index"], ep["dataset_to_index"], ep["length"]
    if (
        n_ep == 0
        or not np.array_equal(ep["episode_index"], np.arange(n_ep))
        or starts[0] != 0
        or ends[-1] != n
        or not np.array_equal(starts[1:], ends[:-1])
        or not np.array_equal(ends - starts, lengths)
        or np.any(lengths <= 0)
    ):
        raise r.error("the episodes' from / to indices and lengths do not tile the frames")
    col = {c: frames.column(c).to_numpy(zero_copy_only=False) for c in DEFAULT_FEATURES}
    frame_index = np.arange(n) - np.repeat(starts, lengths)
    if (
        not np.array_equal(col["index"], np.arange(n))
        or not np.array_equal(col["episode_index"], np.repeat(np.arange(n_ep), lengths))
        or not np.array_equal(col["frame_index"], frame_index)
    ):
        raise r.error("the frames' index, episode_index and frame_index do not match the episodes")
    late = np.abs(col["timestamp"] - frame_index / float(info["fps"])) > TIMESTAMP_TOLERANCE_S
    if np.any(late):
        raise r.error(f"{int(late.sum())} timestamps are not frame_index / fps")
    n_tasks = r.table(r.root / TASKS_PATH, ["task_index"]).num_rows if n_ep else 0
    if info.get("total_tasks") != n_tasks or np.any(
        (col["task_index"] < 0) | (col["task_index"] >= n_tasks)
    ):
        raise r.error(f"the frames' task_index does not fit {TASKS_PATH} ({n_tasks} tasks)")
    return ends.astype(np.int64)


def _goals(r: _Reading, spec: TaskSpec, episodes: pa.Table) -> list[str]:
    """Each episode's goal (the episodes sorted by index)."""
    goals = _episode_column(r, episodes, "goal")
    if goals is not None:
        for i, goal in enumerate(goals):
            if goal not in spec.goals:
                raise r.error(f"episode {i}'s goal {goal!r} is not a goal of task {spec.name}")
        return goals
    if "tasks" not in episodes.column_names:
        raise r.error("the episodes carry neither a 'goal' nor a 'tasks' column")
    goals = []
    for i, texts in enumerate(episodes.column("tasks").to_pylist()):
        texts = texts or []
        found = {goal_from_text(spec.name, str(t)) for t in texts}
        if len(found) != 1 or None in found:
            known = [instruction(spec.name, g) for g in spec.goals]
            raise r.error(
                f"episode {i}'s tasks {texts} are not one of task {spec.name}'s instructions "
                f"{known} (or goal names), and the episodes carry no 'goal' column"
            )
        goals.append(found.pop())
    return goals
