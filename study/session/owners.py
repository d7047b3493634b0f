"""Who runs a trial: a ``running`` trial stores its runner as ``host:pid``, so a restarted
server can tell a trial whose process died (abort it, schedule its re-run) from one that
another live process is still running (leave it)."""

from __future__ import annotations

import os
import socket


def runner_id() -> str:
    """This process as a trial's runner: ``host:pid``."""
    return f"{socket.gethostname()}:{os.getpid()}"


def owner_alive(owner: str | None) -> bool:
    """Whether the process that started a trial still runs (unknown hosts count as alive)."""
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
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
