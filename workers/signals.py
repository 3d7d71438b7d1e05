"""SIGTERM and Ctrl-C as a graceful end of a run: the driver stops as its last episode would."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from types import FrameType
from typing import Protocol


class Interruptible(Protocol):
    def interrupt(self) -> None:
        """End the run early, as its last episode would (safe from a signal handler)."""
        ...


@contextmanager
def stop_on_signals(learner: Interruptible) -> Iterator[None]:
    """SIGTERM and SIGINT end ``learner.run`` gracefully (checkpoint, logs, stop broadcast);
    a second one raises KeyboardInterrupt at once. Outside the main thread: nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    seen: list[int] = []

    def handle(signum: int, frame: FrameType | None) -> None:
        seen.append(signum)
        if len(seen) > 1:
            raise KeyboardInterrupt
        learner.interrupt()

    previous = {s: signal.signal(s, handle) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        yield
    finally:
        for s, h in previous.items():
            signal.signal(s, h)
