"""The episode writer (Reverb's writer): credit, resends, the ledger, and a spool.

An actor (a sim worker, or a robot cell) hands it each finished episode; the
writer publishes it as one
``transitions`` message (worker id, a per-process incarnation, a sequence
number), reliably and with blocking congestion control, once the learner has
given credit for it, and keeps it until the learner acknowledges it:

- **Credit.** Zenoh's blocking congestion control alone pushes back only once
  socket and queue buffers (megabytes) are full, by which time the queued
  episodes are stale; the writer keeps the pipe ``window`` episodes deep.
- **Resends.** A new learner (restarted from its checkpoint) never had the
  unacknowledged episodes, and one the actor lost sight of (a router restart)
  may have missed them: both get them again. The learner drops what it has
  seen (same worker, incarnation and seq), so a resend never counts twice.
- **No learner, no publish.** With no learner in sight (no control, or no
  subscriber to our key) an episode is held, not published into the void.
- **The ledger.** One CSV row per published episode (:data:`LEDGER_FIELDS`): what
  an audit counts against the learner's ``episodes.csv`` (benchmarks/soak.py).
- **The spool** (a robot cell's, ``shared.spool``). With one, an episode goes to
  disk first (the actor's, ``Spool.append``, which never waits), is published by
  :meth:`EpisodeWriter.pump` as credit allows, and leaves the disk only once a
  learner acknowledged it; a restarted writer on the same spool resends what is
  left under the same identity. The sim workers' episodes are cheap and live in
  memory only (:meth:`EpisodeWriter.write`).
"""

from __future__ import annotations

import random
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from numpy.typing import NDArray

from shared.control_link import ControlLink
from shared.episode import EpisodeSummary
from shared.learning.replay import Transitions
from shared.spool import Spool
from shared.tables import CsvLog
from shared.wire import (
    ControlMeta,
    Label,
    Source,
    TransitionsMeta,
    decode_transitions,
    encode_transitions,
)

UNACKED_MAX = 64
"""Published episodes kept for a resend until a learner acknowledges them (the flow
control window keeps far fewer in flight; this bounds memory should acks stop)."""
LEDGER_FIELDS = ("worker_id", "incarnation", "seq", "stage", "steps", "time")
"""Columns of a worker's ledger; ``time`` is the Unix time of the publish."""


@dataclass(frozen=True)
class PlayedEpisode:
    """What an actor says of an episode it played."""

    summary: EpisodeSummary
    stage: int | None
    weights_version: int
    """The version of the weights that acted."""
    epsilon: float
    demo: int = -1
    """The index of the demonstration it is (-1: a training episode)."""
    source: Source = "sim"
    label: Label | None = None
    """Where a cell episode's reward came from (``TransitionsMeta.label``)."""
    served_version: str = ""
    """The policy server's version that acted (a cell episode)."""


def episode_message(
    ids: tuple[str, int, int],
    played: PlayedEpisode,
    transitions: Transitions,
    priority: NDArray[np.float32],
    q_max: NDArray[np.float32] | None = None,
) -> bytes:
    """The transitions message of one episode; ``ids``: (worker id, incarnation, seq)."""
    worker_id, incarnation, seq = ids
    meta = TransitionsMeta(
        worker_id=worker_id,
        incarnation=incarnation,
        seq=seq,
        stage=played.stage,
        weights_version=played.weights_version,
        epsilon=played.epsilon,
        episode_return=played.summary.reward,
        success=played.summary.success,
        score=played.summary.score if played.summary.per_attempt else None,
        steps=played.summary.steps,
        demo=played.demo,
        source=played.source,
        label=played.label,
        served_version=played.served_version,
    )
    return encode_transitions(meta, transitions, priority, q_max)


class EpisodeWriter:
    """Publishes an actor's episodes to the learner its link follows."""

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        worker_id: str,
        link: ControlLink,
        orphaned: Callable[[], bool],
        ledger: Path | None = None,
        spool: Spool | None = None,
    ) -> None:
        """``orphaned``: whether the actor's launcher is gone (stop waiting for credit);
        ``spool``: keep every episode on disk until acknowledged (its identity is ours)."""
        self.worker_id = worker_id
        self.link = link
        self.orphaned = orphaned
        self.spool = spool
        fresh = random.SystemRandom().getrandbits(62)
        self.incarnation = fresh if spool is None else spool.incarnation
        self.seq = 0 if spool is None else spool.next_seq
        self.resent = 0
        self.credit_timeouts = 0
        self._unacked: dict[int, bytes] = {}
        """seq -> message of the published episodes no learner has acknowledged yet."""
        self._queued: list[int] = [] if spool is None else spool.seqs()
        """Spooled episodes not published by this writer yet (a restart's leftovers first)."""
        self._learner_id = ""
        self._base = 0
        self._lost_sight = False
        """The learner's control went stale since we last published: resend on return."""
        self._ledger = None if ledger is None else CsvLog(ledger, LEDGER_FIELDS, append=True)
        self.publisher = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )

    def heard(self) -> bool:
        """Someone (the learner) subscribes to our transitions, as far as Zenoh knows.

        False from the moment the router or the learner goes until its return, even
        when that is quicker than ``control_stale_s``: a publish then goes nowhere.
        """
        status: Any = self.publisher.matching_status  # a MatchingStatus (the stub says bool)
        return bool(status.matching)

    def lost_sight(self) -> None:
        """The actor saw no learner for a while: resend once one is back."""
        self._lost_sight = True

    def write(
        self,
        played: PlayedEpisode,
        transitions: Transitions,
        priority: NDArray[np.float32],
        q_max: NDArray[np.float32],
    ) -> bool:
        """Publish one episode once there is credit, keep it for a resend, log it; False
        when the run ended while it waited for a learner (it is not sent)."""
        if self.spool is not None:
            raise RuntimeError("a spooled writer takes spooled episodes with enqueue()")
        if not self._await_credit():
            return False
        ids = (self.worker_id, self.incarnation, self.seq)
        raw = episode_message(ids, played, transitions, priority, q_max)
        self._publish(self.seq, raw, played.stage, played.summary.steps)
        self.seq += 1
        return True

    def enqueue(self, seq: int) -> None:
        """Episode ``seq``, spooled since this writer started, for :meth:`pump` to publish."""
        if self.spool is None:
            raise RuntimeError("enqueue() is for a spooled writer; without one, write()")
        self._queued.append(seq)
        self.seq = seq + 1

    def pending(self) -> int:
        """Episodes not yet acknowledged by a learner (spooled or in flight)."""
        return len(self._queued) + len(self._unacked)

    def pump(self) -> int:
        """Publish spooled episodes as far as credit goes, without waiting; how many.

        Keeps the in-flight ones in step with the learner first (acks drop them from
        the spool; a new learner, or one back in sight, gets them again)."""
        link = self.link
        link.update()
        c = link.control
        if c is None or not link.learner_alive() or not self.heard():
            self._lost_sight = self._lost_sight or bool(self._unacked)
            return 0
        self.follow(c)
        sent = 0
        while self._queued and self.spool is not None:
            acked = max(self._acked(c), self._base - 1)
            seq = self._queued[0]
            if seq - acked > link.follow.window:
                break
            self._queued.pop(0)
            raw = self.spool.read(seq)
            meta = decode_transitions(raw).meta  # the ledger's stage and steps
            self._publish(seq, raw, meta.stage, meta.steps)
            sent += 1
        return sent

    def _publish(self, seq: int, raw: bytes, stage: int | None, steps: int) -> None:
        self.publisher.put(raw)
        self._unacked[seq] = raw
        while len(self._unacked) > UNACKED_MAX and self.spool is None:
            del self._unacked[next(iter(self._unacked))]
        if self._ledger is not None:
            row = (self.worker_id, self.incarnation, seq, stage, steps, time.time())
            self._ledger.write(dict(zip(LEDGER_FIELDS, row, strict=True)))

    def _await_credit(self) -> bool:
        """Hold the next episode while ``window`` are in flight beyond the learner's ack,
        or while no learner is in sight (it goes out once one is back, after the
        unacknowledged ones). False: the run ended meanwhile (stop, or our launcher
        is gone), so it is not published."""
        follow = self.link.follow
        t0, idle = time.monotonic(), 0.0
        while True:
            c, now = self.link.control, time.monotonic()
            if self.link.stopped() or self.orphaned():
                return False
            if not self.link.learner_alive() or not self.heard():
                idle = min(max(2 * idle, 0.02), follow.idle_max_s)
                self.link.wait(idle)
                self._lost_sight = True
                t0 = time.monotonic()  # the credit timeout counts from the learner's return
                continue
            assert c is not None
            idle = 0.0
            self.follow(c)
            acked = max(self._acked(c), self._base - 1)
            if self.seq - acked <= follow.window:
                return True
            if now - t0 > follow.credit_timeout_s:
                self.credit_timeouts += 1
                return True
            self.link.wait(0.05)  # credit comes with the next control message

    def _acked(self, c: ControlMeta) -> int:
        """The last seq of this incarnation that ``c``'s learner acknowledged (-1: none)."""
        ack = c.acks.get(self.worker_id)
        return ack[1] if ack is not None and ack[0] == self.incarnation else -1

    def follow(self, c: ControlMeta | None) -> None:
        """Keep the unacknowledged episodes in step with the learner we hear: drop what
        it acknowledged, and send the rest again to a new learner or after a loss of
        sight."""
        if c is None:
            return
        if not self.heard():
            self._lost_sight = True  # nobody would get a resend now: later
            return
        acked = self._acked(c)
        for seq in [s for s in self._unacked if s <= acked]:
            del self._unacked[seq]
            if self.spool is not None:
                self.spool.drop(seq)
        new = c.learner_id != self._learner_id
        if new:
            self._learner_id = c.learner_id
            self._base = min([*self._unacked, *self._queued], default=self.seq)
        if (new or self._lost_sight) and self._unacked:
            for raw in self._unacked.values():
                self.publisher.put(raw)
            self.resent += len(self._unacked)
        self._lost_sight = False

    def close(self) -> None:
        if self._ledger is not None:
            self._ledger.close()
