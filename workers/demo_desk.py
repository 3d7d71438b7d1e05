"""Which worker a Zenoh learner asks for the stage's oracle demonstrations.

The learner asks the worker heard from most recently, and another once that one
has been quiet for :data:`QUIET_S`; the request lists the demonstrations still
missing and their reset seeds (``workers.core.LearnerCore.demo_seeds``).
"""

from __future__ import annotations

import time
from contextlib import AbstractContextManager
from typing import Any

from shared.wire import DemoRequest
from workers.core import LearnerCore

QUIET_S = 30.0
"""A worker asked for demonstrations that sends nothing for this long is replaced."""


class DemoDesk:
    """Who is heard, and who plays the demonstrations."""

    def __init__(self) -> None:
        self._heard_at: dict[str, float] = {}
        """worker id -> when its last message arrived."""
        self._worker: str | None = None

    def heard(self, worker_id: str) -> None:
        self._heard_at[worker_id] = time.monotonic()

    def reset(self) -> None:
        """A new stage: choose the worker anew."""
        self._worker = None

    def request(self, core: LearnerCore, lock: AbstractContextManager[Any]) -> DemoRequest | None:
        """The demonstrations ``core`` still misses, asked of a live worker; None when
        all are in or no worker is heard. ``lock``: the one that guards ``core``."""
        with lock:
            return self._request(core)

    def _request(self, core: LearnerCore) -> DemoRequest | None:
        missing = core.demos_missing()
        if not missing:
            return None
        now = time.monotonic()
        live = {w: t for w, t in self._heard_at.items() if now - t < QUIET_S}
        if self._worker not in live:
            self._worker = max(live, key=lambda w: live[w]) if live else None
        if self._worker is None:
            return None
        return DemoRequest(
            worker_id=self._worker, stage=core.stage, indices=missing, seeds=core.demo_seeds()
        )
