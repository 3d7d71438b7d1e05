"""Which episodes a learner has seen: per (worker, incarnation) stream, by sequence number.

Two views of the same streams: every episode that *arrived* (the dedup on arrival)
and every episode the replay *holds* (saved with the run state). A restarted
learner starts its arrivals from what its restored replay holds, so it drops a
resent episode it has and takes one the dead learner took after its last save.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

STREAM_SEP = "|"
"""Between worker id and incarnation in the saved state (ids are key-safe)."""


@dataclass
class SeenSeqs:
    """Sequence numbers seen from one stream: the highest, and a window below it."""

    top: int = -1
    recent: set[int] = field(default_factory=set)

    WINDOW = 4096

    def to_json(self) -> list[Any]:
        return [self.top, sorted(self.recent)]

    @classmethod
    def from_json(cls, d: list[Any]) -> SeenSeqs:
        return cls(int(d[0]), {int(x) for x in d[1]})

    def copy(self) -> SeenSeqs:
        return SeenSeqs(self.top, set(self.recent))

    def add(self, seq: int) -> bool:
        """True when ``seq`` is new."""
        if seq in self.recent or seq <= self.top - self.WINDOW:
            return False
        self.recent.add(seq)
        if seq > self.top:
            self.top = seq
            floor = seq - self.WINDOW
            if len(self.recent) > 2 * self.WINDOW:
                self.recent = {s for s in self.recent if s > floor}
        return True


class StreamDedup:
    """Arrivals and inserts of every stream."""

    def __init__(self, inserted: dict[tuple[str, int], SeenSeqs] | None = None) -> None:
        self._inserted = dict(inserted or {})
        self._arrived = {k: v.copy() for k, v in self._inserted.items()}

    def arrived(self, worker: str, incarnation: int, seq: int) -> bool:
        """Record an arrival; False for one seen before (a duplicate)."""
        return self._arrived.setdefault((worker, incarnation), SeenSeqs()).add(seq)

    def inserted(self, worker: str, incarnation: int, seq: int) -> None:
        """Record that the replay now holds this episode."""
        self._inserted.setdefault((worker, incarnation), SeenSeqs()).add(seq)

    def to_json(self) -> dict[str, list[Any]]:
        return {f"{w}{STREAM_SEP}{i}": v.to_json() for (w, i), v in self._inserted.items()}

    @classmethod
    def from_json(cls, doc: dict[str, list[Any]]) -> StreamDedup:
        streams = {}
        for key, d in doc.items():
            worker, _, inc = key.rpartition(STREAM_SEP)
            streams[(worker, int(inc))] = SeenSeqs.from_json(d)
        return cls(streams)
