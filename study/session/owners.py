"""Who runs a trial, and whether it still does.

A process that runs trials (``disco serve``, a bot run) holds a :class:`Lease`: a
``runner_lease`` row with a random id, its host, its *machine* (boot and PID namespace: where its
PID means something), its PID and the PID's start time, renewed every fifth of
``DISCO_RUNNER_LEASE_S`` on the database's clock (so hosts with skewed clocks agree). A trial it
starts stores the lease id as its ``runner``. A ``running`` trial is *orphaned* — recorded as
aborted and re-run by whichever process finds it
(:meth:`study.session.flow.Flow.recover_interrupted`: a server at start and at every renewal,
``disco bots --resume``) — when its runner

* released its lease (it stopped cleanly, so nothing of it runs), or
* let its lease expire (it died, hung or lost the database; on any host), or
* is on this machine and its process is gone (seen at once, without waiting for the lease; a
  reused PID has another start time, so it is not taken for the runner).

A trial whose runner is a ``host:pid`` (written before revision 0002, or by a
:class:`~study.session.flow.Flow` without a lease) is orphaned when that host is this one and that
PID is dead, as before.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from datetime import UTC, datetime, timedelta
from functools import cache
from pathlib import Path

from sqlalchemy import Engine, func, select
from sqlalchemy.orm import Session

from core.settings import get_settings
from study.db import transaction
from study.models import RunnerLease, utcnow

log = logging.getLogger(__name__)

RENEWALS_PER_LEASE = 5  # a lease is renewed this many times per lease length


def runner_id() -> str:
    """This process as a trial's runner without a lease: ``host:pid``."""
    return f"{socket.gethostname()}:{os.getpid()}"


def owner_alive(owner: str | None) -> bool:
    """Whether the ``host:pid`` process that started a trial still runs (other hosts count as
    alive: only a lease can tell)."""
    if not owner or ":" not in owner:
        return False
    host, _, pid_text = owner.rpartition(":")
    if host != socket.gethostname():
        return True
    try:
        pid = int(pid_text)
    except ValueError:
        return False
    if pid == os.getpid():
        return False  # we are recovering: nothing of ours is running a trial right now
    return _signal_alive(pid)


def _signal_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


@cache
def machine_id() -> str:
    """Where this process's PID is meaningful: the boot id and the PID namespace (Linux), so two
    containers or two hosts with one hostname are told apart; elsewhere the hostname."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
        pidns = os.stat("/proc/self/ns/pid").st_ino
    except OSError:
        return f"host:{socket.gethostname()}"[:120]
    return f"{boot}:{pidns}"


def _proc_stat(pid: int) -> tuple[str, int] | None:
    """(state letter, start time in clock ticks since boot) of ``pid``, None if there is none."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2 :].split()  # after "pid (comm) "
    return fields[0], int(fields[19])


def _has_proc() -> bool:
    return Path("/proc/self/stat").exists()


def process_start(pid: int) -> int | None:
    """The start time of ``pid`` (Linux clock ticks since boot; None where /proc is missing)."""
    stat = _proc_stat(pid) if _has_proc() else None
    return None if stat is None else stat[1]


def process_alive(pid: int, start: int | None) -> bool:
    """Whether process ``pid`` of this machine runs and is the one that started at ``start``
    (a zombie, a PID reused by a later process and a missing PID are all gone)."""
    if not _has_proc():
        return _signal_alive(pid)
    stat = _proc_stat(pid)
    if stat is None or stat[0] in ("Z", "X"):
        return False
    return start is None or stat[1] == start


def database_now(db: Session) -> datetime:
    """Now on the database's clock (PostgreSQL: the server's; SQLite: this host's, the only one
    a SQLite file is shared on), as an aware UTC datetime."""
    if db.get_bind().dialect.name == "sqlite":
        return utcnow()
    value = db.scalar(select(func.now()))
    assert isinstance(value, datetime)
    return value.astimezone(UTC) if value.tzinfo else value.replace(tzinfo=UTC)


def orphan_reason(
    runner: str | None, lease: RunnerLease | None, now: datetime, me: str | None = None
) -> str | None:
    """Why a ``running`` trial of ``runner`` (its lease row, if it has one) is orphaned at
    ``now``, or None while its runner still runs it. ``me`` (this process's lease id) never is."""
    if runner is not None and runner == me:
        return None
    if lease is None:
        return None if owner_alive(runner) else "process gone"
    if lease.stopped_at is not None:
        return "runner stopped"
    if lease.expires_at <= now:
        return "lease expired"
    if lease.machine == machine_id() and not process_alive(lease.pid, lease.pid_start):
        return "process gone"
    return None


class Lease:
    """This process's lease as a runner of trials in one database (see the module docstring).

    :meth:`register` writes the row; :meth:`start` renews it from a daemon thread, calling
    ``on_renew`` after each renewal (a server recovers other runners' orphaned trials there);
    :meth:`release` stops the thread and marks the lease released.
    """

    def __init__(self, engine: Engine, kind: str, lease_s: float | None = None) -> None:
        self.engine = engine
        self.kind = kind
        self.lease_s = float(lease_s if lease_s is not None else get_settings().runner_lease_s)
        self.id = uuid.uuid4().hex
        self.pid = os.getpid()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.renewals = 0
        self.failures = 0

    @property
    def renew_every_s(self) -> float:
        """Seconds between renewals."""
        return self.lease_s / RENEWALS_PER_LEASE

    def register(self) -> Lease:
        """Write the lease row (valid for one lease length from now)."""
        with transaction(self.engine) as db:
            now = database_now(db)
            db.add(
                RunnerLease(
                    id=self.id,
                    kind=self.kind,
                    host=socket.gethostname()[:255],
                    machine=machine_id(),
                    pid=self.pid,
                    pid_start=process_start(self.pid),
                    started_at=now,
                    renewed_at=now,
                    expires_at=now + timedelta(seconds=self.lease_s),
                )
            )
        return self

    def renew(self) -> None:
        """Extend the lease by one lease length from now."""
        with transaction(self.engine) as db:
            row = db.get(RunnerLease, self.id, with_for_update=True)
            if row is None or row.stopped_at is not None:
                return
            now = database_now(db)
            row.renewed_at, row.expires_at = now, now + timedelta(seconds=self.lease_s)
        self.renewals += 1

    def start(self, on_renew: Callable[[], None] | None = None) -> None:
        """Renew from a daemon thread every :attr:`renew_every_s`, then call ``on_renew``; an
        error is logged and the next renewal tried (the lease lapses only if they keep failing)."""
        if self._thread is not None:
            return

        def loop() -> None:
            while not self._stop.wait(self.renew_every_s):
                try:
                    self.renew()
                    if on_renew is not None:
                        on_renew()
                except Exception:
                    self.failures += 1
                    log.exception("renewing runner lease %s failed", self.id)

        self._thread = threading.Thread(target=loop, name=f"lease-{self.kind}", daemon=True)
        self._thread.start()

    def release(self) -> None:
        """Stop renewing and mark the lease released: nothing of this process runs a trial now."""
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(self.renew_every_s + 5.0)
        with transaction(self.engine) as db:
            row = db.get(RunnerLease, self.id, with_for_update=True)
            if row is not None and row.stopped_at is None:
                now = database_now(db)
                row.stopped_at, row.expires_at = now, now


@contextmanager
def held_lease(engine: Engine, kind: str) -> Iterator[Lease]:
    """A registered, renewed lease for the duration of the block, released after it."""
    lease = Lease(engine, kind).register()
    lease.start()
    try:
        yield lease
    finally:
        lease.release()
