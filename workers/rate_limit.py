"""A Reverb-style samples-per-insert rate limiter between the learner and its actors.

With ``spi`` samples per inserted transition as the target, the limiter keeps
``diff = inserts * spi - samples`` inside ``[-buffer, +buffer]`` (once
``min_inserts`` transitions are in): the learner waits when it would sample
too far ahead of the data, and inserts wait when the actors run too far ahead
of the learner. The waiting insert is what pushes back through the bounded
receive queue and Zenoh's blocking congestion control to the actors, so a fast
actor is slowed down instead of flooding replay, and a slow one does not
starve the learner into overfitting a few episodes. Both sides can never wait
at once because the window is wider than one batch.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass


@dataclass(frozen=True)
class RateLimitConfig:
    """The samples-per-insert target and its tolerance."""

    samples_per_insert: float = 10.0
    """Target transitions sampled per transition inserted (batch 10, one update per step)."""
    min_inserts: int = 100
    """Transitions inserted before the first sample (the learning-starts threshold)."""
    error_buffer: float = 2000.0
    """Samples the learner may run ahead of or behind the target."""

    def __post_init__(self) -> None:
        if self.samples_per_insert <= 0 or self.error_buffer <= 0 or self.min_inserts < 0:
            raise ValueError(f"bad rate limit {self}")


class RateLimiter:
    """Thread-safe insert/sample accounting with blocking waits on either side."""

    def __init__(self, cfg: RateLimitConfig, batch_size: int) -> None:
        if cfg.error_buffer < batch_size:
            raise ValueError("the error buffer must hold at least one batch")
        self.cfg = cfg
        self.batch_size = batch_size
        self.inserts = 0
        self.samples = 0
        self._cond = threading.Condition()
        self._closed = False

    def _diff(self) -> float:
        return (
            max(self.inserts - self.cfg.min_inserts, 0) * self.cfg.samples_per_insert - self.samples
        )

    def can_sample(self) -> bool:
        return (
            self.inserts >= self.cfg.min_inserts
            and self._diff() - self.batch_size >= -self.cfg.error_buffer
        )

    def can_insert(self) -> bool:
        return self._diff() <= self.cfg.error_buffer

    def await_sample(self, timeout: float) -> bool:
        """Wait until a batch may be sampled; False on timeout or close."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or self.can_sample(), timeout)
            return not self._closed and self.can_sample()

    def await_insert(self, timeout: float) -> bool:
        """Wait until transitions may be inserted; False on timeout or close."""
        with self._cond:
            self._cond.wait_for(lambda: self._closed or self.can_insert(), timeout)
            return not self._closed and self.can_insert()

    def inserted(self, n: int) -> None:
        with self._cond:
            self.inserts += n
            self._cond.notify_all()

    def sampled(self, n: int) -> None:
        with self._cond:
            self.samples += n
            self._cond.notify_all()

    def reset(self) -> None:
        """Start counting afresh (replay was emptied, e.g. on a new curriculum stage)."""
        with self._cond:
            self.inserts = self.samples = 0
            self._cond.notify_all()

    def close(self) -> None:
        """Release every waiter for good."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()
