"""How many participants this machine runs live at once: the default of ``disco serve --max-live``.

One function does the derivation (:func:`machine_max_live`); the per-session costs it divides by
are the named constants below. They are the cost of one *live slot* (see :mod:`app.admission`):
a participant whose trials run — the trial's own process with its 10 Hz control loop and the
copilot's planner, the session's viser server pushing poses, its share of the server's event loop
(input frames at 100 Hz, status polls). What is left after the server's own share, divided by
one slot's cost, is the number of slots; the scarcer of cores and memory decides, and one server
process never takes more than :data:`SERVER_MAX_LIVE`.

The constants are set from ``disco bench web --participants N``, which measures where the live
targets break as participants are added (the command, its figures and the machine live in
docs/performance.md, never here): the per-slot and server cores give the largest N that met
every per-session target there in every run, with and without real-time priority for the loops,
and one server process is never given more (:data:`SERVER_MAX_LIVE`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

GIB = 1 << 30

CORES_PER_SLOT: float = 0.25
"""CPU cores one live slot is given: its trial process (control loop, simulator step, copilot
plans — DiSCo planning every frame) plus its viewer's pose updates and its input and polls in
the server process, with the headroom the 10 Hz loops need to wake on time — more than those
use on average, which is why it is calibrated on where the targets held rather than summed."""

MEMORY_PER_SLOT: int = GIB // 2
"""Bytes one live slot needs: the trial process forked from the fork server (its copilot's
weights and buffers, the simulator) plus the session's viser server — rounded well up from
what each added session took, so memory is not what limits a machine with cores to spare."""

SERVER_CORES: float = 0.5
"""Cores kept for the server process itself (uvicorn, the proxy, the database) before any slot."""

SERVER_MAX_LIVE: int = 6
"""Live slots one server process serves, whatever the cores: every session's viewer, input
socket and status polls share its one interpreter lock, which is what gave out first as
participants were added (docs/performance.md). More participants at once need more server
processes on one database (docs/experimenter.md)."""

SERVER_MEMORY: int = GIB // 2
"""Memory kept free for the server process's growth and the rest of the machine."""

CGROUP = Path("/sys/fs/cgroup")


@dataclass(frozen=True)
class Resources:
    """What the derivation saw: usable cores and available memory (``None``: unknown)."""

    cores: float
    memory_bytes: int | None

    def describe(self) -> str:
        if self.memory_bytes is None:
            return f"{self.cores:g} cores, memory unknown"
        return f"{self.cores:g} cores, {self.memory_bytes / GIB:.1f} GiB memory available"


def machine_max_live(resources: Resources | None = None) -> int:
    """The default number of live slots: ``min(floor((cores - SERVER_CORES) / CORES_PER_SLOT),
    floor((memory - SERVER_MEMORY) / MEMORY_PER_SLOT), SERVER_MAX_LIVE)``, at least 1 (a server
    always runs one participant). ``resources`` defaults to this machine's
    (:func:`machine_resources`)."""
    r = resources or machine_resources()
    n = min(math.floor((r.cores - SERVER_CORES) / CORES_PER_SLOT), SERVER_MAX_LIVE)
    if r.memory_bytes is not None:
        n = min(n, (r.memory_bytes - SERVER_MEMORY) // MEMORY_PER_SLOT)
    return max(1, int(n))


def machine_resources(cgroup: Path = CGROUP) -> Resources:
    """The cores this process may run on (its CPU affinity, capped by a cgroup CPU quota) and
    the memory available to it (``MemAvailable``, capped by what a cgroup memory limit leaves)."""
    return Resources(cores=usable_cores(cgroup), memory_bytes=available_memory(cgroup))


def usable_cores(cgroup: Path = CGROUP) -> float:
    """``sched_getaffinity`` (else ``os.cpu_count()``), capped by the cgroup's ``cpu.max``."""
    try:
        cores = float(len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        cores = float(os.cpu_count() or 1)
    quota = cgroup_cpu_quota(_read(cgroup / "cpu.max"))
    return min(cores, quota) if quota is not None else cores


def cgroup_cpu_quota(text: str | None) -> float | None:
    """Cores allowed by a cgroup v2 ``cpu.max`` line (``"200000 100000"`` → 2.0; ``"max …"``
    or nothing readable → ``None``)."""
    if not text:
        return None
    parts = text.split()
    if len(parts) != 2 or parts[0] == "max":
        return None
    try:
        quota, period = int(parts[0]), int(parts[1])
    except ValueError:
        return None
    return quota / period if quota > 0 and period > 0 else None


def available_memory(cgroup: Path = CGROUP) -> int | None:
    """``MemAvailable`` of /proc/meminfo, capped by the cgroup's ``memory.max`` minus its
    ``memory.current``; ``None`` where neither can be read."""
    avail: int | None = None
    meminfo = _read(Path("/proc/meminfo")) or ""
    for line in meminfo.splitlines():
        if line.startswith("MemAvailable:"):
            avail = int(line.split()[1]) * 1024
            break
    limit, used = _read(cgroup / "memory.max"), _read(cgroup / "memory.current")
    if limit and used and limit.strip().isdigit() and used.strip().isdigit():
        left = max(0, int(limit) - int(used))
        avail = left if avail is None else min(avail, left)
    return avail


def _read(path: Path) -> str | None:
    try:
        return path.read_text(encoding="ascii").strip()
    except (OSError, UnicodeDecodeError):
        return None
