"""A short scheduler slice for a thread at normal priority: the live loop's fallback where
``SCHED_FIFO`` is not allowed (not root, no ``CAP_SYS_NICE``, no rtprio limit).

Linux's fair scheduler (EEVDF, since 6.6) gives each task a *slice*; since 6.12 a task may ask
for a shorter one (``sched_setattr`` with ``SCHED_OTHER`` and ``sched_runtime``, 0.1–100 ms), and
a waking task whose slice is shorter than the running task's may preempt it at once. That is
what a 10 Hz loop that sleeps almost all of its period needs: it wakes on time without taking
more than its fair share, and no privilege is needed (measured with ``disco bench web
--participants N --loop-priority 0``; docs/performance.md). Older kernels accept the call and
ignore the value, so :func:`request_short_slice` reads the slice back and reports only what the
kernel kept.

Python has no binding for ``sched_setattr``/``sched_getattr``: they are called through libc's
``syscall`` with the ``struct sched_attr`` layout of ``include/uapi/linux/sched/types.h``
(its first 48 bytes, ``SCHED_ATTR_SIZE_VER0``).
"""

from __future__ import annotations

import ctypes
import functools
import os
import platform
import struct

LOOP_SLICE_NS = 100_000
"""The slice the live loop asks for: the kernel's shortest (0.1 ms). The loop's work per period
is a few milliseconds, so it is preempted within its period, never kept waiting at its start."""

_SYSCALLS = {  # machine -> (sched_setattr, sched_getattr)
    "x86_64": (314, 315),
    "aarch64": (274, 275),
    "arm64": (274, 275),
}
_ATTR = struct.Struct("=IIQiIQQQ")  # size, policy, flags, nice, priority, runtime, deadline, period
_SCHED_OTHER = 0


@functools.cache
def _libc() -> ctypes.CDLL | None:
    try:
        return ctypes.CDLL(None, use_errno=True)  # the process's own symbols: libc's syscall
    except OSError:
        return None


def current_slice_ns() -> int | None:
    """The calling thread's slice in ns as the kernel reports it (``None``: not available here,
    or the thread is not under the fair scheduler)."""
    calls, libc = _SYSCALLS.get(platform.machine()), _libc()
    if calls is None or libc is None:
        return None
    buf = ctypes.create_string_buffer(_ATTR.size)
    if libc.syscall(calls[1], 0, buf, _ATTR.size, 0) != 0:
        return None
    _, policy, _, _, _, runtime, _, _ = _ATTR.unpack(buf.raw)
    return int(runtime) if policy == _SCHED_OTHER else None


def request_short_slice(slice_ns: int = LOOP_SLICE_NS) -> int | None:
    """Ask for ``slice_ns`` for the calling thread (``SCHED_OTHER``, its nice value kept).
    Returns the slice the kernel then reports, or ``None`` where it was refused or ignored."""
    calls, libc = _SYSCALLS.get(platform.machine()), _libc()
    if calls is None or libc is None or slice_ns <= 0:
        return None
    nice = os.getpriority(os.PRIO_PROCESS, 0)  # the calling thread's (Linux: per thread)
    attr = _ATTR.pack(_ATTR.size, _SCHED_OTHER, 0, nice, 0, int(slice_ns), 0, 0)
    if libc.syscall(calls[0], 0, ctypes.create_string_buffer(attr, _ATTR.size), 0) != 0:
        return None
    got = current_slice_ns()
    return got if got == slice_ns else None


def describe_slice(slice_ns: int | None) -> str:
    """``", 0.1 ms slice"`` for a granted slice, ``""`` otherwise (appended to "normal")."""
    return "" if slice_ns is None else f", {slice_ns / 1e6:g} ms slice"
