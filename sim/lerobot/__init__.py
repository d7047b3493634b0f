"""Demo sets as LeRobotDataset v3.0 directories, written and read without LeRobot itself.

``lerobot`` cannot be a dependency (it pins an older torch), so this package writes and reads
the format with pyarrow, following LeRobot's own dataset code at commit
``7427f31801f944f5ec9ce53cda02862ce7d1638b`` of github.com/huggingface/lerobot (2026-08-23;
``src/lerobot/datasets/{utils,io_utils,feature_utils,compute_stats,dataset_metadata,
dataset_writer,dataset_reader}.py`` and ``src/lerobot/utils/constants.py``). Where that code
and LeRobot's prose docs disagree (the docs still name ``meta/tasks.jsonl``), the code wins.

The layout :func:`write_lerobot` produces::

    meta/info.json        codebase_version "v3.0", fps (int), features, total_episodes,
                          total_frames, total_tasks, chunks_size 1000, data_files_size_in_mb
                          (100), video_files_size_in_mb 200, data_path
                          "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet",
                          video_path null (no videos), robot_type, splits {"train": "0:E"}
    meta/stats.json       per feature: min, max, mean, std, count, q01, q10, q50, q90, q99
    meta/tasks.parquet    one row per task text: column task_index (int64), the text as the
                          pandas index "task" (pandas writes it as a column with that name)
    meta/episodes/chunk-000/file-000.parquet
                          one row per episode: episode_index, tasks (list of str), length,
                          data/chunk_index, data/file_index, dataset_from_index,
                          dataset_to_index (all int64), stats/<feature>/<stat> (lists),
                          meta/episodes/chunk_index, meta/episodes/file_index — then ours:
                          goal (str), outcome (str), seed (int64)
    meta/disco.json       ours: {"format": "disco-lerobot/1", "lerobot_revision", "meta": the
                          set's metadata (task, fields, source, noise, seed, code version,
                          created, ...), "extras": {name: {"ndim": 1 or 2}}}
    data/chunk-CCC/file-FFF.parquet
                          the frames, one row group per episode, snappy-compressed

Features (info.json, each ``{"dtype", "shape", "names"}``), in this column order:
``observation.state`` (float32, (obs_dim,), names: the task's obs_fields), ``action`` (float32,
(action_dim,), names: action_fields; the expert's label), every extra (its own dtype; shape (1,)
for a per-frame scalar, (k,) for a vector; ``action.executed`` named like the action), then
LeRobot's defaults ``timestamp`` (float32, frame_index / fps), ``frame_index``,
``episode_index``, ``index`` (the frame's index in the whole set), ``task_index`` (all int64,
shape (1,)). A shape (1,) feature is a scalar column; a vector feature is a fixed-size list
column (``fixed_size_list<float>[n]``, what ``datasets`` writes for a ``Sequence`` of known
length). Feature names never hold ``/``.

Statistics: LeRobot computes them for every feature, defaults included; a dataset's are exact
over all frames, an episode's over its frames; quantiles are exact too (numpy, linear), where
LeRobot estimates them from histograms and keeps, for the whole set, the envelope of the
episodes' estimates. Values are float64 lists of the feature's shape, count ``[n]``.

Each episode's LeRobot task is the goal's instruction (:func:`sim.instructions.instruction`,
"Turn left at the intersection"). Our metadata lives in ``meta/disco.json`` because LeRobot's
loader warns about, and drops, keys of info.json it does not know; it reads only its own files
under ``meta/`` and keeps extra episode columns (``goal`` can be used by its
``episode_filter``). A data file is closed before it would reach ``data_files_size_in_mb``
(estimated from the in-memory size, where LeRobot uses the size on disk); the episodes' file
is always one. The data files carry no ``huggingface`` schema metadata: LeRobot passes its
features when it loads them, and ``datasets`` infers the same types from the columns.
"""

from sim.lerobot.reader import read_lerobot
from sim.lerobot.writer import write_lerobot

__all__ = ["read_lerobot", "write_lerobot"]
