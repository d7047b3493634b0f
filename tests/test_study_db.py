"""The database, on SQLite and on a real PostgreSQL server: Alembic migrations up and down (empty,
step by step and with data), the schema matching the models, constraints enforced, servers
migrating one database at once, SQLite settings, and clear errors for corrupt, foreign,
unreachable or newer-than-code databases."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import func, inspect, select, text

from study.db import (
    MIGRATION_LOCK,
    check_database,
    current_revision,
    database_url,
    downgrade,
    head_revision,
    make_engine,
    open_database,
    transaction,
    upgrade,
)
from study.errors import DatabaseError
from study.models import Base, DemoSet, Event, Participant, Study, StudySession, Trial
from study.session.flow import Flow
from study.store import add_participant, create_study, study_config
from study.testing import quick_study

REPO = Path(__file__).resolve().parents[1]
TABLES = {
    "study",
    "condition",
    "participant",
    "study_session",
    "trial",
    "trajectory",
    "response",
    "demographic_answer",
    "event",
    "runner_lease",
    "demo_set",
    "demonstrator",
    "demo_episode",
    "demo_frames",
    "policy_checkpoint",
    "training_job",
}
DEMO_TABLES = {t for t in TABLES if t.startswith(("demo_", "demonstrator", "policy_", "training_"))}


def _url(tmp_path: Path, name: str = "study.db") -> str:
    return f"sqlite:///{tmp_path / name}"


def test_upgrade_and_downgrade_an_empty_database(db_url: str) -> None:
    engine = make_engine(db_url)
    assert current_revision(engine) is None
    with pytest.raises(DatabaseError, match="run `disco db upgrade`"):
        check_database(engine)
    assert upgrade(engine) == head_revision()
    assert TABLES <= set(inspect(engine).get_table_names())
    check_database(engine)
    assert downgrade(engine, "base") == "base"
    assert set(inspect(engine).get_table_names()) & TABLES == set()
    assert upgrade(engine) == head_revision()


def test_each_migration_goes_up_and_down_and_keeps_the_data(db_url: str) -> None:
    engine = make_engine(db_url)
    assert upgrade(engine, "0001") == "0001"
    assert "runner_lease" not in inspect(engine).get_table_names()
    with engine.begin() as conn:  # the 0001 schema: the models have columns of later revisions
        conn.execute(
            text(
                "INSERT INTO study (name, task, seed, config, task_facts, code_version, "
                "created_at) VALUES ('s', 'intersection', 1, '{}', '{}', 'x', '2026-01-01')"
            )
        )
        study_id = conn.execute(text("SELECT id FROM study")).scalar_one()
    assert upgrade(engine, "0002") == "0002"
    assert "runner_lease" in inspect(engine).get_table_names()
    assert "ix_trial_status" in {ix["name"] for ix in inspect(engine).get_indexes("trial")}
    assert downgrade(engine, "0001") == "0001"
    assert "runner_lease" not in inspect(engine).get_table_names()
    assert "ix_trial_status" not in {ix["name"] for ix in inspect(engine).get_indexes("trial")}
    with transaction(engine) as db:
        assert db.scalar(select(Study.id)) == study_id  # 0002 down kept the 0001 data
    assert upgrade(engine, "0003") == "0003"
    assert DEMO_TABLES <= set(inspect(engine).get_table_names())
    with transaction(engine) as db:
        db.add(
            DemoSet(
                name="s",
                task="block-choice",
                episodes_per_goal=1,
                time_limit_s=20.0,
                code_version="x",
            )
        )
    assert downgrade(engine, "0002") == "0002"
    assert DEMO_TABLES & set(inspect(engine).get_table_names()) == set()
    with transaction(engine) as db:
        assert db.scalar(select(Study.id)) == study_id  # 0003 down kept the older data
    assert upgrade(engine, "0004") == "0004"
    columns = {c["name"] for c in inspect(engine).get_columns("participant")}
    assert {"source", "external_id", "recruitment", "withdrawn_at"} <= columns
    with transaction(engine) as db:
        assert db.get(Study, study_id).open_slug is None  # an old study has no open link
    assert downgrade(engine, "0003") == "0003"
    assert "withdrawn_at" not in {c["name"] for c in inspect(engine).get_columns("participant")}
    with transaction(engine) as db:
        assert db.scalar(select(Study.id)) == study_id  # 0004 down kept the older data
    assert downgrade(engine, "base") == "base"
    assert upgrade(engine) == head_revision()
    check_database(engine)


def test_migrated_schema_matches_the_models(db_url: str) -> None:
    engine = open_database(db_url)
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, Base.metadata) == []


def test_migrations_with_data(db_url: str) -> None:
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    cred = add_participant(engine, study_id)
    view = Flow(engine).open_session(cred.participant_id)
    assert view.n_trials == 6
    assert upgrade(engine) == head_revision()  # upgrading an up-to-date database keeps data
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(Trial)) == 6
        assert db.get(Study, study_id) is not None
    assert downgrade(engine, "base") == "base"  # foreign keys on: children dropped first
    assert set(inspect(engine).get_table_names()) & TABLES == set()
    upgrade(engine)
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(Study)) == 0


START_TOGETHER = """
import sys
from study.db import current_revision, open_database
print("ready", flush=True)
sys.stdin.readline()  # every process migrates at the same moment
print(current_revision(open_database(sys.argv[1])))
"""


def test_servers_starting_together_migrate_the_database_once(db_url: str) -> None:
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", START_TOGETHER, db_url],
            cwd=REPO,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for _ in range(3)
    ]
    for p in procs:  # once all have imported the code
        assert p.stdout is not None and p.stdout.readline() == "ready\n"
    outs = [p.communicate("go\n", timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0, 0], [err for _, err in outs]
    assert [out.strip() for out, _ in outs] == [head_revision()] * 3


def test_a_postgresql_migration_waits_for_the_one_in_progress(pg_cluster: Any) -> None:
    name, url = pg_cluster.new_database()
    try:
        engine = make_engine(url)
        done: list[object] = []
        with engine.connect() as holder:  # stands for a server migrating right now
            holder.execute(text("SELECT pg_advisory_xact_lock(:k)"), {"k": MIGRATION_LOCK})
            second = threading.Thread(target=lambda: done.append(upgrade(make_engine(url))))
            second.start()
            waiting = text(
                "SELECT count(*) FROM pg_locks WHERE locktype = 'advisory' AND NOT granted"
            )
            deadline = time.monotonic() + 60
            while holder.execute(waiting).scalar() == 0:
                assert time.monotonic() < deadline, "the second migration never waited"
                assert second.is_alive(), f"the second migration did not wait: {done}"
                time.sleep(0.05)
            assert done == []
            holder.rollback()  # the first is done: the second goes on
        second.join(60)
        assert done == [head_revision()]
        engine.dispose()
    finally:
        pg_cluster.drop_database(name)


def test_sqlite_settings(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1


def test_a_status_read_does_not_wait_for_a_writer(db_url: str) -> None:
    """Flow.view (every status poll) reads without the write lock: it returns while another
    connection holds an open write transaction, and sees the last commit. (On SQLite it used
    to begin IMMEDIATE and queue behind every writer and every other poll.)"""
    engine = open_database(db_url)
    study_id = create_study(engine, quick_study())
    flow = Flow(engine)
    session_id = flow.open_session(add_participant(engine, study_id).participant_id).session_id
    holding, viewed = threading.Event(), threading.Event()
    released_by: list[str] = []

    def writer() -> None:
        with transaction(engine) as db:
            db.add(Event(study_id=study_id, kind="lock-holder", actor="test", detail={}))
            db.flush()  # the write lock is held from here to the commit
            holding.set()
            released_by.append("view" if viewed.wait(20.0) else "timeout")

    t = threading.Thread(target=writer)
    t.start()
    try:
        assert holding.wait(20.0)
        view = flow.view(session_id)
        viewed.set()
    finally:
        t.join()
    assert released_by == ["view"], "the read waited for the writer's lock"
    assert view.session_id == session_id and view.state == "consent"
    engine.dispose()


def test_foreign_keys_and_checks_are_enforced(db_url: str) -> None:
    engine = open_database(db_url)
    with pytest.raises(Exception, match="(?i)foreign key"):
        with transaction(engine) as db:
            db.add(Participant(study_id=999, code="P1", token_hash="x" * 64))
    sid = create_study(engine, quick_study())
    pid = add_participant(engine, sid).participant_id
    with pytest.raises(Exception, match="(?i)check constraint"):
        with transaction(engine) as db:
            db.add(
                StudySession(
                    study_id=sid, participant_id=pid, order_seed=1, participant_index=0, state="?"
                )
            )


def test_url_comes_from_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISCO_DATABASE_URL", raising=False)
    assert database_url() == "sqlite:///./disco.db"
    url = _url(tmp_path, "env.db")
    monkeypatch.setenv("DISCO_DATABASE_URL", url)
    assert database_url() == url
    engine = open_database()
    assert Path(engine.url.database or "") == tmp_path / "env.db"
    assert database_url("sqlite:///other.db") == "sqlite:///other.db"


def test_newer_than_code_database_names_the_revision(db_url: str) -> None:
    engine = open_database(db_url)
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9f9f_future'"))
    for action in (lambda: open_database(db_url), lambda: check_database(engine)):
        with pytest.raises(DatabaseError, match="revision '9f9f_future'.*newer disco-study"):
            action()


def test_a_corrupt_sqlite_file_and_bad_urls(tmp_path: Path) -> None:
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database" * 200)
    with pytest.raises(DatabaseError, match="corrupt or not a database"):
        open_database(f"sqlite:///{junk}")
    with pytest.raises(DatabaseError, match="bad database URL"):
        make_engine("nonsense://")
    with pytest.raises(DatabaseError, match=r"needs a driver.*asyncpg"):
        make_engine("postgresql+asyncpg://who:secret@localhost/x")
    with pytest.raises(DatabaseError) as info:
        make_engine("postgresql+asyncpg://who:secret@localhost/x")
    assert "secret" not in str(info.value)


def test_a_foreign_database_is_refused(db_url: str) -> None:
    other = make_engine(db_url)
    with other.begin() as conn:
        conn.execute(text("CREATE TABLE things (id INTEGER PRIMARY KEY)"))
    with pytest.raises(DatabaseError, match="no Alembic revision"):
        open_database(db_url)


def test_a_database_that_cannot_be_reached_says_so(pg_cluster: Any) -> None:
    url = pg_cluster.url("no_such_database")
    with pytest.raises(DatabaseError, match=r"cannot open database .*no_such_database"):
        open_database(url)


def test_unknown_target_revision(db_url: str) -> None:
    engine = open_database(db_url)
    with pytest.raises(DatabaseError, match="cannot migrate to 'nope'"):
        downgrade(engine, "nope")
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(Event)) == 0


def test_cli_commands_register_on_an_app_and_upgrade(db_url: str, tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from study.cli import register

    app = typer.Typer()
    register(app)
    result = CliRunner().invoke(app, ["db", "upgrade", "--db", db_url])
    assert result.exit_code == 0, result.output
    assert f'"revision": "{head_revision()}"' in result.output
    assert current_revision(make_engine(db_url)) == head_revision()
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"x" * 4096)
    failed = CliRunner().invoke(app, ["db", "upgrade", "--db", f"sqlite:///{junk}"])
    assert failed.exit_code != 0 and isinstance(failed.exception, DatabaseError)


def test_server_start_upgrades_and_recovers(db_url: str) -> None:
    from study.session.flow import server_start

    engine, flow, recovered = server_start(db_url)
    assert recovered == [] and current_revision(engine) == head_revision()


def test_migration_0006_keeps_the_view_of_studies_stored_before_it(db_url: str) -> None:
    """A study stored without ``[view]`` keeps what its sessions saw (no depth cue, the 10 Hz
    view) instead of today's defaults; one stored with ``[view]`` is left alone."""
    engine = make_engine(db_url)
    assert upgrade(engine, "0005") == "0005"
    old_id = create_study(engine, quick_study())
    new_id = create_study(engine, quick_study(view={"update_hz": 30}))
    with transaction(engine) as db:
        study = db.get(Study, old_id)
        study.config = {k: v for k, v in study.config.items() if k != "view"}  # as 0004 stored
    assert upgrade(engine) == head_revision()
    with transaction(engine) as db:
        old = study_config(db.get(Study, old_id)).view
        new = study_config(db.get(Study, new_id)).view
    assert (old.depth_cues, old.update_hz) == (False, 10.0)
    assert (new.depth_cues, new.update_hz) == (True, 30.0)
    assert downgrade(engine, "0005") == "0005"
