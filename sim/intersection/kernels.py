"""The intersection's C kernels (:file:`kernels.c`): the range sensor's table lookup, the
footprint-versus-off-road test, the exit-region test and the bicycle step, each computing
exactly what its numpy counterpart computes.

Compiled at first use with the system's C compiler (``$CC``, else ``cc``) into the per-user
kernel cache that the copilot's kernels share, by :mod:`core.cbuild`, keyed by the source, the
flags, the compiler's version and the machine architecture. The flags forbid fast-math and
fused multiply-adds (``-ffp-contract=off``): every product, sum and quotient is rounded once,
as numpy rounds it, so the kernels' arithmetic is bit-identical to numpy's (their libm calls
are checked against numpy's before use). Without a compiler, or with ``DISCO_SIM_KERNELS=0``,
:func:`load_library` returns None, :func:`status` says why, and the callers use their numpy
code: the same results, slower.
"""

from __future__ import annotations

import ctypes
import subprocess
import threading
from pathlib import Path

from core import cbuild
from core.settings import get_settings

SOURCE = Path(__file__).with_name("kernels.c")
LIBRARY = "disco_sim"  # the cached file's name: disco_sim_<key>.so
#: Compile flags: no fast-math, no fused multiply-adds, so each operation rounds as numpy's does.
FLAGS = ("-O2", "-fPIC", "-ffp-contract=off", "-fno-fast-math", "-std=c11")
LINK_FLAGS = ("-lm",)
_LOCK = threading.Lock()
_STATE: dict[str, object] = {}


def _mode_off() -> bool:
    return not get_settings().sim_kernels


def _build_and_load() -> ctypes.CDLL:
    lib = cbuild.load_library(LIBRARY, (SOURCE,), FLAGS, LINK_FLAGS)
    i64, f64, p = ctypes.c_int64, ctypes.c_double, ctypes.c_void_p
    lib.disco_cast_rays.argtypes = [i64, i64, p, p, p, p, p, p, p, p, i64, i64, i64]
    lib.disco_cast_rays.argtypes += [f64, f64, f64, f64, f64, p]
    lib.disco_cast_rays.restype = None
    lib.disco_ray_directions.argtypes = [i64, i64, p, p, p, p, p, p]
    lib.disco_ray_directions.restype = None
    lib.disco_ranges.argtypes = [i64, i64, p, p, p, p, p, p, p, p, i64, i64, i64]
    lib.disco_ranges.argtypes += [f64, f64, f64, f64, f64, p]
    lib.disco_ranges.restype = None
    lib.disco_rectangle_hits.argtypes = [i64, p, p, p, p, f64, f64, p, i64, p, i64, p]
    lib.disco_rectangle_hits.restype = None
    lib.disco_exit_reached.argtypes = [i64, p, p, p, i64, p]
    lib.disco_exit_reached.restype = None
    lib.disco_observe.argtypes = [i64, p, p, p, p, f64, f64, f64, p, i64, p, i64, p, i64, p, i64]
    lib.disco_observe.argtypes += [p, p, p, i64, i64, i64, f64, f64, f64, f64, f64, p, p, p]
    lib.disco_observe.restype = None
    lib.disco_bicycle.argtypes = [i64, p, p, p, p, p, p, p, *[f64] * 9, p]
    lib.disco_bicycle.restype = None
    _STATE["path"] = lib._name
    return lib


def load_library() -> ctypes.CDLL | None:
    """The compiled kernels (built and cached on first use), or None: use numpy."""
    if "lib" in _STATE:
        return _STATE["lib"]  # type: ignore[return-value]
    with _LOCK:
        if "lib" not in _STATE:
            try:
                if _mode_off():
                    raise OSError("disabled by DISCO_SIM_KERNELS=0")
                lib: ctypes.CDLL | None = _build_and_load()
                status = f"C kernels ({_STATE['path']})"
            except (OSError, subprocess.SubprocessError, AttributeError) as exc:
                lib, status = None, f"numpy only: {exc}"
            _STATE["status"], _STATE["lib"] = status, lib
    return _STATE["lib"]  # type: ignore[return-value]


def status() -> str:
    """One line: whether the kernels are in use, and why not."""
    load_library()
    return str(_STATE["status"])


def _reset_for_tests() -> None:
    with _LOCK:
        _STATE.clear()
