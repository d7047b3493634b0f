"""How many participants this machine runs live at once: the default of ``disco serve --max-live``.

One function does the derivation (:func:`machine_max_live`); the per-session costs it divides by
are the named constants below. They are the cost of one *live slot* (see :mod:`app.admission`):
a participant whose trials run — the trial's own process with its 10 Hz control loop and the
copilot's planner, the session's viewer process pushing poses, its share of the server's event
loop (input frames at 100 Hz, status polls). What is left after the server's own share, divided by
one slot's cost, is the number of slots; the scarcer of cores and memory decides, and one server
process never takes more than :data:`SERVER_MAX_LIVE`.

The constants are set from ``disco bench web --participants N``, which measures where the live
targets break as participants are added (the command, its figures and the machine live in
docs/performance.md, never here): the per-slot and server cores give the largest N that met
every target there in every run — apart for loops with real-time priority and without, since
the server can tell which its loops will get (:func:`policies.realtime.realtime_allowed`) — and
one server process is never given more (:data:`SERVER_MAX_LIVE`).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

from policies.realtime import realtime_allowed

GIB = 1 << 30

CORES_PER_SLOT: float = 0.375
"""CPU cores one live slot is given when the control loops run at normal priority (no root, no
``CAP_SYS_NICE``, or ``--loop-priority 0``): its trial process (control loop, simulator step,
copilot plans — DiSCo planning every frame), its viewer process, and its input and polls in the
server process, with the headroom a 10 Hz loop needs to wake on time among the other processes
— more than those use on average, which is why it is calibrated on where the targets held
rather than summed."""

CORES_PER_SLOT_REALTIME: float = 0.1875
"""The same with the loops under ``SCHED_FIFO``: a loop then preempts everything else when it
wakes, so a slot needs less headroom."""

MEMORY_PER_SLOT: int = GIB // 2
"""Bytes one live slot needs: the trial process and the session's viewer process, both forked
from the fork server (the copilot's weights and buffers, the simulator, viser) — rounded well up
from what each added session took, so memory is not what limits a machine with cores to
spare."""

SERVER_CORES: float = 0.5
"""Cores kept for the server process itself (uvicorn, the proxy, the database) before any slot."""

SERVER_MAX_LIVE: int = 12
"""Live slots one server process serves, whatever the cores: every session's input socket,
viewer relay and status polls share its one interpreter lock. The most sessions measured with
every participant's input and scene updates on target (docs/performance.md); more at once need
more server processes on one database (docs/experimenter.md)."""

SERVER_MEMORY: int = GIB // 2
"""Memory kept free for the server process's growth and the rest of the machine."""

CGROUP = Path("/sys/fs/cgroup")


@dataclass(frozen=True)
class Resources:
    """What the derivation saw: usable cores, available memory (``None``: unknown), and whether
    the control loops get real-time priority."""

    cores: float
    memory_bytes: int | None
    realtime: bool = False

    def describe(self) -> str:
        loops = "real-time loops" if self.realtime else "loops at normal priority"
        if self.memory_bytes is None:
            return f"{self.cores:g} cores, memory unknown, {loops}"
        return f"{self.cores:g} cores, {self.memory_bytes / GIB:.1f} GiB memory available, {loops}"


def machine_max_live(resources: Resources | None = None) -> int:
    """The default number of live slots: ``min(floor((cores - SERVER_CORES) / per_slot),
    floor((memory - SERVER_MEMORY) / MEMORY_PER_SLOT), SERVER_MAX_LIVE)``, at least 1 (a server
    always runs one participant), where ``per_slot`` is :data:`CORES_PER_SLOT_REALTIME` for
    real-time loops, else :data:`CORES_PER_SLOT`. ``resources`` defaults to this machine's
    (:func:`machine_resources`)."""
    r = resources or machine_resources()
    per_slot = CORES_PER_SLOT_REALTIME if r.realtime else CORES_PER_SLOT
    fit = (r.cores - SERVER_CORES) / per_slot
    n = min(math.floor(fit + 1e-9), SERVER_MAX_LIVE)  # a whole number stays whole, rounded
    if r.memory_bytes is not None:
        n = min(n, (r.memory_bytes - SERVER_MEMORY) // MEMORY_PER_SLOT)
    return max(1, int(n))


def machine_resources(cgroup: Path = CGROUP, loop_priority: int = 0) -> Resources:
    """The cores this process may run on (its CPU affinity, capped by a cgroup CPU quota), the
    memory available to it (``MemAvailable``, capped by what a cgroup memory limit leaves), and
    whether control loops asking for ``SCHED_FIFO`` at ``loop_priority`` would get it (0: they
    do not ask)."""
    return Resources(
        cores=usable_cores(cgroup),
        memory_bytes=available_memory(cgroup),
        realtime=realtime_allowed(loop_priority),
    )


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
