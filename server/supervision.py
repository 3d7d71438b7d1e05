"""The server's health: the faults of its parts, which /readyz reports, and its threads.

A thread the server starts runs through :meth:`HealthMonitor.spawn`: if it raises,
or returns before shutdown, the failure is logged with its traceback and
recorded as a fault, so /readyz answers 503 with the reason instead of the
thread vanishing. Parts that are not threads (the store directory) report
:meth:`HealthMonitor.fault` and :meth:`HealthMonitor.clear` themselves. Request
work needs no monitoring: its worker threads hand exceptions back to the
route, which answers and logs them.

:func:`monitor` is the one background thread: every ``interval_s`` it checks
that the event loop turns (a gauge of its lag, a log line when it stalls) and
that the store directory can still be written.
"""

from __future__ import annotations

import asyncio
import logging
import threading
import time
from collections.abc import Callable

from server.observability import Metrics
from server.store import VersionDir

log = logging.getLogger("deictic.server")

STALL_S = 0.1
"""Event-loop lag that gets a log line (/livez then answers that much later)."""


class HealthMonitor:
    """The server's health: faults by part name, and the threads started through it."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._faults: dict[str, str] = {}
        self.stop = threading.Event()
        """Set at shutdown: supervised threads return, and their return is no fault."""
        self._threads: list[threading.Thread] = []

    def fault(self, part: str, reason: str) -> None:
        """Record that ``part`` failed (logged once per new reason)."""
        with self._lock:
            new = self._faults.get(part) != reason
            self._faults[part] = reason
        if new:
            log.error("server part failed", extra={"part": part, "reason": reason})

    def clear(self, part: str) -> None:
        """``part`` works again."""
        with self._lock:
            was = self._faults.pop(part, None)
        if was is not None:
            log.info("server part recovered", extra={"part": part})

    def faults(self) -> dict[str, str]:
        """What has failed and why (empty when all is well)."""
        with self._lock:
            return dict(self._faults)

    def spawn(self, name: str, target: Callable[[threading.Event], None]) -> threading.Thread:
        """Run ``target(stop)`` in a daemon thread that cannot die silently."""

        def run() -> None:
            try:
                target(self.stop)
            except BaseException as e:
                self.fault(name, f"thread died: {e!r}")  # first: logging itself may fail
                log.error("thread died", exc_info=True, extra={"part": name})
                return
            if not self.stop.is_set():
                self.fault(name, "thread returned before shutdown")

        thread = threading.Thread(target=run, name=f"deictic-{name}", daemon=True)
        self._threads.append(thread)
        thread.start()
        return thread

    def shutdown(self, timeout: float = 5.0) -> None:
        """Stop the supervised threads and wait for them."""
        self.stop.set()
        for t in self._threads:
            t.join(timeout)


def monitor(
    loop: asyncio.AbstractEventLoop,
    health: HealthMonitor,
    metrics: Metrics,
    files: VersionDir | None,
    interval_s: float = 1.0,
) -> Callable[[threading.Event], None]:
    """The monitor thread's body: event-loop lag and store-directory health."""

    def run(stop: threading.Event) -> None:
        while not stop.wait(interval_s):
            turned = threading.Event()
            t0 = time.perf_counter()
            loop.call_soon_threadsafe(turned.set)
            if not turned.wait(10 * STALL_S) and not stop.is_set():
                turned.wait(60.0)  # a stalled loop: wait it out to measure it
            lag = time.perf_counter() - t0
            metrics.loop_lag.set(lag)
            if lag > STALL_S:
                log.warning("event loop stalled", extra={"lag_ms": round(lag * 1000, 1)})
            if files is not None:
                try:
                    files.probe()
                except OSError as e:
                    health.fault("store", f"the store directory cannot be written: {e}")
                else:
                    health.clear("store")

    return run
