"""Files written whole or not at all, and the container of a resumable training state.

:func:`write_atomic` writes beside the target (``NAME.part``), flushes to disk and renames, so a
reader — or a restart after a crash — sees the old file or the new one, never half of one. Any
write failure removes the part file and raises :class:`WriteError` naming the target: "out of
disk space writing PATH" when the file system is full (``ENOSPC``, or a quota: ``EDQUOT``).

A training state file (:func:`write_state_file`) is a zip of two members, ``meta.json`` (the
format and the step it was saved at, readable without torch, so the web server can check a
state without importing it) and ``state.pt`` (the ``torch.save`` bytes); the zip's CRCs tell an
intact file from a damaged one (:func:`read_state_meta`).
"""

from __future__ import annotations

import errno
import io
import json
import os
import zipfile
from pathlib import Path
from typing import Any

PART_SUFFIX = ".part"
STATE_META = "meta.json"
STATE_PAYLOAD = "state.pt"


class WriteError(OSError):
    """A file that could not be written (the message names it; ``errno`` is the cause's)."""


class StateFileError(ValueError):
    """A training state file that is missing, damaged or not one."""


def part_path(path: str | Path) -> Path:
    """Where :func:`write_atomic` writes ``path`` before renaming it."""
    path = Path(path)
    return path.with_name(path.name + PART_SUFFIX)


def write_atomic(path: str | Path, data: bytes) -> Path:
    """Write ``data`` to ``path`` whole or not at all (parents created); returns the path.

    Raises :class:`WriteError` ("out of disk space writing PATH" for a full disk) after removing
    the part file; the file that was at ``path`` before is untouched."""
    path = Path(path)
    part = part_path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with open(part, "wb") as fh:
            fh.write(data)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(part, path)
    except OSError as exc:
        try:
            part.unlink(missing_ok=True)
        except OSError:
            pass
        raise _write_error(path, exc) from None
    _sync_folder(path.parent)
    return path


def _write_error(path: Path, exc: OSError) -> WriteError:
    if exc.errno in (errno.ENOSPC, errno.EDQUOT):
        err = WriteError(f"out of disk space writing {path}")
    else:
        err = WriteError(f"could not write {path}: {exc.strerror or exc}")
    err.errno = exc.errno
    return err


def _sync_folder(folder: Path) -> None:
    """Make a rename in ``folder`` durable (best effort: not every file system allows it)."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def torch_bytes(obj: Any) -> bytes:
    """``torch.save(obj)`` into memory (so the write to disk is :func:`write_atomic`'s, whose
    errors are ``OSError``s with the cause, where torch's own file writer raises RuntimeError)."""
    import torch

    buf = io.BytesIO()
    torch.save(obj, buf)
    return buf.getvalue()


def write_state_file(path: str | Path, meta: dict[str, Any], payload: bytes) -> Path:
    """Write a training state (``meta``: JSON-able, with ``format`` and ``step``) atomically."""
    buf = io.BytesIO()
    with zipfile.ZipFile(buf, "w", compression=zipfile.ZIP_STORED) as z:
        z.writestr(STATE_META, json.dumps(meta))
        z.writestr(STATE_PAYLOAD, payload)
    return write_atomic(path, buf.getvalue())


def read_state_meta(path: str | Path) -> dict[str, Any]:
    """The ``meta.json`` of an intact state file (every member's CRC checked); raises
    :class:`StateFileError` saying what is wrong."""
    path = Path(path)
    if not path.is_file():
        raise StateFileError(f"no saved state at {path}")
    try:
        with zipfile.ZipFile(path) as z:
            bad = z.testzip()
            if bad is not None:
                raise StateFileError(f"saved state {path} is damaged ({bad})")
            meta = json.loads(z.read(STATE_META))
            z.getinfo(STATE_PAYLOAD)
    except (OSError, zipfile.BadZipFile, KeyError, ValueError) as exc:
        if isinstance(exc, StateFileError):
            raise
        raise StateFileError(f"saved state {path} is damaged or not one: {exc}") from None
    if not isinstance(meta, dict) or not isinstance(meta.get("step"), int):
        raise StateFileError(f"saved state {path} does not say its step")
    return meta


def read_state_payload(path: str | Path) -> bytes:
    """The ``state.pt`` bytes of a state file (:func:`read_state_meta` checks it first)."""
    read_state_meta(path)
    with zipfile.ZipFile(path) as z:
        return z.read(STATE_PAYLOAD)
