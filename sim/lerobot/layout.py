"""LeRobotDataset v3.0's fixed parts: paths, version, default columns, statistics, file split.

Each name here is a fact of the format as LeRobot's own code (the revision in
:data:`LEROBOT_REVISION`) writes it; :mod:`sim.lerobot.writer` and :mod:`sim.lerobot.reader`
both use them, so the two cannot disagree.
"""

from __future__ import annotations

import numpy as np

#: The commit of github.com/huggingface/lerobot whose dataset code this layout follows.
LEROBOT_REVISION = "7427f31801f944f5ec9ce53cda02862ce7d1638b"
CODEBASE_VERSION = "v3.0"
#: Our own metadata's format (``meta/disco.json``).
DISCO_FORMAT = "disco-lerobot/1"

INFO_PATH = "meta/info.json"
STATS_PATH = "meta/stats.json"
TASKS_PATH = "meta/tasks.parquet"
DISCO_PATH = "meta/disco.json"
CHUNK_FILE = "chunk-{chunk_index:03d}/file-{file_index:03d}"
DATA_PATH = "data/" + CHUNK_FILE + ".parquet"
EPISODES_PATH = "meta/episodes/" + CHUNK_FILE + ".parquet"

CHUNKS_SIZE = 1000  # files per chunk folder
DATA_FILES_SIZE_IN_MB = 100  # a data file is closed before it would reach this
VIDEO_FILES_SIZE_IN_MB = 200  # recorded in info.json; no videos are written

#: The columns every frame has besides the features, with their dtypes (all shape (1,)).
DEFAULT_FEATURES: dict[str, str] = {
    "timestamp": "float32",
    "frame_index": "int64",
    "episode_index": "int64",
    "index": "int64",
    "task_index": "int64",
}
#: LeRobot's timestamp tolerance (``tolerance_s``): timestamps are frame_index / fps within it.
TIMESTAMP_TOLERANCE_S = 1e-4

QUANTILES: dict[str, float] = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES: tuple[str, ...] = ("min", "max", "mean", "std", "count", *QUANTILES)


def feature_stats(values: np.ndarray) -> dict[str, np.ndarray]:
    """The statistics LeRobot keeps of a feature over ``values`` (frames along axis 0).

    min, max, mean, std (population, ddof 0) and the quantiles per component, as float64 arrays
    of the feature's shape ((1,) for a scalar column); count as ``[n]``. The quantiles are exact
    (numpy's linear interpolation), where LeRobot estimates them from histograms.
    """
    x = np.asarray(values, dtype=np.float64).reshape(len(values), -1)
    stats = {
        "min": x.min(axis=0),
        "max": x.max(axis=0),
        "mean": x.mean(axis=0),
        "std": x.std(axis=0),
        "count": np.array([len(x)], dtype=np.int64),
    }
    for name, q in QUANTILES.items():
        stats[name] = np.quantile(x, q, axis=0)
    return stats


def file_indices(
    sizes: list[int], limit_bytes: int, chunks_size: int = CHUNKS_SIZE
) -> list[tuple[int, int]]:
    """``(chunk_index, file_index)`` of each episode, given each one's size in bytes.

    LeRobot's rule: episodes go into the current file until adding the next would bring it to
    ``limit_bytes`` or more (a file always takes at least one episode); file indices count up
    within a chunk and, past ``chunks_size - 1``, start again at 0 in the next chunk.
    """
    out: list[tuple[int, int]] = []
    chunk, file, used = 0, 0, 0
    for size in sizes:
        if used and used + size >= limit_bytes:
            chunk, file = (chunk + 1, 0) if file == chunks_size - 1 else (chunk, file + 1)
            used = 0
        out.append((chunk, file))
        used += size
    return out
