"""Atomic file writes: a reader, or a restart after ``kill -9``, sees a whole file or none.

The one way the project replaces a file: checkpoints, run state, the server's store.
"""

from __future__ import annotations

import os
import tempfile
from collections.abc import Callable
from pathlib import Path


def _fsync(path: str | Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write(
    path: Path,
    write: Callable[[str], object],
    mode: int | None = None,
    fsync: bool = False,
) -> None:
    """``write`` a temporary file beside ``path`` and move it into place.

    ``mode``: the file's permissions (None keeps the temporary file's 0600).
    ``fsync``: flush the file and then its directory to disk, so the new file also
    survives a power loss (a crash of the process alone never needs it).
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        write(tmp)
        if mode is not None:
            os.chmod(tmp, mode)
        if fsync:
            _fsync(tmp)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    if fsync:
        _fsync(path.parent)
