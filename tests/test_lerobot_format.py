"""Demo sets as LeRobotDataset v3.0 directories: round trip, what Hugging Face ``datasets`` and
LeRobot's own loading see, the statistics, every defect as a clear error, and the CLI."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

import numpy as np
import pandas as pd
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from core.hashing import dataset_sha256, file_sha256
from sim.demos import EXECUTED, DemoFileError, Demos, load_any, load_demos
from sim.instructions import goal_from_text, instruction
from sim.lerobot import read_lerobot, write_lerobot
from sim.lerobot.layout import STAT_NAMES, file_indices
from sim.recording import record_demos
from sim.tasks import TASK_NAMES, task_spec

ARRAYS = ("obs", "actions", "episode_ends", "goals", "seeds", "outcomes")


@pytest.fixture(scope="module")
def hf_datasets() -> ModuleType:
    """Hugging Face ``datasets`` (a test dependency: ``pip install -e .[test]``); never skipped."""
    try:
        import datasets
    except ImportError as exc:  # pragma: no cover - a broken test environment
        pytest.fail(f"datasets is a test dependency (pip install -e .[test]): {exc}")
    return datasets


def _with_human_extras(demos: Demos) -> Demos:
    """The expert set plus the per-frame columns a set made by people carries."""
    n = len(demos.obs)
    starts = np.repeat(
        np.concatenate([[0], demos.episode_ends[:-1]]), np.diff([0, *demos.episode_ends])
    )
    frame = np.arange(n) - starts
    demos.extras.update(
        {
            "disco.t_s": frame * 0.1 + 0.003,
            "disco.input_seq": frame.astype(np.int64) * 3 + 1,
            "disco.input_t": frame * 0.1 - 0.02,
            "disco.column": np.linspace(-1, 1, n).astype(np.float32)[:, None],  # (T, 1)
        }
    )
    demos.meta["source"] = "test"
    return demos


@pytest.fixture(scope="module")
def sets(tmp_path_factory: pytest.TempPathFactory) -> dict[str, tuple[Demos, Path]]:
    """A noisy intersection set with human-style extras and a Drawers set, each written once."""
    root = tmp_path_factory.mktemp("lerobot")
    made = {
        "intersection": _with_human_extras(
            record_demos("intersection", episodes=4, seed=1, noise=0.1, progress=False)
        ),
        "drawers": record_demos("drawers", episodes=2, progress=False),
    }
    return {task: (d, write_lerobot(d, root / task)) for task, d in made.items()}


def _copy(src: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "copy"
    shutil.copytree(src, dst)
    return dst


def _assert_same(a: Demos, b: Demos) -> None:
    for name in ARRAYS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
        assert getattr(a, name).dtype.kind == getattr(b, name).dtype.kind, name
    assert a.extras.keys() == b.extras.keys()
    for name, value in a.extras.items():
        np.testing.assert_array_equal(value, b.extras[name], err_msg=name)
        assert (value.dtype, value.shape) == (b.extras[name].dtype, b.extras[name].shape), name


# ------------------------------------------------------------------------------- round trips
@pytest.mark.parametrize("task", ["intersection", "drawers"])
def test_read_back_is_identical(sets: dict[str, tuple[Demos, Path]], task: str) -> None:
    demos, path = sets[task]
    back = read_lerobot(path)
    _assert_same(demos, back)
    assert back.meta == demos.meta
    assert load_any(path).n_episodes == demos.n_episodes


def test_recorder_keeps_the_executed_action(sets: dict[str, tuple[Demos, Path]]) -> None:
    noisy = sets["intersection"][0]
    executed = noisy.extras[EXECUTED]
    assert executed.shape == noisy.actions.shape and np.abs(executed).max() <= 1.0
    assert not np.allclose(executed, noisy.actions)  # noise 0.1 on the executed action
    clean = sets["drawers"][0]
    np.testing.assert_array_equal(clean.extras[EXECUTED], clean.actions)


def test_npz_keeps_extras_and_files_without_them_still_load(
    sets: dict[str, tuple[Demos, Path]], tmp_path: Path
) -> None:
    demos = sets["intersection"][0]
    back = load_demos(demos.save(tmp_path / "d.npz"))
    _assert_same(demos, back)
    with np.load(tmp_path / "d.npz") as z:
        assert "extra.disco.input_seq" in z.files and json.loads(str(z["meta"]))["format"] == (
            "disco-demos/1"
        )
    plain = Demos(*(getattr(demos, n) for n in ARRAYS), meta=dict(demos.meta))
    assert load_demos(plain.save(tmp_path / "old.npz")).extras == {}
    with pytest.raises(ValueError, match="extra 'bad' has shape"):
        Demos(*(getattr(demos, n) for n in ARRAYS), extras={"bad": np.zeros(3)}).save(
            tmp_path / "x.npz"
        )


def test_many_data_files_when_the_size_limit_is_reached(
    tmp_path: Path, hf_datasets: ModuleType
) -> None:
    spec = task_spec("intersection")
    rng = np.random.default_rng(0)
    lengths = [6000, 6000, 5, 6000]  # 0.6 MB each in memory (104 B a frame); the limit: 1 MB
    n = sum(lengths)
    demos = Demos(
        obs=rng.normal(size=(n, spec.obs_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, (n, spec.action_dim)).astype(np.float32),
        episode_ends=np.cumsum(lengths),
        goals=np.asarray(["left", "right", "left", "u-turn"]),
        seeds=np.arange(4),
        outcomes=np.asarray(["success"] * 4),
        meta={"task": "intersection"},
    )
    path = write_lerobot(demos, tmp_path / "big", data_files_size_in_mb=1)
    files = sorted(p.relative_to(path).as_posix() for p in (path / "data").rglob("*.parquet"))
    assert files == [f"data/chunk-000/file-00{i}.parquet" for i in range(3)]
    episodes = pq.read_table(next((path / "meta" / "episodes").rglob("*.parquet")))
    assert episodes.column("data/file_index").to_pylist() == [0, 1, 1, 2]
    _assert_same(demos, read_lerobot(path))
    data = hf_datasets.load_dataset(
        "parquet", data_files=[str(path / f) for f in files], split="train", cache_dir=str(tmp_path)
    )
    assert len(data) == n and data[n - 1]["index"] == n - 1


def test_file_indices_follow_lerobots_rule() -> None:
    assert file_indices([3, 3, 3], 10) == [(0, 0)] * 3
    assert file_indices([4, 4, 4], 10) == [(0, 0), (0, 0), (0, 1)]
    assert file_indices([50, 1], 10) == [(0, 0), (0, 1)]  # one episode over the limit: its own
    assert file_indices([6, 6, 6, 6], 10, chunks_size=2) == [(0, 0), (0, 1), (1, 0), (1, 1)]


# ----------------------------------------------------------------- what other readers see
def _hf_features(info: dict, datasets: ModuleType) -> Any:
    """info.json's features as LeRobot's loader turns them into ``datasets`` features."""
    out = {}
    for key, ft in info["features"].items():
        value = datasets.Value(ft["dtype"])
        one = ft["shape"] == [1]
        out[key] = value if one else datasets.Sequence(length=ft["shape"][0], feature=value)
    return datasets.Features(out)


@pytest.mark.parametrize("task", ["intersection", "drawers"])
def test_hf_datasets_and_lerobots_loader_read_it(
    sets: dict[str, tuple[Demos, Path]], task: str, tmp_path: Path, hf_datasets: ModuleType
) -> None:
    demos, path = sets[task]
    spec = task_spec(task)
    info = json.loads((path / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10
    assert info["robot_type"] == ("kinematic_bicycle" if task == "intersection" else "franka_panda")
    n, n_ep = len(demos.obs), demos.n_episodes
    assert (info["total_frames"], info["total_episodes"]) == (n, n_ep)
    assert info["total_tasks"] == len(set(demos.goals)) and info["splits"] == {"train": f"0:{n_ep}"}
    assert info["features"]["observation.state"] == {
        "dtype": "float32",
        "shape": [spec.obs_dim],
        "names": list(spec.obs_fields),
    }
    assert info["features"]["action"]["names"] == list(spec.action_fields)
    files = sorted(str(p) for p in (path / "data").glob("*/*.parquet"))
    assert (
        files
        and info["data_path"].format(chunk_index=0, file_index=0)
        == "data/chunk-000/file-000.parquet"
    )

    data = hf_datasets.load_dataset(
        "parquet", data_files=files, split="train", cache_dir=str(tmp_path / "c1")
    )
    assert data.column_names == list(info["features"]) and len(data) == n
    for key, ft in info["features"].items():
        feature = data.features[key]
        if ft["shape"] == [1]:
            assert feature.dtype == ft["dtype"], key
        else:
            assert (feature.length, feature.feature.dtype) == (ft["shape"][0], ft["dtype"]), key
    frames = data.with_format("numpy")[:]
    np.testing.assert_array_equal(frames["observation.state"], demos.obs)
    np.testing.assert_array_equal(frames["action"], demos.actions)
    np.testing.assert_array_equal(frames["index"], np.arange(n))
    assert frames["timestamp"].dtype == np.float32
    np.testing.assert_array_equal(
        frames["timestamp"], (frames["frame_index"] / info["fps"]).astype(np.float32)
    )
    # LeRobot's own call: Dataset.from_parquet with the features info.json declares.
    strict = hf_datasets.Dataset.from_parquet(
        files, features=_hf_features(info, hf_datasets), cache_dir=str(tmp_path / "c2")
    )
    assert len(strict) == n

    episodes = hf_datasets.load_dataset(
        "parquet",
        data_files=sorted(str(p) for p in (path / "meta" / "episodes").glob("*/*.parquet")),
        split="train",
        cache_dir=str(tmp_path / "c3"),
    )[:]
    ends = demos.episode_ends.tolist()
    assert episodes["episode_index"] == list(range(n_ep))
    assert episodes["dataset_to_index"] == ends and episodes["dataset_from_index"] == [
        0,
        *ends[:-1],
    ]
    assert episodes["length"] == np.diff([0, *ends]).tolist()
    assert episodes["tasks"] == [[instruction(task, str(g))] for g in demos.goals]
    assert episodes["goal"] == demos.goals.tolist() and episodes["seed"] == demos.seeds.tolist()
    assert episodes["outcome"] == demos.outcomes.tolist()
    assert episodes["data/chunk_index"] == episodes["data/file_index"] == [0] * n_ep
    assert episodes["meta/episodes/chunk_index"] == [0] * n_ep
    for e in range(n_ep):  # every frame of an episode is in it, with its task
        rows = slice(episodes["dataset_from_index"][e], episodes["dataset_to_index"][e])
        assert set(frames["episode_index"][rows]) == {e}
        np.testing.assert_array_equal(
            frames["frame_index"][rows], np.arange(rows.stop - rows.start)
        )

    tasks = pd.read_parquet(path / "meta" / "tasks.parquet")  # as LeRobot's load_tasks reads it
    assert tasks.index.name == "task" and list(tasks.columns) == ["task_index"]
    assert tasks["task_index"].tolist() == list(range(len(tasks)))
    for e, texts in enumerate(episodes["tasks"]):
        rows = slice(episodes["dataset_from_index"][e], episodes["dataset_to_index"][e])
        assert set(frames["task_index"][rows]) == {int(tasks.loc[texts[0], "task_index"])}


def test_stats_are_numpys(sets: dict[str, tuple[Demos, Path]]) -> None:
    demos, path = sets["intersection"]
    stats = json.loads((path / "meta" / "stats.json").read_text())
    frames = pq.read_table(path / "data" / "chunk-000" / "file-000.parquet")
    info = json.loads((path / "meta" / "info.json").read_text())
    assert list(stats) == list(info["features"])
    episodes = pq.read_table(path / "meta" / "episodes" / "chunk-000" / "file-000.parquet")
    first = slice(0, int(demos.episode_ends[0]))
    for name in info["features"]:
        values = np.asarray(frames.column(name).to_pylist(), dtype=np.float64)
        values = values.reshape(len(values), -1)
        assert list(stats[name]) == list(STAT_NAMES)
        for key, want in [
            ("min", values.min(0)),
            ("max", values.max(0)),
            ("mean", values.mean(0)),
            ("std", values.std(0)),
            ("q01", np.quantile(values, 0.01, axis=0)),
            ("q99", np.quantile(values, 0.99, axis=0)),
        ]:
            np.testing.assert_allclose(stats[name][key], want, rtol=1e-12, err_msg=f"{name} {key}")
            got = episodes.column(f"stats/{name}/{key}")[0].as_py()
            mine = {"min": np.min, "max": np.max, "mean": np.mean, "std": np.std}
            if key in mine:
                np.testing.assert_allclose(got, mine[key](values[first], axis=0), rtol=1e-12)
        assert stats[name]["count"] == [len(values)]
        assert episodes.column(f"stats/{name}/count")[0].as_py() == [first.stop]


# ------------------------------------------------------------------------- foreign datasets
def test_a_foreign_dataset_needs_the_task_and_maps_its_texts_to_goals(
    sets: dict[str, tuple[Demos, Path]], tmp_path: Path
) -> None:
    demos, src = sets["intersection"]
    path = _copy(src, tmp_path)
    (path / "meta" / "disco.json").unlink()
    episodes_file = path / "meta" / "episodes" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(episodes_file)
    table = table.drop_columns(["goal", "seed", "outcome"])
    upper = [[t.upper() + "."] for [t] in table.column("tasks").to_pylist()]  # case, full stop
    table = table.set_column(table.schema.get_field_index("tasks"), "tasks", pa.array(upper))
    pq.write_table(table, episodes_file)
    with pytest.raises(DemoFileError, match="the task it holds must be named") as err:
        read_lerobot(path)
    assert str(path) in str(err.value)
    back = read_lerobot(path, "intersection")
    np.testing.assert_array_equal(back.goals, demos.goals)
    np.testing.assert_array_equal(back.obs, demos.obs)
    assert back.seeds.tolist() == [-1] * 4 and set(back.outcomes) == {"unknown"}
    assert back.meta["task"] == "intersection" and back.meta["source"] == "lerobot"
    assert EXECUTED in back.extras and back.extras["disco.column"].shape == (len(demos.obs),)
    with pytest.raises(DemoFileError, match="has shape \\[15\\], but task block-choice has 29"):
        read_lerobot(path, "block-choice")
    table = table.set_column(
        table.schema.get_field_index("tasks"), "tasks", pa.array([["dance"]] * 4)
    )
    pq.write_table(table, episodes_file)
    with pytest.raises(DemoFileError, match="not one of task intersection's instructions"):
        read_lerobot(path, "intersection")


def test_every_goal_has_an_instruction_that_maps_back() -> None:
    from app.goals import goal_prompt

    for task in TASK_NAMES:
        for goal in task_spec(task).goals:
            text = instruction(task, goal)
            assert goal_from_text(task, text) == goal and goal_from_text(task, goal) == goal
            assert text.lower() == goal_prompt(task, goal).plain.lower()  # the same words
    assert goal_from_text("intersection", "Fly to the moon") is None


# ------------------------------------------------------------------------------- defects
def _edit_json(rel: str, **changes: object) -> Callable[[Path], None]:
    def edit(path: Path) -> None:
        obj = json.loads((path / rel).read_text())
        obj.update(changes)
        (path / rel).write_text(json.dumps(obj))

    return edit


def _truncate(path: Path) -> None:
    data = path / "data" / "chunk-000" / "file-000.parquet"
    data.write_bytes(data.read_bytes()[: data.stat().st_size // 2])


def _nan(path: Path) -> None:
    data = path / "data" / "chunk-000" / "file-000.parquet"
    table = pq.read_table(data)
    obs = np.asarray(table.column("observation.state").to_pylist(), dtype=np.float32)
    obs[3, 2] = np.nan
    column = pa.FixedSizeListArray.from_arrays(pa.array(obs.reshape(-1)), obs.shape[1])
    pq.write_table(table.set_column(0, "observation.state", column), data)


@pytest.mark.parametrize(
    "damage, message",
    [
        (lambda p: (p / "meta" / "info.json").unlink(), "lacks meta/info.json"),
        (_edit_json("meta/info.json", codebase_version="v2.1"), "codebase_version 'v2.1'"),
        (_truncate, "data/chunk-000/file-000.parquet is unreadable"),
        (_edit_json("meta/info.json", total_frames=1), "counts 4 episodes and 1 frames"),
        (_edit_json("meta/info.json", fps=20), "runs at fps 20, but task intersection runs at 10"),
        (_nan, "NaN"),
        (lambda p: shutil.rmtree(p / "data"), "has no data/\\*/\\*.parquet files"),
        (lambda p: (p / "meta" / "tasks.parquet").unlink(), "lacks meta/tasks.parquet"),
        (_edit_json("meta/disco.json", format="other/1"), "not in the format"),
    ],
)
def test_defects_are_demo_file_errors_naming_the_directory(
    sets: dict[str, tuple[Demos, Path]],
    tmp_path: Path,
    damage: Callable[[Path], None],
    message: str,
) -> None:
    path = _copy(sets["intersection"][1], tmp_path)
    damage(path)
    with pytest.raises(DemoFileError, match=message) as err:
        read_lerobot(path)
    assert str(err.value).startswith(f"LeRobot dataset {path}: ")


def test_another_tasks_dataset_and_a_missing_one(
    sets: dict[str, tuple[Demos, Path]], tmp_path: Path
) -> None:
    path = sets["drawers"][1]
    with pytest.raises(DemoFileError, match="holds task 'drawers', not 'block-choice'"):
        read_lerobot(path, "block-choice")
    with pytest.raises(DemoFileError, match="holds task 'drawers', not 'block-choice'"):
        load_any(path, "block-choice")
    with pytest.raises(DemoFileError, match="not found"):
        read_lerobot(tmp_path / "nothing")


def test_writing_needs_a_new_or_empty_directory(
    sets: dict[str, tuple[Demos, Path]], tmp_path: Path
) -> None:
    demos = sets["drawers"][0]
    (tmp_path / "full").mkdir()
    (tmp_path / "full" / "keep.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="is not empty"):
        write_lerobot(demos, tmp_path / "full")
    assert [p.name for p in (tmp_path / "full").iterdir()] == ["keep.txt"]
    (tmp_path / "empty").mkdir()
    assert read_lerobot(write_lerobot(demos, tmp_path / "empty")).n_episodes == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty", "full"]  # no temp left
    with pytest.raises(ValueError, match="do not fit task block-choice"):
        write_lerobot(Demos(**{**demos.__dict__, "meta": {"task": "block-choice"}}), tmp_path / "x")


def test_dataset_sha256_covers_names_and_contents(
    sets: dict[str, tuple[Demos, Path]], tmp_path: Path
) -> None:
    src = sets["drawers"][1]
    path = _copy(src, tmp_path)
    digest = dataset_sha256(path)
    assert digest == dataset_sha256(src) and len(digest) == 64  # where it lies does not count
    (path / "meta" / "stats.json").rename(path / "meta" / "stats2.json")
    assert dataset_sha256(path) != digest
    (path / "meta" / "stats2.json").rename(path / "meta" / "stats.json")
    assert dataset_sha256(path) == digest
    with (path / "meta" / "info.json").open("a") as fh:
        fh.write(" ")
    assert dataset_sha256(path) != digest
    npz = sets["drawers"][0].save(tmp_path / "d.npz")
    assert dataset_sha256(npz) == file_sha256(npz)


# ----------------------------------------------------------------------------------- CLI
def test_cli_records_lerobot_and_trains_from_it(
    run_cli: Callable[..., tuple[int, str, str]],
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    one_thread: None,
) -> None:
    from policies.checkpoint import load_checkpoint

    monkeypatch.chdir(tmp_path)
    code, out, err = run_cli("demos", "intersection", "--episodes", "2", "--format", "lerobot")
    assert code == 0, err
    dataset = tmp_path / "demos" / "intersection"  # the default place of a LeRobot set
    assert "to demos/intersection" in out and read_lerobot(dataset).n_episodes == 2
    args = ("--steps", "2", "--set", "down_dims=8,16")
    code, out, err = run_cli(
        "train", "intersection", "--demos", str(dataset), *args, "--out", "x.pt"
    )
    assert code == 0, err
    ckpt = load_checkpoint(tmp_path / "x.pt")
    assert ckpt.provenance["demo_path"] == str(dataset.resolve())
    assert ckpt.provenance["demo_sha256"] == dataset_sha256(dataset)
    code, out, err = run_cli("train", "intersection", *args, "--out", "y.pt")  # default demos
    assert code == 0, err
    assert load_checkpoint(tmp_path / "y.pt").provenance["demo_path"] == str(dataset.resolve())

    code, out, err = run_cli(
        "train", "block-choice", "--demos", str(dataset), *args, "--out", "z.pt"
    )
    assert code == 2 and "holds task 'intersection', not 'block-choice'" in err
    assert err.startswith("error: ") and "Traceback" not in err
    assert not (tmp_path / "z.pt").exists()
    code, out, err = run_cli("demos", "intersection", "--format", "lerobot", "--out", str(dataset))
    assert code == 2 and "is not empty" in err and err.count("\n") == 1
    code, out, err = run_cli("demos", "exprot")
    assert code == 2 and "unknown task or command 'exprot'" in err and "record" in err
    code, out, err = run_cli("demos", "intersection", "--format", "hdf5")
    assert code == 2 and "unknown format 'hdf5'" in err


def test_cli_demos_is_a_group_whose_first_argument_may_be_a_task(
    run_cli: Callable[..., tuple[int, str, str]], tmp_path: Path
) -> None:
    code, out, _ = run_cli("demos", "--help")
    assert code == 0 and "record" in out and "disco demos TASK" in out
    code, out, _ = run_cli("demos", "drawers", "--help")
    assert code == 0 and "--format" in out and "--episodes" in out
    target = tmp_path / "d.npz"  # options before the task, as before the group existed
    code, _, err = run_cli("demos", "--episodes", "1", "intersection", "--out", str(target))
    assert code == 0, err
    assert load_demos(target).n_episodes == 1 and EXECUTED in load_demos(target).extras
    code, _, err = run_cli(
        "demos", "record", "intersection", "--episodes", "1", "--out", str(target)
    )
    assert code == 0, err
