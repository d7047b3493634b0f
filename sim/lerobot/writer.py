"""Writing a demo set as a LeRobotDataset v3.0 directory (the layout: :mod:`sim.lerobot`)."""

from __future__ import annotations

import json
import secrets
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq

from sim.demos import EXECUTED, Demos, extras_problem
from sim.instructions import instruction
from sim.lerobot.layout import (
    CHUNKS_SIZE,
    CODEBASE_VERSION,
    DATA_FILES_SIZE_IN_MB,
    DATA_PATH,
    DEFAULT_FEATURES,
    DISCO_FORMAT,
    DISCO_PATH,
    EPISODES_PATH,
    INFO_PATH,
    LEROBOT_REVISION,
    STAT_NAMES,
    STATS_PATH,
    TASKS_PATH,
    VIDEO_FILES_SIZE_IN_MB,
    feature_stats,
    file_indices,
)
from sim.tasks import TaskSpec, task_spec


def write_lerobot(
    demos: Demos,
    out: Path,
    *,
    fps: float | None = None,
    robot_type: str | None = None,
    data_files_size_in_mb: int = DATA_FILES_SIZE_IN_MB,
) -> Path:
    """Write ``demos`` as a LeRobotDataset v3.0 directory ``out``; returns ``out``.

    ``fps``: the rate the frames were recorded at (default: the task's 1 / control_dt; LeRobot
    stores an integer, and :func:`sim.lerobot.read_lerobot` reads only sets at the task's rate);
    ``robot_type``: default the task's (:class:`sim.tasks.TaskSpec`); ``data_files_size_in_mb``:
    where a data file is closed and the next begun. ``out`` must be missing or an empty
    directory (else :class:`FileExistsError`): the set is built in a hidden sibling directory and
    renamed into place, so a failure leaves no half-written dataset. Demos that do not fit their
    task raise :class:`ValueError`.
    """
    out = Path(out)
    _check_target(out)
    spec = _spec_of(demos)
    rate = _rate(spec, fps)
    if data_files_size_in_mb <= 0:
        raise ValueError(f"data_files_size_in_mb must be positive, got {data_files_size_in_mb}")
    starts, lengths = _episodes(demos, spec)
    instructions = [instruction(spec.name, str(g)) for g in demos.goals]
    tasks = list(dict.fromkeys(instructions))
    features, columns = _features_and_columns(demos, spec, starts, lengths, rate)
    columns["task_index"] = np.repeat([tasks.index(t) for t in instructions], lengths)
    table = pa.table({name: _arrow(columns[name]) for name in features})
    per_frame = table.nbytes / table.num_rows
    where = file_indices([int(n * per_frame) for n in lengths], data_files_size_in_mb * 2**20)
    info = {
        "codebase_version": CODEBASE_VERSION,
        "fps": rate,
        "features": features,
        "total_episodes": len(lengths),
        "total_frames": int(table.num_rows),
        "total_tasks": len(tasks),
        "chunks_size": CHUNKS_SIZE,
        "data_files_size_in_mb": data_files_size_in_mb,
        "video_files_size_in_mb": VIDEO_FILES_SIZE_IN_MB,
        "data_path": DATA_PATH,
        "video_path": None,
        "robot_type": spec.robot_type if robot_type is None else robot_type,
        "splits": {"train": f"0:{len(lengths)}"},
    }
    disco = {
        "format": DISCO_FORMAT,
        "lerobot_revision": LEROBOT_REVISION,
        "meta": demos.meta,
        "extras": {name: {"ndim": int(np.ndim(v))} for name, v in demos.extras.items()},
    }
    tmp = out.parent / f".{out.name}.tmp-{secrets.token_hex(4)}"
    tmp.mkdir()
    try:
        (tmp / "meta").mkdir()
        _write_data(tmp, table, starts, lengths, where)
        episodes = _episode_table(demos, features, columns, instructions, starts, lengths, where)
        _parquet(episodes, tmp / EPISODES_PATH.format(chunk_index=0, file_index=0))
        frame = pd.DataFrame({"task_index": range(len(tasks))}, index=pd.Index(tasks, name="task"))
        frame.to_parquet(tmp / TASKS_PATH)
        stats = {name: _listed(feature_stats(columns[name])) for name in features}
        _json(stats, tmp / STATS_PATH)
        _json(info, tmp / INFO_PATH)
        _json(disco, tmp / DISCO_PATH)
        if out.is_dir():
            out.rmdir()  # empty, checked above
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _check_target(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise FileExistsError(f"{out} exists and is not a directory")
    if out.is_dir() and any(out.iterdir()):
        raise FileExistsError(
            f"{out} is not empty: a LeRobot dataset is written into a new or empty directory"
        )
    out.parent.mkdir(parents=True, exist_ok=True)


def _spec_of(demos: Demos) -> TaskSpec:
    task = demos.meta.get("task")
    if task is None:
        raise ValueError("the demos name no task (meta['task']), which a LeRobot dataset needs")
    spec = task_spec(task)
    dims = (demos.obs.shape[1:], demos.actions.shape[1:])
    if dims != ((spec.obs_dim,), (spec.action_dim,)):
        raise ValueError(
            f"the demos' obs / action shapes {dims} do not fit task {task} "
            f"(obs {spec.obs_dim}, action {spec.action_dim})"
        )
    return spec


def _rate(spec: TaskSpec, fps: float | None) -> int:
    rate = 1.0 / spec.control_dt if fps is None else float(fps)
    if rate <= 0 or abs(rate - round(rate)) > 1e-9:
        raise ValueError(f"fps must be a positive whole number (LeRobot stores an int), got {rate}")
    return int(round(rate))


def _episodes(demos: Demos, spec: TaskSpec) -> tuple[np.ndarray, np.ndarray]:
    ends = np.asarray(demos.episode_ends, dtype=np.int64)
    n = len(demos.obs)
    if len(ends) == 0 or int(ends[-1]) != n or np.any(np.diff(ends) <= 0) or ends[0] <= 0:
        raise ValueError("the demos' episode_ends do not split their frames into episodes")
    if not (len(demos.goals) == len(demos.seeds) == len(demos.outcomes) == len(ends)):
        raise ValueError("the demos need one goal, seed and outcome per episode")
    if len(demos.actions) != n:
        raise ValueError(f"the demos have {n} observations but {len(demos.actions)} actions")
    if not (np.isfinite(demos.obs).all() and np.isfinite(demos.actions).all()):
        raise ValueError("the demos contain NaN or inf")
    problem = extras_problem(demos.extras, n)
    if problem:
        raise ValueError(f"the demos' extras do not fit: {problem}")
    for goal in demos.goals:
        spec.check_goal(str(goal))
    starts = np.concatenate([[0], ends[:-1]])
    return starts, ends - starts


def _features_and_columns(
    demos: Demos, spec: TaskSpec, starts: np.ndarray, lengths: np.ndarray, rate: int
) -> tuple[dict[str, dict[str, Any]], dict[str, np.ndarray]]:
    """info.json's features (user features, then the defaults, as LeRobot orders them) and each
    one's per-frame values; ``task_index`` is left for the caller."""
    columns: dict[str, np.ndarray] = {
        "observation.state": np.asarray(demos.obs, dtype=np.float32),
        "action": np.asarray(demos.actions, dtype=np.float32),
    }
    names: dict[str, list[str] | None] = {
        "observation.state": list(spec.obs_fields),
        "action": list(spec.action_fields),
    }
    for name, value in demos.extras.items():
        arr = np.asarray(value)
        columns[name] = arr[:, 0] if arr.ndim == 2 and arr.shape[1] == 1 else arr
        fits_actions = arr.ndim == 2 and arr.shape[1] == spec.action_dim
        names[name] = list(spec.action_fields) if name == EXECUTED and fits_actions else None
    features = {
        name: {
            "dtype": str(arr.dtype),
            "shape": [1 if arr.ndim == 1 else int(arr.shape[1])],
            "names": names[name],
        }
        for name, arr in columns.items()
    }
    frame_index = np.arange(int(lengths.sum())) - np.repeat(starts, lengths)
    columns["timestamp"] = (frame_index / rate).astype(np.float32)
    columns["frame_index"] = frame_index.astype(np.int64)
    columns["episode_index"] = np.repeat(np.arange(len(lengths), dtype=np.int64), lengths)
    columns["index"] = np.arange(int(lengths.sum()), dtype=np.int64)
    for name, dtype in DEFAULT_FEATURES.items():
        features[name] = {"dtype": dtype, "shape": [1], "names": None}
    return features, columns


def _arrow(values: np.ndarray) -> pa.Array:
    """A scalar column, or a fixed-size list column for a vector feature (how ``datasets``
    stores a ``Sequence`` of known length)."""
    if values.ndim == 1:
        return pa.array(values)
    return pa.FixedSizeListArray.from_arrays(pa.array(values.reshape(-1)), values.shape[1])


def _write_data(
    root: Path,
    table: pa.Table,
    starts: np.ndarray,
    lengths: np.ndarray,
    where: list[tuple[int, int]],
) -> None:
    """The frames into their data files, one row group per episode (as LeRobot writes them)."""
    writer: pq.ParquetWriter | None = None
    current: tuple[int, int] | None = None
    try:
        for start, length, place in zip(starts, lengths, where, strict=True):
            if place != current:
                if writer is not None:
                    writer.close()
                path = root / DATA_PATH.format(chunk_index=place[0], file_index=place[1])
                path.parent.mkdir(parents=True, exist_ok=True)
                writer = pq.ParquetWriter(path, table.schema, compression="snappy")
                current = place
            writer.write_table(table.slice(int(start), int(length)))
    finally:
        if writer is not None:
            writer.close()


def _episode_table(
    demos: Demos,
    features: dict[str, dict[str, Any]],
    columns: dict[str, np.ndarray],
    instructions: list[str],
    starts: np.ndarray,
    lengths: np.ndarray,
    where: list[tuple[int, int]],
) -> pa.Table:
    """One row per episode: LeRobot's columns, then ours (``goal``, ``outcome``, ``seed``)."""
    rows: dict[str, list[Any]] = {
        "episode_index": list(range(len(lengths))),
        "tasks": [[text] for text in instructions],
        "length": lengths.tolist(),
        "data/chunk_index": [c for c, _ in where],
        "data/file_index": [f for _, f in where],
        "dataset_from_index": starts.tolist(),
        "dataset_to_index": (starts + lengths).tolist(),
    }
    for name in features:
        per_episode = [
            _listed(feature_stats(columns[name][s : s + n]))
            for s, n in zip(starts, lengths, strict=True)
        ]
        for stat in STAT_NAMES:
            rows[f"stats/{name}/{stat}"] = [ep[stat] for ep in per_episode]
    rows["meta/episodes/chunk_index"] = [0] * len(lengths)
    rows["meta/episodes/file_index"] = [0] * len(lengths)
    rows["goal"] = [str(g) for g in demos.goals]
    rows["outcome"] = [str(o) for o in demos.outcomes]
    rows["seed"] = [int(s) for s in demos.seeds]
    return pa.Table.from_pydict(rows)


def _listed(stats: dict[str, np.ndarray]) -> dict[str, list]:
    return {k: v.tolist() for k, v in stats.items()}


def _parquet(table: pa.Table, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    pq.write_table(table, path, compression="snappy")


def _json(obj: Any, path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    text = json.dumps(obj, indent=4, ensure_ascii=False, default=_plain)
    path.write_text(text + "\n", encoding="utf-8")


def _plain(obj: Any) -> Any:
    """numpy values in the demos' metadata, as JSON has them."""
    if isinstance(obj, np.generic | np.ndarray):
        return obj.tolist()
    raise TypeError(f"not JSON serialisable: {type(obj).__name__}")
