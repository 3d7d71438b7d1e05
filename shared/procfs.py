"""A process's memory, read from ``/proc`` (Linux): the one reader the learner, the
benchmarks and the tests use."""

from __future__ import annotations

import os
from pathlib import Path


def status_kb(pid: int, field: str) -> int | None:
    """A ``/proc/<pid>/status`` field in kB (``VmRSS``, ``VmHWM``); None when the process
    or the field is not there."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith(field + ":"):
                return int(line.split()[1])
    except (OSError, ValueError, IndexError):
        return None
    return None


def resident_mb(pid: int | None = None, peak: bool = False, digits: int | None = 1) -> float | None:
    """Resident memory of ``pid`` (this process by default) in MiB, rounded to ``digits``
    (None: not rounded); its peak (``VmHWM``) with ``peak``. None when the process is
    gone or a zombie."""
    kb = status_kb(os.getpid() if pid is None else pid, "VmHWM" if peak else "VmRSS")
    if kb is None:
        return None
    return kb / 1024 if digits is None else round(kb / 1024, digits)
