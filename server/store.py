"""The policy store: the last K validated versions and an atomic current reference.

A swap is a lock-protected reference assignment. A request reads the current
policy once and keeps that object to the end, so requests in flight finish
on the version they started with while new ones see the new version.
"""

from __future__ import annotations

import threading
from collections import deque

from server.policy import LoadedPolicy


class NoPreviousVersion(LookupError):
    """Rollback asked for with nothing older kept."""


class PolicyStore:
    """Up to ``keep`` versions, oldest first; the newest is serving."""

    def __init__(self, keep: int) -> None:
        if keep < 1:
            raise ValueError("keep at least one version")
        self._lock = threading.Lock()
        self._versions: deque[LoadedPolicy] = deque(maxlen=keep)
        self._serial = 0

    def next_serial(self) -> int:
        """A fresh load number for a policy about to be validated."""
        with self._lock:
            self._serial += 1
            return self._serial

    def current(self) -> LoadedPolicy | None:
        """The serving policy (None before the first load)."""
        with self._lock:
            return self._versions[-1] if self._versions else None

    def swap(self, policy: LoadedPolicy) -> LoadedPolicy | None:
        """Make ``policy`` serve; returns the one it replaced. Drops the oldest beyond K."""
        with self._lock:
            old = self._versions[-1] if self._versions else None
            self._versions.append(policy)
            return old

    def rollback(self) -> LoadedPolicy:
        """Drop the serving version and serve the one before it."""
        with self._lock:
            if len(self._versions) < 2:
                raise NoPreviousVersion("no previous version is kept")
            self._versions.pop()
            return self._versions[-1]

    def history(self) -> list[str]:
        """Kept versions, oldest first."""
        with self._lock:
            return [p.version for p in self._versions]
