"""Fixtures shared by several test modules."""

from __future__ import annotations

import os
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import pytest


@pytest.fixture(scope="module")
def one_thread() -> Iterator[None]:
    """Tiny torch ops on a shared 2-core machine: intra-op threads only add contention."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """Tiny intersection checkpoints, trained once per session (simulated-evaluation tests)."""
    from filelock import FileLock

    from study.simeval.testing import tiny_checkpoints

    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent  # shared by the workers of one run: trained once, by the first
    folder = base / "simeval-checkpoints"
    with FileLock(str(base / "simeval-checkpoints.lock")):
        return tiny_checkpoints(folder)


@pytest.fixture
def run_cli(capsys: pytest.CaptureFixture[str]) -> Callable[..., tuple[int, str, str]]:
    """Run ``disco ARGS`` in-process; returns (exit code, stdout, stderr)."""
    from app.cli import main

    def run(*args: str) -> tuple[int, str, str]:
        code = 0
        try:
            main(list(args))
        except SystemExit as exc:
            code = int(exc.code or 0)
        out, err = capsys.readouterr()
        return code, out, err

    return run


@pytest.fixture(scope="session", autouse=True)
def _session_file_folders(tmp_path_factory: pytest.TempPathFactory) -> Iterator[None]:
    """Registry and jobs folders for what starts before a test's own (module-scoped servers)."""
    folder = tmp_path_factory.mktemp("disco-session-files")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("DISCO_REGISTRY_DIR", str(folder / "registry"))
        mp.setenv("DISCO_JOBS_DIR", str(folder / "jobs"))
        yield


@pytest.fixture(autouse=True)
def _own_file_folders(
    tmp_path_factory: pytest.TempPathFactory, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Each test its own registry and jobs folders: with PostgreSQL (or no SQLite file) they
    default to the working directory, which must not collect the tests' checkpoints."""
    folder = tmp_path_factory.mktemp("disco-files")
    monkeypatch.setenv("DISCO_REGISTRY_DIR", str(folder / "registry"))
    monkeypatch.setenv("DISCO_JOBS_DIR", str(folder / "jobs"))


@pytest.fixture(scope="session")
def needs_browser() -> None:
    """Skip — fail under CI=true — naming what is missing when Chromium or Playwright is absent."""
    from app.bench_web import browser_problems

    problems = browser_problems()
    if problems:
        why = "; ".join(problems)
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"browser test cannot run under CI=true: {why}", pytrace=False)
        pytest.skip(why)


@pytest.fixture(scope="module")
def browser(needs_browser: None) -> Iterator[Any]:
    """Debian's Chromium through Playwright (the path and flags `disco bench web` uses)."""
    from playwright.sync_api import sync_playwright

    from app.bench_web import CHROMIUM_ARGS, chromium_path

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium_path(), args=list(CHROMIUM_ARGS))
        try:
            yield b
        finally:
            b.close()


# ----------------------------------------------------------------------------- databases
# Every database test runs on SQLite and on a real PostgreSQL server: a throwaway cluster that
# the test session starts itself (initdb into a temporary folder, the server on a Unix socket
# only, durability off: nothing here must survive a crash), one fresh database per test.
BACKENDS = ("sqlite", "postgresql")


def _postgres_bindir() -> Path | None:
    """Where initdb / pg_ctl are: on the PATH, else Debian's /usr/lib/postgresql/N/bin."""
    import shutil

    found = shutil.which("initdb")
    if found:
        return Path(found).resolve().parent  # pg_ctl is beside the real initdb
    versions = sorted(
        Path("/usr/lib/postgresql").glob("*/bin/initdb"),
        key=lambda p: int(p.parts[-3]) if p.parts[-3].isdigit() else 0,
    )
    return versions[-1].parent if versions else None


class PostgresCluster:
    """A PostgreSQL cluster in a temporary folder, reached on a Unix socket in that folder.

    initdb refuses to run as root: as root, the folder belongs to the ``postgres`` system user
    and the server runs as that user (``runuser``); root still connects through the socket
    (trust authentication: the socket is in a private folder).
    """

    def __init__(self, bindir: Path) -> None:
        import pwd
        import tempfile

        self.bindir = bindir
        self.root = Path(tempfile.mkdtemp(prefix="disco-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "server.log"
        self.as_user: list[str] = []
        if os.geteuid() == 0:
            pg = pwd.getpwnam("postgres")
            os.chown(self.root, pg.pw_uid, pg.pw_gid)
            self.as_user = ["runuser", "-u", "postgres", "--"]
        self._count = 0

    def _run(self, *args: str) -> None:
        import subprocess

        cmd = [*self.as_user, *args]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            log = self.log.read_text() if self.log.exists() else ""
            raise RuntimeError(f"{' '.join(cmd)} failed:\n{done.stdout}{done.stderr}{log}")

    def start(self) -> None:
        self._run(
            str(self.bindir / "initdb"), "-D", str(self.data), "-U", "postgres",
            "--auth=trust", "--encoding=UTF8", "--locale=C", "--no-sync",
        )  # fmt: skip
        options = (
            f"-k {self.root} -c listen_addresses='' -c fsync=off -c synchronous_commit=off "
            "-c full_page_writes=off -c max_connections=300"
        )
        self._run(
            str(self.bindir / "pg_ctl"), "-D", str(self.data), "-l", str(self.log),
            "-o", options, "-w", "-t", "60", "start",
        )  # fmt: skip

    def stop(self) -> None:
        import shutil

        try:
            self._run(str(self.bindir / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop")
        finally:
            shutil.rmtree(self.root, ignore_errors=True)

    def _admin(self, sql: str) -> None:
        import psycopg

        with psycopg.connect(host=str(self.root), user="postgres", dbname="postgres") as conn:
            conn.autocommit = True
            conn.execute(sql)

    def url(self, database: str) -> str:
        """The SQLAlchemy URL of ``database`` on this cluster."""
        return f"postgresql+psycopg://postgres@/{database}?host={self.root}"

    def new_database(self) -> tuple[str, str]:
        """A new empty database: (its name, its URL)."""
        self._count += 1
        name = f"t{os.getpid()}_{self._count}"
        self._admin(f'CREATE DATABASE "{name}"')
        return name, self.url(name)

    def drop_database(self, name: str) -> None:
        """Drop ``name``, closing whatever connections a test left open on it."""
        self._admin(f'DROP DATABASE IF EXISTS "{name}" WITH (FORCE)')


@pytest.fixture(scope="session")
def pg_cluster() -> Iterator[PostgresCluster]:
    """The session's throwaway PostgreSQL cluster; skips — fails under CI=true — naming what is
    missing when PostgreSQL or the psycopg driver is not installed (``make postgresql``)."""
    problems = []
    bindir = _postgres_bindir()
    if bindir is None:
        problems.append("PostgreSQL is not installed (initdb not found): run `make postgresql`")
    if os.geteuid() == 0:
        import pwd

        try:
            pwd.getpwnam("postgres")
        except KeyError:
            problems.append("initdb refuses root and there is no `postgres` user to run it as")
    try:
        import psycopg  # noqa: F401
    except ImportError:
        problems.append("the psycopg driver is missing: pip install -e '.[test,postgres]'")
    if problems:
        why = "; ".join(problems)
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"PostgreSQL tests cannot run under CI=true: {why}", pytrace=False)
        pytest.skip(why)
    assert bindir is not None
    cluster = PostgresCluster(bindir)
    try:
        cluster.start()
    except BaseException:
        cluster.stop()
        raise
    try:
        yield cluster
    finally:
        cluster.stop()


@pytest.fixture(params=BACKENDS)
def db_backend(request: pytest.FixtureRequest) -> str:
    """``sqlite`` or ``postgresql``: a test that takes it runs once on each."""
    return str(request.param)


@pytest.fixture
def new_db_url(
    db_backend: str, request: pytest.FixtureRequest, tmp_path: Path
) -> Iterator[Callable[[], str]]:
    """Make a new, empty database on the test's backend; returns its URL (dropped after)."""
    made: list[str] = []
    cluster: PostgresCluster | None = None
    if db_backend == "postgresql":
        cluster = request.getfixturevalue("pg_cluster")

    def make() -> str:
        if cluster is None:
            made.append(f"study{len(made)}.db")
            return f"sqlite:///{tmp_path / made[-1]}"
        name, url = cluster.new_database()
        made.append(name)
        return url

    yield make
    if cluster is not None:
        for name in made:  # SQLite files go with tmp_path
            cluster.drop_database(name)


@pytest.fixture
def db_url(new_db_url: Callable[[], str]) -> str:
    """The URL of a new, empty database on the test's backend (SQLite file or PostgreSQL)."""
    return new_db_url()


@pytest.fixture(scope="module", params=BACKENDS)
def module_db_url(
    request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[str]:
    """One database per test module and backend (for module-scoped servers); a test pins it to
    one backend with ``@pytest.mark.parametrize("module_db_url", ["sqlite"], indirect=True)``."""
    if request.param == "sqlite":
        yield f"sqlite:///{tmp_path_factory.mktemp('module-db') / 'study.db'}"
        return
    cluster: PostgresCluster = request.getfixturevalue("pg_cluster")
    name, url = cluster.new_database()
    yield url
    cluster.drop_database(name)
