"""A process's memory, read from ``/proc`` (Linux): the one reader the learner, the
benchmarks and the tests use; and how glibc's allocator keeps what the process frees."""

from __future__ import annotations

import ctypes
import ctypes.util
import os
from pathlib import Path

KEPT_HEAP_BYTES = 1 << 30
"""Allocations below this come from the heap, and up to this much freed memory stays in it."""


def keep_freed_memory(limit: int = KEPT_HEAP_BYTES) -> bool:
    """Keep freed memory in glibc's heap instead of handing it back; False off glibc.

    By default glibc maps every allocation over its mmap threshold (32 MB at most) and
    unmaps it when freed, and trims the heap's free top, so a process that allocates
    large tensors again and again page-faults its way through each one. A dense pass
    of 8 states (block-align stage 8) took 65-106 ms that way and 33 ms with the heap
    kept, and a crop-and-batch decision 830 ms against 210 ms (docs/notebook/benchmarks.md).
    Allocations of a few tens of MB can still be mapped anew now and then.
    An eval of peg-in-hole at 2.5 mm with refinement spent 12.1 s in the kernel that
    way and 2.0 s with the heap kept (88.6 against 50.2 s of wall time, loaded machine).
    Every ``deictic`` command calls it (cli.main), and so does the server's start
    (server.serving.build_state, for launches outside the console script). The price:
    the process keeps its peak footprint, which ``VmHWM`` counts anyway.
    """
    name = ctypes.util.find_library("c")
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError, TypeError):
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    return bool(mallopt(m_mmap_threshold, limit)) and bool(mallopt(m_trim_threshold, limit))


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
