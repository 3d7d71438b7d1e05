"""A publisher's spool: encoded episodes on disk until a learner acknowledges them.

A robot cell's episodes are too dear to hold in memory: the client is killed, the
learner is down for an hour, the cell keeps running. Every episode is written
here before it is published (one file per episode, atomically and fsynced) and
removed only once a learner acknowledged it, so a restarted client sends what is
left with the identity it had.

The identity (worker id, incarnation, next sequence number) is the spool's, not
the process's: a client that restarts on the same spool goes on with the same
incarnation and the next seq, so the learner's duplicate drop (by worker,
incarnation and seq) holds across client restarts too. Layout::

    <spool>/identity.json        {"worker_id", "incarnation", "next_seq"}
    <spool>/<seq:012d>.msg       one encoded transitions message each
"""

from __future__ import annotations

import json
import random
import re
from collections.abc import Callable
from pathlib import Path

from shared.atomic import atomic_write

IDENTITY = "identity.json"
_MSG = re.compile(r"^(\d{12})\.msg$")


class SpoolError(ValueError):
    """A spool that belongs to another worker id, or whose identity file is damaged."""


class Spool:
    """Pending episodes of one publisher, by sequence number."""

    def __init__(self, root: str | Path, worker_id: str) -> None:
        self.root = Path(root)
        self.root.mkdir(parents=True, exist_ok=True)
        path = self.root / IDENTITY
        if path.exists():
            try:
                doc = json.loads(path.read_text())
                owner, inc = str(doc["worker_id"]), int(doc["incarnation"])
                nxt = int(doc["next_seq"])
            except (ValueError, KeyError, TypeError) as e:
                raise SpoolError(f"{path}: not a spool identity ({e})") from None
            if owner != worker_id:
                raise SpoolError(f"{self.root} is the spool of {owner!r}, not of {worker_id!r}")
        else:
            inc, nxt = random.SystemRandom().getrandbits(62), 0
        self.worker_id = worker_id
        self.incarnation = inc
        """Kept for the spool's life: the learner sees one stream across client restarts."""
        # A crash between an episode's file and the identity's update leaves a file
        # at next_seq: never hand its number out twice.
        self.next_seq = max([nxt, *(s + 1 for s in self.seqs())])
        self._save_identity()

    def _save_identity(self) -> None:
        doc = {"worker_id": self.worker_id, "incarnation": self.incarnation}
        text = json.dumps({**doc, "next_seq": self.next_seq})
        atomic_write(self.root / IDENTITY, lambda p: Path(p).write_text(text), fsync=True)

    def _path(self, seq: int) -> Path:
        return self.root / f"{seq:012d}.msg"

    def seqs(self) -> list[int]:
        """Sequence numbers of the episodes still pending, in order."""
        found = (_MSG.match(p.name) for p in self.root.iterdir())
        return sorted(int(m.group(1)) for m in found if m is not None)

    def reserve(self) -> int:
        """The next sequence number (the caller encodes its episode with it, then :meth:`put`)."""
        return self.next_seq

    def append(self, message: Callable[[int], bytes]) -> int:
        """Keep the episode ``message(seq)`` encodes under the next seq; that seq."""
        seq = self.reserve()
        self.put(seq, message(seq))
        return seq

    def put(self, seq: int, raw: bytes) -> None:
        """Keep episode ``seq`` on disk (before it is published); the next seq moves on."""
        if seq != self.next_seq:
            raise SpoolError(f"episode {seq} is not the next one, {self.next_seq}")
        atomic_write(self._path(seq), lambda p: Path(p).write_bytes(raw), fsync=True)
        self.next_seq = seq + 1
        self._save_identity()

    def read(self, seq: int) -> bytes:
        return self._path(seq).read_bytes()

    def drop(self, seq: int) -> None:
        """A learner acknowledged episode ``seq``: forget it."""
        self._path(seq).unlink(missing_ok=True)

    def __len__(self) -> int:
        return len(self.seqs())
