"""C sources built into a shared library at first use, cached per user: the one build rule of
the project's C kernels (:mod:`policies.diffusion.engine`, :mod:`sim.intersection.kernels`).

The compiler is ``$CC`` (which may carry arguments, ``ccache gcc``), else ``cc``, else ``gcc``.
The library goes to the per-user cache (``$DISCO_KERNEL_CACHE``, else
``$XDG_CACHE_HOME/disco-study/kernels``) under a name keyed by the sources, the compile and
link flags, the compiler's version, the machine and the caller's ``extra_key``; with a flag
that builds for this CPU (``-march=native``, ``-mcpu=native``, ``-mtune=native``) the key also
covers what that flag resolves to and the CPU's feature flags, so a cache shared between
machines never hands one a library built for another. Nothing is downloaded.

Each source is compiled with the compile flags only and the objects are then linked with the
link flags only: ``-ffast-math`` at link time would add ``crtfastmath.o``, which turns on
flush-to-zero for the whole process when the library is loaded. The library is built in a
temporary directory beside its final name and renamed into place, so concurrent processes may
race to build it. A cache that cannot be written (a read-only home) falls back to a per-user
directory in the temp dir, used only if this user alone can write it; a cached file that does
not load (a full disk, say) is built again, once.

Failures are :class:`BuildError` (an :class:`OSError`): no compiler, a compiler that fails, a
temp dir that is not private. The callers keep their own off-switches, state and status lines;
this module keeps none.
"""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import stat
import subprocess
import tempfile
from collections.abc import Sequence
from pathlib import Path

from core.settings import get_settings

COMPILE_TIMEOUT_S = 120
QUERY_TIMEOUT_S = 30
#: Flags that build for the CPU at hand: with one of them the key covers that CPU.
NATIVE_FLAGS = ("-march=native", "-mcpu=native", "-mtune=native")


class BuildError(OSError):
    """A library that cannot be built here: no compiler, a failed compile, an unsafe dir."""


def cache_dir() -> Path:
    """Where compiled libraries are kept (``$DISCO_KERNEL_CACHE`` overrides)."""
    configured = get_settings().kernel_cache
    if configured is not None:
        return configured
    base = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
    return Path(base) / "disco-study" / "kernels"


def private_temp_dir() -> Path:
    """A per-user temp dir for the libraries that no one else can have planted a library in.

    Refused (:class:`BuildError`) unless it is a directory (not a link) owned by this user and
    writable by no one else.
    """
    uid = os.getuid() if hasattr(os, "getuid") else None
    path = Path(tempfile.gettempdir()) / f"disco-study-kernels-{uid if uid is not None else 'u'}"
    path.mkdir(mode=0o700, exist_ok=True)
    st = os.lstat(path)
    if (
        not stat.S_ISDIR(st.st_mode)
        or (uid is not None and st.st_uid != uid)
        or (st.st_mode & (stat.S_IWGRP | stat.S_IWOTH))
    ):
        raise BuildError(f"{path} is not a private directory of this user: not using it")
    return path


def compiler() -> list[str]:
    """The C compiler's command line: ``$CC`` (split, its program resolved), else ``cc``."""
    if os.environ.get("CC"):
        cc = shlex.split(os.environ["CC"])  # may carry arguments ("ccache gcc")
        exe = shutil.which(cc[0]) if cc else None
        if exe is None:
            raise BuildError(f"CC={os.environ['CC']} is not an executable")
        return [exe, *cc[1:]]
    exe = shutil.which("cc") or shutil.which("gcc")
    if exe is None:
        raise BuildError("no C compiler (install gcc, or set CC)")
    return [exe]


def cpu_flags() -> str:
    """This CPU's feature flags (``/proc/cpuinfo``'s ``flags`` line), else its processor name."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line
    except OSError:
        pass
    return platform.processor()


def _query(cc: Sequence[str], *args: str) -> str:
    return subprocess.run(
        [*cc, *args], capture_output=True, text=True, timeout=QUERY_TIMEOUT_S
    ).stdout


def build_key(
    cc: Sequence[str],
    sources: Sequence[Path],
    compile_flags: Sequence[str],
    link_flags: Sequence[str] = ("-lm",),
    extra_key: str = "",
) -> str:
    """The cache key of a build: what the library's machine code depends on (module doc)."""
    parts = [*(Path(src).read_text() for src in sources)]
    parts += [" ".join(compile_flags), " ".join(link_flags), _query(cc, "--version")]
    parts += [platform.system(), platform.machine(), extra_key]
    native = [flag for flag in compile_flags if flag in NATIVE_FLAGS]
    if native:
        # what the native flag resolves to (GCC), beside /proc/cpuinfo's flags: the key must
        # differ between CPUs that the library may not run on
        parts += [_query(cc, *native, "-Q", "--help=target"), cpu_flags()]
    return hashlib.sha256("\0".join(parts).encode()).hexdigest()[:16]


def _compile(
    cc: Sequence[str],
    sources: Sequence[Path],
    compile_flags: Sequence[str],
    link_flags: Sequence[str],
    out: Path,
) -> None:
    """Compile ``sources`` and link them into ``out`` atomically (processes may race here)."""
    out.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=out.parent) as tmp:
        objs = [Path(tmp) / f"{i}_{Path(src).stem}.o" for i, src in enumerate(sources)]
        lib = Path(tmp) / out.name
        cmds = [
            [*cc, *compile_flags, "-c", str(src), "-o", str(obj)]
            for src, obj in zip(sources, objs, strict=True)
        ]
        cmds.append([*cc, "-shared", *map(str, objs), "-o", str(lib), *link_flags])
        for cmd in cmds:
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=COMPILE_TIMEOUT_S)
            if done.returncode != 0:
                raise BuildError(f"{' '.join(cmd)} failed: {done.stderr.strip()[:500]}")
        os.replace(lib, out)


def build_library(
    name: str,
    sources: Sequence[Path],
    compile_flags: Sequence[str],
    link_flags: Sequence[str] = ("-lm",),
    extra_key: str = "",
    *,
    rebuild: bool = False,
) -> Path:
    """The path of the library ``name_<key>.so`` built from ``sources``, compiled now unless a
    cached build is there (``rebuild``: compile it again anyway).

    In the cache dir, else (it cannot be written) in :func:`private_temp_dir`. Raises
    :class:`BuildError` when it cannot be built, :class:`subprocess.TimeoutExpired` when the
    compiler hangs.
    """
    if not sources:
        raise ValueError(f"no sources for {name}")
    cc = compiler()
    key = build_key(cc, sources, compile_flags, link_flags, extra_key)
    path = cache_dir() / f"{name}_{key}.so"
    if rebuild or not path.is_file():
        try:
            _compile(cc, sources, compile_flags, link_flags, path)
        except BuildError:
            raise
        except OSError:  # an unwritable cache (read-only home): a private temp dir
            path = private_temp_dir() / path.name
            if rebuild or not path.is_file():
                _compile(cc, sources, compile_flags, link_flags, path)
    return path


def load_library(
    name: str,
    sources: Sequence[Path],
    compile_flags: Sequence[str],
    link_flags: Sequence[str] = ("-lm",),
    extra_key: str = "",
) -> ctypes.CDLL:
    """The library of :func:`build_library`, loaded (its path is the result's ``_name``).

    A cached file that does not load (a full disk, say) is built again, once; a second failure
    to load is the :class:`OSError` of :class:`ctypes.CDLL`.
    """
    path = build_library(name, sources, compile_flags, link_flags, extra_key)
    try:
        return ctypes.CDLL(str(path))
    except OSError:
        path = build_library(name, sources, compile_flags, link_flags, extra_key, rebuild=True)
        return ctypes.CDLL(str(path))
