"""A short scheduler slice for a thread at normal priority: the live loop's fallback where
``SCHED_FIFO`` is not allowed (not root, no ``CAP_SYS_NICE``, no rtprio limit).

Linux's fair scheduler (EEVDF, since 6.6) gives each task a *slice*; since 6.12 a task may ask
for a shorter one (``sched_setattr`` with ``SCHED_OTHER`` and ``sched_runtime``, 0.1–100 ms), and
a waking task whose slice is shorter than the running task's may preempt it at once. That is
what a 10 Hz loop that sleeps almost all of its period needs: it wakes on time without taking
more than its fair share, and no privilege is needed (docs/performance.md, ``disco bench web
--participants N --loop-priority 0``). Older kernels accept the call and ignore the value, so
:func:`request_short_slice` reads the slice back and reports only what the kernel kept. Threads
the caller starts later get the default slice (``SCHED_FLAG_RESET_ON_FORK``).

Python has no binding for ``sched_setattr``/``sched_getattr``: they are called through libc's
``syscall`` with the ``struct sched_attr`` layout of ``include/uapi/linux/sched/types.h``
(its first 48 bytes, ``SCHED_ATTR_SIZE_VER0``). Only on 64-bit Linux, where the syscall numbers
below hold; elsewhere both functions answer ``None``.
"""

from __future__ import annotations

import ctypes
import functools
import platform
import struct
import sys

LOOP_SLICE_NS = 100_000
"""The slice the live loop asks for: the kernel's shortest (0.1 ms). The loop's work per period
is short against its period, so it is preempted within it, never kept waiting at its start."""

_SYSCALLS = {  # 64-bit Linux machine -> (sched_setattr, sched_getattr)
    "x86_64": (314, 315),
    "aarch64": (274, 275),
}
_ATTR = struct.Struct("=IIQiIQQQ")  # size, policy, flags, nice, priority, runtime, deadline, period
_SCHED_OTHER = 0
_SCHED_FLAG_RESET_ON_FORK = 0x01


@functools.cache
def _calls() -> tuple[ctypes.CDLL, int, int] | None:
    """libc and the two syscall numbers, or ``None`` where they are not known to hold."""
    if not sys.platform.startswith("linux") or struct.calcsize("P") != 8:
        return None
    numbers = _SYSCALLS.get(platform.machine())
    if numbers is None:
        return None
    try:
        libc = ctypes.CDLL(None)  # the process's own symbols: libc's syscall
    except (OSError, TypeError):
        return None
    libc.syscall.restype = ctypes.c_long
    return libc, numbers[0], numbers[1]


def _get_attr() -> tuple[int, ...] | None:
    calls = _calls()
    if calls is None:
        return None
    libc, _, getattr_nr = calls
    buf = ctypes.create_string_buffer(_ATTR.size)
    size, zero = ctypes.c_uint(_ATTR.size), ctypes.c_uint(0)
    if libc.syscall(ctypes.c_long(getattr_nr), ctypes.c_long(0), buf, size, zero) != 0:
        return None
    return _ATTR.unpack(buf.raw)


def current_slice_ns() -> int | None:
    """The calling thread's slice in ns as the kernel reports it (``None``: not available here,
    or the thread is not under ``SCHED_OTHER``)."""
    attr = _get_attr()
    if attr is None or attr[1] != _SCHED_OTHER:
        return None
    return int(attr[5])


def request_short_slice(slice_ns: int = LOOP_SLICE_NS) -> int | None:
    """Ask for ``slice_ns`` for the calling thread, a ``SCHED_OTHER`` thread (its nice value
    kept). Returns the slice the kernel then reports, or ``None`` where it was refused, ignored
    or not available."""
    calls, attr = _calls(), _get_attr()
    if calls is None or attr is None or attr[1] != _SCHED_OTHER or slice_ns <= 0:
        return None
    libc, setattr_nr, _ = calls
    nice = attr[3]
    packed = _ATTR.pack(
        _ATTR.size, _SCHED_OTHER, _SCHED_FLAG_RESET_ON_FORK, nice, 0, int(slice_ns), 0, 0
    )
    buf = ctypes.create_string_buffer(packed, _ATTR.size)
    if libc.syscall(ctypes.c_long(setattr_nr), ctypes.c_long(0), buf, ctypes.c_uint(0)) != 0:
        return None
    got = current_slice_ns()
    return got if got == slice_ns else None


def describe_slice(slice_ns: int | None) -> str:
    """``", 0.1 ms slice"`` for a granted slice, ``""`` otherwise (appended to "normal")."""
    return "" if slice_ns is None else f", {slice_ns / 1e6:g} ms slice"
