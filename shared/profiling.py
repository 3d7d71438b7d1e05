"""Where the time goes: wall-clock totals per named section, for profiles.

``with sections("backward"): ...`` adds the block's wall time to
``sections.total["backward"]``. Components hold a :class:`Sections` that is
:data:`OFF` (doing nothing measurable) unless a profile hands them a live one
(``benchmarks/train_profile.py``).
"""

from __future__ import annotations

import time
from collections import defaultdict
from collections.abc import Iterator
from contextlib import contextmanager


class Sections:
    """Accumulated wall time and call counts per section name."""

    def __init__(self, enabled: bool = True) -> None:
        self.enabled = enabled
        self.total: defaultdict[str, float] = defaultdict(float)
        self.count: defaultdict[str, int] = defaultdict(int)

    @contextmanager
    def __call__(self, name: str) -> Iterator[None]:
        if not self.enabled:
            yield
            return
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.total[name] += time.perf_counter() - t0
            self.count[name] += 1

    def reset(self) -> None:
        self.total.clear()
        self.count.clear()


OFF = Sections(enabled=False)
"""The shared do-nothing instance every component starts with."""
