"""Demonstration sets in the database (both backends): progress and the next goal, keeping,
discarding and deleting episodes, the set as training data, and the CLI's export / import round
trip through a LeRobot dataset and an .npz file, with every bad input a clear error that leaves
nothing behind."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from sim.demos import load_demos
from sim.recording import record_demos
from study.db import open_database, transaction
from study.demo_sets import (
    DemoSetError,
    add_demonstrator,
    claim_seed,
    commit_episode,
    create_demo_set,
    delete_episode,
    demonstrator_for_token,
    discard_last,
    import_demos,
    list_episodes,
    resolve_set,
    set_episode_status,
    set_info,
    set_to_demos,
)
from study.errors import NotFoundError, StateError
from study.models import DemoSet, Event
from study.trajectory import Frames

REPO = Path(__file__).resolve().parents[1]


def _frames(n: int, obs_dim: int, act_dim: int, offset: float = 0.0) -> Frames:
    rng = np.random.default_rng(int(offset * 10) + n)
    raw = rng.uniform(-1, 1, (n, act_dim))
    return Frames(
        t=np.arange(n) * 0.1,
        input_seq=np.arange(n, dtype=np.int64) + 5,
        input_t=np.arange(n) * 0.1 + 1000.0,
        keys=np.zeros(n, dtype=np.int64),
        raw=raw,
        corrupted=np.clip(raw + 0.1, -1, 1),
        executed=np.clip(raw + 0.1, -1, 1),
        obs=rng.normal(size=(n, obs_dim)) + offset,
        latency_ms=np.full(n, np.nan),
        stutter=np.zeros(n, dtype=bool),
    )


def test_progress_next_goal_and_curation(db_url: str) -> None:
    engine = open_database(db_url)
    set_id = create_demo_set(engine, name="bc", task="block-choice", episodes_per_goal=2)
    info = set_info(engine, set_id)
    assert info.time_limit_s == 20.0 and info.target == 4 and not info.complete
    assert info.next_goal() == "red"  # ties: the task's goal order
    assert info.next_goal(Counter({"red": 1})) == "blue"  # an episode in flight counts
    d = add_demonstrator(engine, set_id)
    assert d.code == "D01" and demonstrator_for_token(engine, d.token).set_id == set_id
    with pytest.raises(NotFoundError):
        demonstrator_for_token(engine, d.token + "x")
    seeds = [claim_seed(engine, set_id) for _ in range(3)]
    assert seeds == [0, 1, 2]  # every episode its own start
    ok = commit_episode(
        engine,
        set_id,
        goal="red",
        seed=0,
        frames=_frames(5, 23, 7),
        outcome="success",
        metrics={"time_s": 0.5},
        demonstrator_id=d.demonstrator_id,
    )
    failed = commit_episode(
        engine,
        set_id,
        goal="blue",
        seed=1,
        frames=_frames(7, 23, 7),
        outcome="timeout",
        demonstrator_id=d.demonstrator_id,
    )
    info = set_info(engine, set_id)
    assert info.kept == {"red": 1} and info.discarded == {"blue": 1}
    assert info.next_goal() == "blue"  # the fewest kept
    rows = {e.id: e for e in list_episodes(engine, set_id)}
    assert rows[ok].status == "kept" and rows[failed].status == "discarded"
    assert rows[ok].demonstrator == "D01" and rows[ok].time_s == 0.5
    # the demonstrator discards the last one only if it was kept
    with pytest.raises(StateError):
        discard_last(engine, d.demonstrator_id)
    set_episode_status(engine, failed, "kept", set_id=set_id)  # the admin keeps a failure
    assert discard_last(engine, d.demonstrator_id) == failed
    with pytest.raises(NotFoundError):
        set_episode_status(engine, ok, "kept", set_id=set_id + 1)  # another set's episode
    with pytest.raises(DemoSetError):
        set_episode_status(engine, ok, "maybe")
    delete_episode(engine, failed, set_id=set_id)
    assert [e.id for e in list_episodes(engine, set_id)] == [ok]
    with transaction(engine) as db:
        kinds = set(db.scalars(select(Event.kind)))
    assert {"demo-episode-kept", "demo-episode-discarded", "demo-episode-deleted"} <= kinds
    demos = set_to_demos(engine, set_id)
    assert demos.n_episodes == 1 and list(demos.goals) == ["red"]
    assert demos.meta["task"] == "block-choice" and demos.meta["set"] == "bc"
    assert demos.extras["action.executed"].shape == (5, 7)
    np.testing.assert_allclose(demos.actions, _frames(5, 23, 7).raw, atol=1e-6)  # the label


def test_bad_sets_are_refused(db_url: str) -> None:
    engine = open_database(db_url)
    create_demo_set(engine, name="a", task="intersection", episodes_per_goal=1)
    for kwargs, message in (
        ({"name": "a"}, "exists already"),
        ({"name": ""}, "name"),
        ({"episodes_per_goal": 0}, "episodes per goal"),
        ({"noise": 2.0}, "noise"),
        ({"time_limit_s": 0.1}, "time limit"),
    ):
        args = {"name": "b", "task": "intersection", "episodes_per_goal": 1, **kwargs}
        with pytest.raises(DemoSetError, match=message):
            create_demo_set(engine, **args)
    with pytest.raises(NotFoundError):
        resolve_set(engine, "nope")
    set_id = resolve_set(engine, "a")
    with pytest.raises(DemoSetError, match="no kept episodes"):
        set_to_demos(engine, set_id)
    # an import for another task's dimensions, or with a goal the task lacks, leaves no set
    demos = record_demos("intersection", episodes=1, progress=False)
    demos.meta["task"] = "drawers"
    with pytest.raises(DemoSetError, match="dimensions"):
        import_demos(engine, demos, "wrong")
    demos = record_demos("intersection", episodes=1, progress=False)
    demos.goals = np.asarray(["sideways"])
    with pytest.raises(DemoSetError, match="sideways"):
        import_demos(engine, demos, "wrong")
    empty = record_demos("intersection", episodes=1, progress=False)
    empty.episode_ends = np.zeros(0, dtype=np.int64)
    empty.goals = np.asarray([], dtype=str)
    with pytest.raises(DemoSetError, match="no episodes"):
        import_demos(engine, empty, "empty")
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(DemoSet)) == 1


def _disco(work: Path, *args: str) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if not k.startswith("DISCO_")}
    env["PYTHONPATH"] = str(REPO)
    return subprocess.run(
        [sys.executable, "-c", "from app.cli import main; main()", *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=work,
        env=env,
    )


def test_expert_set_export_import_round_trip(tmp_path: Path) -> None:
    db = f"sqlite:///{tmp_path / 'd.db'}"
    r = _disco(
        tmp_path,
        "demos",
        "intersection",
        "--episodes",
        "3",
        "--noise",
        "0.1",
        "--set",
        "expert",
        "--db",
        db,
    )
    assert r.returncode == 0, r.stderr
    r = _disco(
        tmp_path, "demos", "export", "expert", "--format", "lerobot", "--out", "ds", "--db", db
    )
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "ds" / "meta" / "info.json").is_file()
    r = _disco(tmp_path, "demos", "import", "ds", "--name", "back", "--db", db)
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["episodes"] == 3
    r = _disco(
        tmp_path, "demos", "export", "back", "--format", "npz", "--out", "back.npz", "--db", db
    )
    assert r.returncode == 0, r.stderr
    engine = open_database(db)
    first = set_to_demos(engine, resolve_set(engine, "expert"))
    again = set_to_demos(engine, resolve_set(engine, "back"))
    npz = load_demos(tmp_path / "back.npz")
    for other in (again, npz):
        np.testing.assert_array_equal(other.obs, first.obs)
        np.testing.assert_array_equal(other.actions, first.actions)
        np.testing.assert_array_equal(other.episode_ends, first.episode_ends)
        np.testing.assert_array_equal(other.goals, first.goals)
        np.testing.assert_array_equal(other.seeds, first.seeds)
        for name in first.extras:
            np.testing.assert_array_equal(other.extras[name], first.extras[name])
    assert not np.array_equal(first.extras["action.executed"], first.actions)  # noise: differ
    assert set_info(engine, resolve_set(engine, "expert")).source == "expert"
    r = _disco(tmp_path, "demos", "list", "--db", db)
    assert [json.loads(line)["name"] for line in r.stdout.splitlines()] == ["back", "expert"]
    # bad input: each a one-line error, nothing written
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("not a dataset")
    for args, message in (
        (("demos", "import", "junk"), "junk"),
        (("demos", "import", "ds", "--name", "expert"), "exists already"),
        (("demos", "import", "ds", "--task", "drawers"), "drawers"),
        (("demos", "export", "nope", "--out", "x"), "no demo set"),
        (("demos", "export", "expert", "--out", "ds"), "not empty"),
    ):
        r = _disco(tmp_path, *args, "--db", db)
        assert r.returncode == 2 and message in r.stderr, (args, r.stderr)
        assert "Traceback" not in r.stderr
    r = _disco(tmp_path, "demos", "list", "--db", db)
    assert len(r.stdout.splitlines()) == 2
