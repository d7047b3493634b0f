"""Content hashes of files and of dataset directories: the one place that defines them.

Provenance records (a checkpoint's demo set, a comparison's checkpoints) store these digests so
a result can be traced to the exact bytes it came from.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterator
from pathlib import Path

_BLOCK = 1 << 20


def _blocks(path: Path) -> Iterator[bytes]:
    with path.open("rb") as fh:
        yield from iter(lambda: fh.read(_BLOCK), b"")


def file_sha256(path: str | Path) -> str:
    """sha256 of a file's bytes (hex)."""
    h = hashlib.sha256()
    for block in _blocks(Path(path)):
        h.update(block)
    return h.hexdigest()


def dataset_sha256(path: str | Path) -> str:
    """sha256 (hex) of a demo set: a file's :func:`file_sha256`, or a directory's files.

    For a directory, every regular file below it is taken in the order of its relative path
    (POSIX separators, sorted as strings); each adds its path in UTF-8, a NUL byte, its size in
    decimal digits, a NUL byte and its bytes. So a renamed, moved, added or edited file changes
    the digest, and where the directory lies does not.
    """
    path = Path(path)
    if not path.is_dir():
        return file_sha256(path)
    files = sorted((p.relative_to(path).as_posix(), p) for p in path.rglob("*") if p.is_file())
    h = hashlib.sha256()
    for rel, file in files:
        h.update(rel.encode("utf-8") + b"\0" + str(file.stat().st_size).encode("ascii") + b"\0")
        for block in _blocks(file):
            h.update(block)
    return h.hexdigest()
