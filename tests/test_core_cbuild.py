"""core.cbuild: C sources built into a cached shared library, the build rule both C kernel
modules (the diffusion engine's, the intersection's) share."""

from __future__ import annotations

import ctypes
import os
import shutil
import stat
from pathlib import Path

import pytest

from core import cbuild

SOURCE = "int disco_answer(int x) { return x + %d; }\n"


@pytest.fixture
def cc() -> str:
    exe = shutil.which("cc") or shutil.which("gcc")
    if exe is None:
        if os.environ.get("CI"):
            pytest.fail("a C compiler must be there under CI")
        pytest.skip("no C compiler")
    return exe


@pytest.fixture
def cache(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> Path:
    """An empty kernel cache (``DISCO_KERNEL_CACHE``) and a private temp dir of this test's."""
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(tmp_path / "cache"))
    (tmp_path / "tmp").mkdir()
    monkeypatch.setattr(cbuild.tempfile, "gettempdir", lambda: str(tmp_path / "tmp"))
    return tmp_path / "cache"


@pytest.fixture
def logged_cc(monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cc: str) -> Path:
    """``$CC`` set to a wrapper of the compiler that logs each command line; the log's path."""
    log = tmp_path / "cc.log"
    wrapper = tmp_path / "logcc"
    wrapper.write_text(f'#!/bin/sh\necho "$@" >> "{log}"\nexec "{cc}" "$@"\n')
    wrapper.chmod(0o755)
    monkeypatch.setenv("CC", str(wrapper))
    return log


def _source(tmp_path: Path, add: int = 1, name: str = "answer.c") -> Path:
    src = tmp_path / name
    src.write_text(SOURCE % add)
    return src


def _answer(lib: ctypes.CDLL, x: int) -> int:
    lib.disco_answer.argtypes, lib.disco_answer.restype = [ctypes.c_int], ctypes.c_int
    return lib.disco_answer(x)


def _compiles(log: Path) -> list[str]:
    return [line for line in log.read_text().splitlines() if " -c " in f" {line} "]


def test_builds_into_the_cache_and_loads(cache: Path, tmp_path: Path, cc: str) -> None:
    path = cbuild.build_library("disco_test", [_source(tmp_path)], ["-O2", "-fPIC"])
    assert path.parent == cache and path.name.startswith("disco_test_") and path.suffix == ".so"
    lib = cbuild.load_library("disco_test", [_source(tmp_path)], ["-O2", "-fPIC"])
    assert lib._name == str(path) and _answer(lib, 41) == 42
    assert list(cache.iterdir()) == [path]  # no temp dir left behind


def test_a_second_call_is_a_cache_hit(cache: Path, tmp_path: Path, logged_cc: Path) -> None:
    src = _source(tmp_path)
    first = cbuild.build_library("disco_test", [src], ["-O2", "-fPIC"])
    assert len(_compiles(logged_cc)) == 1
    before = first.stat().st_mtime_ns
    assert cbuild.build_library("disco_test", [src], ["-O2", "-fPIC"]) == first
    assert len(_compiles(logged_cc)) == 1 and first.stat().st_mtime_ns == before


def test_the_key_covers_sources_flags_link_flags_and_extra_key(
    cache: Path, tmp_path: Path, cc: str
) -> None:
    src = _source(tmp_path)
    key = cbuild.build_key([cc], [src], ["-O2", "-fPIC"])
    assert cbuild.build_key([cc], [src], ["-O2", "-fPIC"]) == key  # stable
    others = {
        cbuild.build_key([cc], [_source(tmp_path, 2, "other.c")], ["-O2", "-fPIC"]),
        cbuild.build_key([cc], [src], ["-O3", "-fPIC"]),
        cbuild.build_key([cc], [src], ["-O2", "-fPIC"], ("-lm", "-lpthread")),
        cbuild.build_key([cc], [src], ["-O2", "-fPIC"], extra_key="v2"),
        cbuild.build_key([cc], [src], ["-O2", "-fPIC", "-march=native"]),
    }
    assert key not in others and len(others) == 5


def test_compile_flags_never_reach_the_link(cache: Path, tmp_path: Path, logged_cc: Path) -> None:
    """-ffast-math at link time would add crtfastmath.o (flush-to-zero for the whole process)."""
    sources = [_source(tmp_path), tmp_path / "two.c"]
    sources[1].write_text("int disco_two(void) { return 2; }\n")
    flags = ["-O2", "-fPIC", "-ffast-math", "-march=native"]
    lib = cbuild.load_library("disco_test", sources, flags, ("-lm",))
    assert _answer(lib, 1) == 2 and lib.disco_two() == 2
    lines = logged_cc.read_text().splitlines()
    assert len(_compiles(logged_cc)) == 2
    assert all("-ffast-math" in line for line in _compiles(logged_cc))
    (link,) = [line for line in lines if "-shared" in line.split()]
    assert "-ffast-math" not in link and link.split()[-1] == "-lm"
    # -march=native: the key asked the compiler what it resolves to on this CPU
    assert any("--help=target" in line for line in lines)


def test_a_corrupt_cached_library_is_rebuilt(cache: Path, tmp_path: Path, cc: str) -> None:
    src = _source(tmp_path, 5)
    path = cbuild.build_library("disco_test", [src], ["-O2", "-fPIC"])
    path.write_bytes(b"not a shared library")  # never loaded in this process before
    lib = cbuild.load_library("disco_test", [src], ["-O2", "-fPIC"])
    assert lib._name == str(path) and _answer(lib, 1) == 6
    assert path.stat().st_size > 100


def test_an_unwritable_cache_falls_back_to_a_private_temp_dir(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cache: Path, cc: str
) -> None:
    blocker = tmp_path / "file"  # a cache "directory" below a regular file cannot be created
    blocker.write_text("x")
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(blocker / "kernels"))
    lib = cbuild.load_library("disco_test", [_source(tmp_path, 7)], ["-O2", "-fPIC"])
    private = tmp_path / "tmp" / f"disco-study-kernels-{os.getuid()}"
    assert Path(lib._name).parent == private and _answer(lib, 1) == 8
    assert stat.S_IMODE(private.stat().st_mode) == 0o700


def test_the_temp_dir_fallback_must_be_private(tmp_path: Path, cache: Path) -> None:
    shared = tmp_path / "tmp" / f"disco-study-kernels-{os.getuid()}"
    shared.mkdir(mode=0o777)
    shared.chmod(0o777)  # as if another user had made it first, writable by all
    with pytest.raises(cbuild.BuildError, match="not a private directory"):
        cbuild.private_temp_dir()
    shared.chmod(0o700)
    assert cbuild.private_temp_dir() == shared
    shared.rmdir()
    shared.symlink_to(tmp_path)  # a link planted in its place is refused too
    with pytest.raises(cbuild.BuildError, match="not a private directory"):
        cbuild.private_temp_dir()


def test_no_compiler_is_a_clear_oserror(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cache: Path
) -> None:
    src = _source(tmp_path)
    monkeypatch.setenv("CC", "/nonexistent/cc")
    with pytest.raises(OSError, match="CC=/nonexistent/cc is not an executable"):
        cbuild.load_library("disco_test", [src], ["-O2"])
    monkeypatch.delenv("CC")
    monkeypatch.setenv("PATH", str(tmp_path / "empty"))
    with pytest.raises(OSError, match="no C compiler"):
        cbuild.build_library("disco_test", [src], ["-O2"])


def test_cc_may_carry_arguments(monkeypatch: pytest.MonkeyPatch, cc: str) -> None:
    monkeypatch.setenv("CC", f"{Path(cc).name} -pipe")
    assert cbuild.compiler() == [cc, "-pipe"]


def test_a_failing_compiler_is_an_error_not_a_fallback(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, cache: Path
) -> None:
    if shutil.which("false") is None:
        pytest.skip("no `false` program")
    monkeypatch.setenv("CC", "false")
    with pytest.raises(cbuild.BuildError, match="failed"):
        cbuild.build_library("disco_test", [_source(tmp_path)], ["-O2"])
    assert not list((tmp_path / "tmp").iterdir())  # the private temp dir was not tried
    assert not list(cache.iterdir())  # and no temp build dir left behind


def test_the_default_cache_is_the_users(monkeypatch: pytest.MonkeyPatch, tmp_path: Path) -> None:
    monkeypatch.delenv("DISCO_KERNEL_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert cbuild.cache_dir() == tmp_path / "disco-study" / "kernels"
    monkeypatch.setenv("DISCO_KERNEL_CACHE", str(tmp_path / "k"))
    assert cbuild.cache_dir() == tmp_path / "k"
