"""The database: Alembic migrations up and down (empty and with data), the schema matching the
models, SQLite settings, and clear errors for corrupt or newer-than-code databases."""

from __future__ import annotations

from pathlib import Path

import pytest
from alembic.autogenerate import compare_metadata
from alembic.runtime.migration import MigrationContext
from sqlalchemy import func, inspect, select, text

from study.db import (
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
from study.models import Base, Event, Participant, Study, StudySession, Trial
from study.session.flow import Flow
from study.store import add_participant, create_study
from study.testing import quick_study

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
}


def _url(tmp_path: Path, name: str = "study.db") -> str:
    return f"sqlite:///{tmp_path / name}"


def test_upgrade_and_downgrade_an_empty_database(tmp_path: Path) -> None:
    engine = make_engine(_url(tmp_path))
    assert current_revision(engine) is None
    with pytest.raises(DatabaseError, match="run `disco db upgrade`"):
        check_database(engine)
    assert upgrade(engine) == head_revision()
    assert TABLES <= set(inspect(engine).get_table_names())
    check_database(engine)
    assert downgrade(engine, "base") == "base"
    assert set(inspect(engine).get_table_names()) & TABLES == set()
    assert upgrade(engine) == head_revision()


def test_migrated_schema_matches_the_models(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
    with engine.connect() as conn:
        ctx = MigrationContext.configure(conn, opts={"compare_type": True})
        assert compare_metadata(ctx, Base.metadata) == []


def test_migrations_with_data(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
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


def test_sqlite_settings_and_foreign_keys(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
    with engine.connect() as conn:
        assert conn.exec_driver_sql("PRAGMA journal_mode").scalar() == "wal"
        assert conn.exec_driver_sql("PRAGMA foreign_keys").scalar() == 1
    with pytest.raises(Exception, match="FOREIGN KEY"):
        with transaction(engine) as db:
            db.add(Participant(study_id=999, code="P1", token_hash="x" * 64))
    sid = create_study(engine, quick_study())
    pid = add_participant(engine, sid).participant_id
    with pytest.raises(Exception, match="CHECK constraint"):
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


def test_newer_than_code_database_names_the_revision(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
    with engine.begin() as conn:
        conn.execute(text("UPDATE alembic_version SET version_num = '9f9f_future'"))
    for action in (lambda: open_database(_url(tmp_path)), lambda: check_database(engine)):
        with pytest.raises(DatabaseError, match="revision '9f9f_future'.*newer disco-study"):
            action()


def test_corrupt_and_foreign_databases(tmp_path: Path) -> None:
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"this is not a database" * 200)
    with pytest.raises(DatabaseError, match="corrupt or not a database"):
        open_database(f"sqlite:///{junk}")
    other = make_engine(_url(tmp_path, "other.db"))
    with other.begin() as conn:
        conn.execute(text("CREATE TABLE things (id INTEGER PRIMARY KEY)"))
    with pytest.raises(DatabaseError, match="no Alembic revision"):
        open_database(_url(tmp_path, "other.db"))
    with pytest.raises(DatabaseError, match="bad database URL"):
        make_engine("nonsense://")


def test_unknown_target_revision(tmp_path: Path) -> None:
    engine = open_database(_url(tmp_path))
    with pytest.raises(DatabaseError, match="cannot migrate to 'nope'"):
        downgrade(engine, "nope")
    with transaction(engine) as db:
        assert db.scalar(select(func.count()).select_from(Event)) == 0


def test_cli_commands_register_on_an_app_and_upgrade(tmp_path: Path) -> None:
    import typer
    from typer.testing import CliRunner

    from study.cli import register

    app = typer.Typer()
    register(app)
    url = _url(tmp_path, "cli.db")
    result = CliRunner().invoke(app, ["db", "upgrade", "--db", url])
    assert result.exit_code == 0, result.output
    assert '"revision": "0001"' in result.output
    assert current_revision(make_engine(url)) == head_revision()
    junk = tmp_path / "junk.db"
    junk.write_bytes(b"x" * 4096)
    failed = CliRunner().invoke(app, ["db", "upgrade", "--db", f"sqlite:///{junk}"])
    assert failed.exit_code != 0 and isinstance(failed.exception, DatabaseError)


def test_server_start_upgrades_and_recovers(tmp_path: Path) -> None:
    from study.session.flow import server_start

    engine, flow, recovered = server_start(_url(tmp_path, "server.db"))
    assert recovered == [] and current_revision(engine) == head_revision()
