"""The intersection's C kernels (:file:`kernels.c`): the range sensor's table lookup, the
footprint-versus-off-road test, the exit-region test and the bicycle step, each computing
exactly what its numpy counterpart computes.

Compiled at first use with the system's C compiler (``$CC``, else ``cc``) into the per-user
kernel cache (``$DISCO_KERNEL_CACHE``, else ``$XDG_CACHE_HOME/disco-study/kernels``, the
copilot's), keyed by the source, the flags, the compiler's version and the machine
architecture. The flags forbid fast-math and fused multiply-adds (``-ffp-contract=off``): every
product, sum and quotient is rounded once, as numpy rounds it, so the kernels' arithmetic is
bit-identical to numpy's (their libm calls are checked against numpy's before use). Without
a compiler, or with ``DISCO_SIM_KERNELS=0``, :func:`load_library` returns None, :func:`status`
says why, and the callers use their numpy code: the same results, slower.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
from pathlib import Path

from core.settings import get_settings

SOURCE = Path(__file__).with_name("kernels.c")
FLAGS = ("-O2", "-fPIC", "-ffp-contract=off", "-fno-fast-math", "-std=c11")
_LOCK = threading.Lock()
_STATE: dict[str, object] = {}


def _mode_off() -> bool:
    return not get_settings().sim_kernels


def _cache_dir() -> Path:
    """Where the library is kept: ``$DISCO_KERNEL_CACHE``, else the user's cache directory."""
    configured = get_settings().kernel_cache
    if configured is not None:
        return configured
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "disco-study" / "kernels"


def _compiler() -> list[str]:
    if os.environ.get("CC"):
        cc = shlex.split(os.environ["CC"])  # may carry arguments ("ccache gcc")
        exe = shutil.which(cc[0]) if cc else None
        if exe is None:
            raise OSError(f"CC={os.environ['CC']} is not an executable")
        return [exe, *cc[1:]]
    exe = shutil.which("cc") or shutil.which("gcc")
    if exe is None:
        raise OSError("no C compiler (install gcc, or set CC)")
    return [exe]


def _compile(cc: list[str], out: Path) -> None:
    """Build the library into ``out`` atomically (concurrent processes may race here)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        lib = Path(tmp) / "kernels.so"
        cmd = [*cc, *FLAGS, "-shared", str(SOURCE), "-o", str(lib), "-lm"]
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
        if done.returncode != 0:
            raise OSError(f"{' '.join(cmd)} failed: {done.stderr.strip()[:500]}")
        os.replace(lib, out)


def _private_dir() -> Path:
    """A per-user directory in the temp dir (for a read-only cache), refused if not private."""
    uid = os.getuid() if hasattr(os, "getuid") else None
    path = Path(tempfile.gettempdir()) / f"disco-study-kernels-{uid if uid is not None else 'u'}"
    path.mkdir(mode=0o700, exist_ok=True)
    st = os.lstat(path)
    if not path.is_dir() or (uid is not None and st.st_uid != uid) or st.st_mode & 0o022:
        raise OSError(f"{path} is not a private directory of this user: not using it")
    return path


def _build_and_load() -> ctypes.CDLL:
    cc = _compiler()
    version = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=30)
    parts = [SOURCE.read_text(), " ".join(FLAGS), version.stdout, platform.machine()]
    key = hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]
    path = _cache_dir() / f"disco_sim_{key}.so"
    if not path.is_file():
        try:
            _compile(cc, path)
        except OSError:  # an unwritable cache (read-only home): a private temp dir
            path = _private_dir() / path.name
            if not path.is_file():
                _compile(cc, path)
    try:
        lib = ctypes.CDLL(str(path))
    except OSError:  # a damaged cache file (a full disk, say): build it again, once
        _compile(cc, path)
        lib = ctypes.CDLL(str(path))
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
    _STATE["path"] = str(path)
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
