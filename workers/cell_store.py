"""The learner's store of accepted cell episodes: on disk before they are acknowledged.

A sim worker's episode that a learner took but lost in a crash costs nothing; a
robot cell's costs an hour of an operator. So the learner writes each accepted
cell episode here (the message as it came, atomically and fsynced) *before* it
acknowledges it, and a restarted learner reads them all back into its cell
replay and its duplicate drop: an acknowledged cell episode is never lost, and a
resend of one is never taken twice. ``cells.csv`` beside it is the human view:
one row per accepted episode, what the audit counts against the cell's ledger.

    <out>/cell/<n:08d>.msg      the accepted messages, in the order accepted
    <out>/cells.csv             CELL_FIELDS, one row each
"""

from __future__ import annotations

import re
import time
from collections.abc import Iterator
from pathlib import Path

from shared.atomic import atomic_write
from shared.tables import CsvLog
from shared.wire import TransitionsMsg, WireError, decode_transitions

CELL_FIELDS = (
    "accepted",
    "worker_id",
    "incarnation",
    "seq",
    "success",
    "label",
    "served_version",
    "steps",
    "updates",
    "time",
)
"""Columns of ``cells.csv``: the accepted count, the episode's identity and outcome, the
learner's updates when it arrived, and the Unix time."""
_MSG = re.compile(r"^(\d{8})\.msg$")


class CellStore:
    """Accepted cell episodes of one run, in ``out``."""

    def __init__(self, out: Path) -> None:
        self.root = out / "cell"
        self.root.mkdir(parents=True, exist_ok=True)
        self._files = sorted(p for p in self.root.iterdir() if _MSG.match(p.name))
        self._log = CsvLog(out / "cells.csv", CELL_FIELDS, append=True)

    def __len__(self) -> int:
        return len(self._files)

    def stored(self) -> Iterator[TransitionsMsg]:
        """Every accepted episode, in the order accepted (a damaged file is an error: the
        store is written atomically, so one means the disk is at fault)."""
        for path in self._files:
            try:
                yield decode_transitions(path.read_bytes())
            except WireError as e:
                raise WireError(f"{path}: {e}") from None

    def add(self, raw: bytes, msg: TransitionsMsg, updates: int) -> None:
        """Keep an accepted episode (on disk when this returns) and log its row."""
        path = self.root / f"{len(self._files):08d}.msg"
        atomic_write(path, lambda p: Path(p).write_bytes(raw), fsync=True)
        self._files.append(path)
        m = msg.meta
        row = (len(self._files), m.worker_id, m.incarnation, m.seq, int(m.success), m.label)
        more = (m.served_version, m.steps, updates, round(time.time(), 3))
        self._log.write(dict(zip(CELL_FIELDS, (*row, *more), strict=True)))

    def close(self) -> None:
        self._log.close()
