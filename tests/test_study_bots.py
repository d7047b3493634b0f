"""Bots run a three-condition study through the real state machine and runner; the exports have
the right rows and columns; the CLI does the same end to end."""

from __future__ import annotations

import json
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pandas as pd
import pytest
from sqlalchemy import Engine, func, select

from analysis.columns import LONG_TABLE_COLUMNS
from analysis.load import clean, read_long_table_csv
from study.bots import BotConfig, run_bot_session, run_bots, synthetic_answers
from study.config import StudyConfig
from study.db import open_database, transaction
from study.export import LONG_COLUMNS, long_table, participant_table, trajectory_table, write_table
from study.models import Response, Trial
from study.questionnaires import ECE, TLX
from study.session.flow import Flow
from study.store import add_participant, create_study
from study.testing import quick_study

REPO = Path(__file__).resolve().parents[1]


def test_bots_complete_a_three_condition_study_and_export_it(db_url: str, tmp_path: Path) -> None:
    cfg = quick_study(
        conditions=[{"label": "A"}, {"label": "B"}, {"label": "C"}], practice={"duration_s": 3}
    )
    _bots_and_export(open_database(db_url), cfg, tmp_path)


# The copilots make this one expensive for reasons other than the database: SQLite only.
@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_bots_run_the_papers_conditions_and_export_them(db_url: str, tmp_path: Path) -> None:
    # The paper's No Copilot / State-Based / DiSCo with the shipped checkpoints (committed).
    cfg = StudyConfig.parse(
        {"task": "intersection", "trials_per_condition": 2, "practice": {"duration_s": 3}}
    )
    _bots_and_export(open_database(db_url), cfg, tmp_path)


def _bots_and_export(engine: Engine, cfg: StudyConfig, tmp_path: Path) -> None:
    study_id = create_study(engine, cfg)
    report = run_bots(engine, study_id, participants=2)
    assert report.states == {sid: "done" for sid in report.session_ids}
    assert len(report.session_ids) == 2

    assert long_table(engine, study_id).empty  # bots are left out by default
    table = long_table(engine, study_id, include_pilot=True)
    assert tuple(table.columns[: len(LONG_COLUMNS)]) == LONG_COLUMNS == LONG_TABLE_COLUMNS
    assert len(table) == 2 * 3 * 2
    assert set(table["status"]) == {"completed"}
    assert table["is_pilot"].all() and table["is_bot"].all() and table["synthetic"].all()
    for _, rows in table.groupby("participant"):
        assert Counter(rows["condition"]) == {c.label: 2 for c in cfg.conditions}
        assert sorted(rows["trial_index"]) == list(range(6))
    assert table[["ease", "control", "effect", "frustration"]].notna().all().all()
    assert (table["success"] == (table["outcome"] == "success")).all()
    assert table["is_practice"].sum() == 0

    with transaction(engine) as db:
        practice = db.scalar(select(func.count()).where(Trial.is_practice.is_(True)))
        synthetic = set(db.scalars(select(Response.synthetic)))
    assert practice >= 2 and synthetic == {True}  # 3 s of practice: at least one trial each

    frames = trajectory_table(engine, study_id, include_pilot=True)
    assert len(frames) == int(table["n_frames"].sum())
    assert {"raw_steer", "corrupted_throttle", "executed_steer", "obs_x"} <= set(frames.columns)
    people = participant_table(engine, study_id, include_pilot=True)
    assert list(people["participant"]) == sorted(table["participant"].unique())
    assert {"age", "sex", "robotics_experience"} <= set(people.columns)
    assert (people["trials_completed"] == 6).all()

    csv = write_table(table, tmp_path / "long.csv", "csv")
    analysed = clean(read_long_table_csv(csv))  # the analysis reads what we write
    assert len(analysed) == 12 and (analysed["is_bot"] == 1).all()


def test_real_participants_are_exported_by_default_and_pilots_are_not(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study(trials_per_condition=1))
    flow = Flow(engine)
    for pilot in (False, True):
        cred = add_participant(engine, study_id, is_pilot=pilot)
        sid = flow.open_session(cred.participant_id).session_id
        assert run_bot_session(flow, sid, BotConfig(human="perfect")).state == "done"
    table = long_table(engine, study_id)
    assert len(table) == 3 and set(table["participant"]) == {"P001"}
    assert not table["is_pilot"].any()
    assert len(long_table(engine, study_id, include_pilot=True)) == 6
    assert len(participant_table(engine, study_id)) == 1


def test_synthetic_answers_are_in_range_and_follow_the_outcome() -> None:
    good = synthetic_answers([ECE, TLX], "success", seed=1)
    bad = synthetic_answers([ECE, TLX], "crash", seed=1)
    assert set(good) == {"ease", "control", "effect", *list(good)[3:]} and len(good) == 8
    assert all(1 <= v <= 5 for k, v in good.items() if k in ("ease", "control", "effect"))
    assert all(1 <= v <= 7 for v in good.values())
    assert sum(good[k] for k in ("ease", "control", "effect")) > sum(
        bad[k] for k in ("ease", "control", "effect")
    )
    assert synthetic_answers([ECE], "success", seed=3) == synthetic_answers([ECE], "success", 3)


def _cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "study.cli", *args],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
    )


# Five CLI processes (their imports are the cost): SQLite only; the same paths run on PostgreSQL
# in-process above, and `disco serve --db` / `disco db upgrade --db` take PostgreSQL URLs in
# tests/test_app_two_servers.py and tests/test_study_db.py.
@pytest.mark.parametrize("db_backend", ["sqlite"])
def test_cli_create_bots_export(db_url: str, tmp_path: Path) -> None:
    url = db_url
    config = tmp_path / "study.toml"
    config.write_text(
        'task = "intersection"\ntrials_per_condition = 1\n[practice]\nduration_s = 0\n'
        '[[conditions]]\nlabel = "A"\n[[conditions]]\nlabel = "B"\n'
    )
    created = _cli("study", "create", "--config", str(config), "--db", url)
    assert created.returncode == 0, created.stderr
    study_id = json.loads(created.stdout)["study_id"]
    ran = _cli("bots", "--study", str(study_id), "--participants", "2", "--db", url)
    assert ran.returncode == 0, ran.stderr
    assert json.loads(ran.stdout)["trials_run"] == 4
    out = tmp_path / "long.parquet"
    exported = _cli(
        "export", "--study", str(study_id), "--format", "parquet", "--out", str(out),
        "--include-pilot", "--db", url,
    )  # fmt: skip
    assert exported.returncode == 0, exported.stderr
    table = pd.read_parquet(out)
    assert tuple(table.columns[:29]) == LONG_COLUMNS and len(table) == 4
    people = tmp_path / "people.csv"
    assert (
        _cli(
            "export", "--study", str(study_id), "--out", str(people), "--participants", "--db", url
        ).returncode
        == 0
    )
    assert pd.read_csv(people).empty  # only bots so far: none by default

    bad = tmp_path / "bad.toml"
    bad.write_text('task = "intersection"\ntrials_per_condition = 0\n')
    failed = _cli("study", "create", "--config", str(bad), "--db", url)
    assert failed.returncode == 2 and "trials_per_condition" in failed.stderr
    assert failed.stderr.startswith("error: ")
