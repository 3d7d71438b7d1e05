"""A publisher's link to its learner's control: who is there, what it acknowledged.

The learner broadcasts control (task, options, stage, epsilon, acks, stop) on
``deictic/<run>/control`` a few times a second. Whoever publishes episodes to it
(a sim worker, a robot cell) follows that stream to know whether a learner is in
sight and how far it acknowledged; the episode writer (``shared.episode_writer``)
gives credit and resends from it. The Zenoh callback only keeps the newest raw
bytes; :meth:`ControlLink.update` decodes them, between steps. The workers'
``LearnerLink`` adds the weights on top (torch); this part is torch-free, so the
robot client links to a learner the same way.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING

from shared.transport import Keys
from shared.wire import ControlMeta, WireError, decode_control

if TYPE_CHECKING:
    import zenoh


@dataclass(frozen=True)
class FollowConfig:
    """How a publisher follows its learner: weight queries, credit and back-off."""

    query_every_s: float = 1.0
    """How often to ask for weights while the control message says ours are stale."""
    window: int = 4
    """Flow control: episodes in flight beyond the learner's last acknowledgement."""
    credit_timeout_s: float = 5.0
    """Publish anyway after waiting this long for credit from a learner we still hear."""
    control_stale_s: float = 2.0
    """Without control for this long the learner counts as gone: wait for it, idle."""
    idle_max_s: float = 1.0
    """Longest back-off sleep while waiting for a learner (a message wakes it at once)."""


class ControlLink:
    """The newest control message of the learner, taken in by :meth:`update`."""

    def __init__(self, session: zenoh.Session, keys: Keys, follow: FollowConfig) -> None:
        self.session, self.keys, self.follow = session, keys, follow
        self.control: ControlMeta | None = None
        self.malformed = 0
        """Messages from the learner that did not decode or load (dropped)."""
        self._lock = threading.Lock()
        self._control_raw: bytes | None = None
        self.arrived = threading.Event()
        """Set by every callback: wakes an idle publisher as soon as its learner speaks."""
        self._control_at = 0.0
        self._subs = [session.declare_subscriber(keys.control, self._on_control)]

    def _on_control(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._lock:
            self._control_raw = raw
        self.arrived.set()

    def update(self) -> None:
        """Take in the newest control message (between steps)."""
        with self._lock:
            raw, self._control_raw = self._control_raw, None
        if raw is not None:
            try:
                self.control = decode_control(raw)
                self._control_at = time.monotonic()
            except WireError:
                self.malformed += 1

    def learner_alive(self) -> bool:
        """Control arrived within ``control_stale_s``: a learner is there to act for."""
        return (
            self.control is not None
            and time.monotonic() - self._control_at <= self.follow.control_stale_s
        )

    def wait(self, timeout: float) -> None:
        """Sleep until the learner next speaks, or ``timeout`` seconds, then take it in."""
        self.arrived.clear()
        self.update()
        self.arrived.wait(timeout)

    def close(self) -> None:
        """Undeclare the subscriber while the interpreter is whole: its callback is a
        Python object that zenoh's own threads would otherwise drop at exit."""
        for sub in self._subs:
            sub.undeclare()
        self._subs = []

    def stopped(self) -> bool:
        """The learner said stop."""
        return self.control is not None and self.control.stop
