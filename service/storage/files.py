"""Durable file writes: a file replaced whole or not at all, and fsync'ed with its folder."""

from __future__ import annotations

import errno
import os
from io import FileIO
from pathlib import Path


def write_atomic(path: Path, data: str | bytes) -> None:
    """Replace ``path`` with ``data`` whole or not at all: written beside it (``.<name>.partial``), fsync'ed,
    renamed over it, and the folder fsync'ed so that the rename survives a crash. On OSError (a full disk) the
    partial copy is removed and the old file, if any, is left as it was."""
    partial = path.with_name(f".{path.name}.partial")
    try:
        with open(partial, "wb") as handle:
            handle.write(data.encode() if isinstance(data, str) else data)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(partial, path)
    except OSError:
        partial.unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def make_folder(folder: Path) -> None:
    """Create ``folder`` and its missing parents, each made durable in the folder above it (fsync'ed)."""
    missing = []
    while not folder.is_dir():
        missing.append(folder)
        folder = folder.parent
    for path in reversed(missing):
        path.mkdir(exist_ok=True)
        fsync_folder(path.parent)


def fsync_folder(folder: Path) -> None:
    """Make the folder's entries (files created, renamed or removed in it) durable."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_all(handle: FileIO, data: bytes) -> None:
    """Write all of ``data`` to an unbuffered file (a raw file writes what fits and reports the rest as an
    OSError)."""
    view = memoryview(data)
    while view:
        written = handle.write(view)
        if not written:
            raise OSError(errno.EIO, "the file took no bytes")
        view = view[written:]
