"""Opening the study database: URL, engine settings, Alembic migrations, revision checks.

The URL is the argument, else ``$DISCO_DATABASE_URL``, else ``sqlite:///./disco.db``. SQLite
connections get ``foreign_keys=ON``, WAL journaling, a busy timeout and ``BEGIN IMMEDIATE``
transactions (a writer takes the lock up front, so two processes never dead-lock upgrading a
read lock); :func:`read_transaction` begins ``DEFERRED`` instead (a reader needs no lock).
PostgreSQL (``postgresql+psycopg://…``, the ``postgres`` extra) runs at its default READ
COMMITTED; the study code locks the rows it changes (:mod:`study.session.flow`), and a
migration holds a transaction-level advisory lock, so servers starting together on one database
migrate it once. :func:`open_database` is what the server and the CLI call: it upgrades the
schema to the code's head revision (``upgrade=True``) and refuses, naming the revision, a
database that is corrupt, not a database, unreachable, or at a revision this code does not know
(written by newer code).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Engine, create_engine, event, inspect, make_url, text
from sqlalchemy import exc as sa_exc
from sqlalchemy.orm import Session, sessionmaker

from core.settings import DEFAULT_DATABASE_URL, env_name, get_settings
from study.errors import DatabaseError

ENV_VAR = env_name("database_url")
DEFAULT_URL = DEFAULT_DATABASE_URL


def migrations_dir() -> Path:
    """Where the Alembic scripts live (the ``migrations`` package)."""
    import migrations

    return Path(migrations.__file__).resolve().parent


def database_url(url: str | None = None) -> str:
    """The database URL to use: ``url``, else ``$DISCO_DATABASE_URL``, else ``./disco.db``."""
    return url or get_settings().database_url


def make_engine(url: str | None = None) -> Engine:
    """An engine for ``url`` with the study's SQLite settings (no schema check).

    A bad URL, or one whose driver is not installed (PostgreSQL: ``pip install
    'disco-study[postgres]'``), is a :class:`DatabaseError` saying so."""
    resolved = database_url(url)
    try:
        # Elsewhere than SQLite a server restart or a dropped connection costs one ping on the
        # next checkout, not a failed request.
        ping = make_url(resolved).get_backend_name() != "sqlite"
        engine = create_engine(resolved, pool_pre_ping=ping)
    except (sa_exc.ArgumentError, sa_exc.NoSuchModuleError) as exc:
        raise DatabaseError(f"bad database URL {resolved!r}: {exc}") from None
    except ImportError as exc:  # the dialect is known, its driver is not installed
        shown = make_url(resolved).render_as_string(hide_password=True)
        hint = " (pip install 'disco-study[postgres]')" if shown.startswith("postgres") else ""
        raise DatabaseError(f"database URL {shown!r} needs a driver: {exc}{hint}") from None
    if engine.dialect.name == "sqlite":
        memory = engine.url.database in (None, "", ":memory:")

        @event.listens_for(engine, "connect")
        def _sqlite_connect(dbapi_conn: Any, record: Any) -> None:
            dbapi_conn.isolation_level = None  # we emit BEGIN ourselves
            cur = dbapi_conn.cursor()
            cur.execute("PRAGMA foreign_keys=ON")
            cur.execute("PRAGMA busy_timeout=30000")
            if not memory:
                cur.execute("PRAGMA journal_mode=WAL")
                cur.execute("PRAGMA synchronous=NORMAL")
            cur.close()

        @event.listens_for(engine, "begin")
        def _sqlite_begin(conn: Any) -> None:
            # a writer takes the lock up front; a reader (read_transaction) takes none
            reader = conn.get_execution_options().get(READ_ONLY, False)
            conn.exec_driver_sql("BEGIN DEFERRED" if reader else "BEGIN IMMEDIATE")

    return engine


def session_factory(engine: Engine) -> sessionmaker[Session]:
    """ORM sessions on ``engine`` whose objects stay readable after commit."""
    return sessionmaker(engine, expire_on_commit=False)


@contextmanager
def transaction(engine: Engine) -> Iterator[Session]:
    """One ORM session in one transaction: committed on success, rolled back on error."""
    with session_factory(engine).begin() as session:
        yield session


READ_ONLY = "disco_read_only"  # the execution option of read_transaction's connections


@contextmanager
def read_transaction(engine: Engine) -> Iterator[Session]:
    """One ORM session in a transaction that only reads (what a status poll needs). On SQLite
    it begins ``DEFERRED``: in WAL mode a reader sees the last commit without any lock, where
    ``BEGIN IMMEDIATE`` would queue every read behind the one write lock — with a few pages
    polling, reads waited on each other and on SQLite's busy back-off (``disco bench web
    --participants N``). Elsewhere it is :func:`transaction`. Never write in it: on SQLite the
    write could not take the lock it skipped."""
    with session_factory(engine.execution_options(**{READ_ONLY: True})).begin() as session:
        yield session


def alembic_config(engine: Engine | None = None) -> Config:
    """Alembic configuration for the migrations shipped with the code."""
    cfg = Config()
    cfg.set_main_option("script_location", str(migrations_dir()))
    if engine is not None:
        url = engine.url.render_as_string(hide_password=False)
        cfg.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return cfg


def head_revision() -> str:
    """The newest revision the code knows."""
    head = ScriptDirectory.from_config(alembic_config()).get_current_head()
    if head is None:
        raise DatabaseError("no migrations found")
    return head


def known_revisions() -> set[str]:
    """Every revision the code's migrations define."""
    return {s.revision for s in ScriptDirectory.from_config(alembic_config()).walk_revisions()}


def _where(engine: Engine) -> str:
    return engine.url.render_as_string(hide_password=True)


def current_revision(engine: Engine) -> str | None:
    """The database's Alembic revision (None for an empty database); checks it is readable."""
    try:
        with engine.connect() as conn:
            tables = inspect(conn).get_table_names()
            rev = MigrationContext.configure(conn).get_current_revision()
    except sa_exc.OperationalError as exc:
        if engine.dialect.name == "sqlite":
            raise DatabaseError(
                f"database {_where(engine)} is corrupt or not a database: {exc.orig}"
            ) from None
        raise DatabaseError(f"cannot open database {_where(engine)}: {exc.orig}") from None
    except sa_exc.DatabaseError as exc:
        raise DatabaseError(
            f"database {_where(engine)} is corrupt or not a database: {exc.orig}"
        ) from None
    if rev is None and set(tables) - {"alembic_version"}:
        raise DatabaseError(
            f"database {_where(engine)} has tables {sorted(tables)} but no Alembic revision; "
            "it is not a disco-study database"
        )
    return rev


def _check_known(engine: Engine, rev: str | None) -> None:
    if rev is not None and rev not in known_revisions():
        raise DatabaseError(
            f"database {_where(engine)} is at revision {rev!r}, which this code does not know "
            f"(its newest is {head_revision()!r}): it was written by a newer disco-study"
        )


def upgrade(engine: Engine, revision: str = "head") -> str:
    """Migrate ``engine``'s database to ``revision``; returns the revision it is at after."""
    _check_known(engine, current_revision(engine))
    _run(engine, command.upgrade, revision)
    return current_revision(engine) or "base"


def downgrade(engine: Engine, revision: str) -> str:
    """Migrate down to ``revision`` (``base`` empties the schema); returns where it is after."""
    _check_known(engine, current_revision(engine))
    _run(engine, command.downgrade, revision)
    return current_revision(engine) or "base"


MIGRATION_LOCK = 0x0D15C0  # the advisory lock key a PostgreSQL migration holds


def _run(engine: Engine, fn: Any, revision: str) -> None:
    cfg = alembic_config(engine)
    with engine.begin() as conn:
        if engine.dialect.name == "postgresql":
            # One migration at a time: a second server starting meanwhile waits here, then finds
            # the schema at head (READ COMMITTED: Alembic's next query sees the first's commit).
            conn.execute(text("SELECT pg_advisory_xact_lock(:key)"), {"key": MIGRATION_LOCK})
        cfg.attributes["connection"] = conn
        try:
            fn(cfg, revision)
        except Exception as exc:  # alembic's CommandError for an unknown target revision
            from alembic.util import CommandError

            if isinstance(exc, CommandError):
                raise DatabaseError(f"cannot migrate to {revision!r}: {exc}") from None
            raise


def check_database(engine: Engine) -> None:
    """Raise :class:`DatabaseError` unless the database is at the code's head revision."""
    rev = current_revision(engine)
    _check_known(engine, rev)
    head = head_revision()
    if rev != head:
        raise DatabaseError(
            f"database {_where(engine)} is at revision {rev or 'base (empty)'!r}, the code "
            f"needs {head!r}: run `disco db upgrade`"
        )


def open_database(url: str | None = None, upgrade_schema: bool = True) -> Engine:
    """The engine the app uses: schema upgraded (or checked) to the code's head revision."""
    engine = make_engine(url)
    if upgrade_schema:
        upgrade(engine)
    check_database(engine)
    return engine
