"""The cell as an actor: every executed episode published to the learner over Zenoh.

``deictic robot ... --publish ENDPOINT`` adds a :class:`CellPublisher` to the
run. Each finished episode becomes one transitions message (the stitched
heightmap each step acted on, the executed lattice action, the reward, the next
heightmap, the gripper state and, for k = 2, the held patch), in the wire format
and through the episode writer the sim workers use (``shared.episode_writer``:
credit, resends, the ledger; the learner drops duplicates), with two additions
a cell needs:

- **A spool** (``shared.spool``). An episode is on disk before the next one
  starts and leaves it only once a learner acknowledged it. A learner that is
  down, a router that restarts, a client that is killed: what is not
  acknowledged is sent again, by this run's drain thread or the next run's.
- **Its own role.** It opens its session with its own user (a cell of the
  router's access control, ``shared.transport.access_control``), which may
  publish on ``deictic/<run>/cell/<cell-id>`` and read control, nothing else.

The reward's source is recorded with every episode (``label``): the twin's
simulator ('sim'), or an operator's keypress ('operator', ``--label ask``).
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from shared.abstraction import HistoryTracker
from shared.control_link import ControlLink, FollowConfig
from shared.episode import EpisodeSummary, Observation, PassiveObserver, Step
from shared.episode_writer import EpisodeWriter, PlayedEpisode, episode_message
from shared.learning.replay import Transitions
from shared.spool import Spool
from shared.transport import Keys, Security, TransportConfig, open_session
from shared.wire import Label

if TYPE_CHECKING:
    import zenoh

LEDGER = "ledger.csv"
"""The cell's ledger in its spool directory: one row per published episode."""


DRAIN_JOIN_S = 30.0
"""Seconds :meth:`CellPublisher.close` waits for the drain thread to stop."""


@dataclass(frozen=True)
class PublishConfig:
    """Where and as whom a cell publishes its episodes."""

    connect: tuple[str, ...]
    """Zenoh endpoints of the router (or learner), e.g. tcp/host:7447."""
    spool: Path
    """The cell's spool directory (kept across runs: it is the cell's identity)."""
    run: str = "default"
    """The <run> of deictic/<run>/cell/<cell-id>: the learner's run."""
    cell_id: str = "cell"
    """Names this cell's key and its stream at the learner."""
    label: Label = "sim"
    """Where the rewards come from: 'sim' (the twin's own check) or 'operator'."""
    security: Security = field(default_factory=Security)
    """The cell's own credentials (user and password file, TLS)."""
    drain_timeout_s: float = 30.0
    """At the end of a run, wait this long for the learner to acknowledge what is left
    (the rest stays spooled for the next run)."""
    follow: FollowConfig = field(default_factory=FollowConfig)


def _best_q(step: Step) -> float:
    """The server's max Q at a step's selection (its best answer's), 0 where unknown."""
    answer = step.decision.info.get("answer")
    return 0.0 if answer is None else float(answer.q)


class CellPublisher(PassiveObserver):
    """An episode observer that spools each finished episode and publishes it."""

    def __init__(self, cfg: PublishConfig, k: int, crop_size: int) -> None:
        self.cfg = cfg
        self.k, self.crop_size = k, crop_size
        self.keys = Keys(cfg.run)
        self.key = self.keys.cell(cfg.cell_id)
        self.spool = Spool(cfg.spool, cfg.cell_id)
        self.writer: EpisodeWriter | None = None
        """Made by the drain thread once the session is open (a learner's router may be
        down for as long as it likes: episodes wait in the spool)."""
        self.session: zenoh.Session | None = None
        self.link: ControlLink | None = None
        self.submitted = 0
        self.published = 0
        self._steps: list[Step] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._drain = threading.Thread(target=self._drain_loop, name="cell-drain", daemon=True)
        self._drain.start()

    def tracker(self) -> HistoryTracker:
        """The abstract state the published transitions carry (the served model's k)."""
        return HistoryTracker(self.k, self.crop_size)

    # ----- the observer -----
    def first(self, observation: Observation) -> None:
        self._steps = []

    def step(self, step: Step) -> None:
        self._steps.append(step)
        if step.done:
            self._submit(self._steps)
            self._steps = []

    def _submit(self, steps: list[Step]) -> None:
        answer = steps[-1].decision.info.get("answer")
        served = "" if answer is None else str(answer.policy_version)
        summary = EpisodeSummary(
            steps=len(steps),
            reward=float(sum(s.result.reward for s in steps)),
            success=any(bool(s.result.info.get("success")) for s in steps),
        )
        played = PlayedEpisode(
            summary=summary,
            stage=None,
            weights_version=-1,
            epsilon=0.0,
            source="cell",
            label=self.cfg.label,
            served_version=served,
        )
        t = Transitions.of_steps(steps)
        priority = np.ones(len(t), np.float32)
        q_max = np.asarray([_best_q(s) for s in steps], np.float32)
        cell, inc = self.cfg.cell_id, self.spool.incarnation
        with self._lock:
            seq = self.spool.append(
                lambda s: episode_message((cell, inc, s), played, t, priority, q_max)
            )
            if self.writer is not None:  # else it reads the spool when it starts
                self.writer.enqueue(seq)
            self.submitted += 1

    # ----- the drain -----
    def _connect(self) -> None:
        """Open the session (it waits for the router, for ever) and the writer on it."""
        transport = TransportConfig(
            mode="client", connect=self.cfg.connect, security=self.cfg.security
        )
        session = open_session(transport)
        link = ControlLink(session, self.keys, self.cfg.follow)
        with self._lock:
            self.session, self.link = session, link
            self.writer = EpisodeWriter(
                session,
                self.key,
                self.cfg.cell_id,
                link,
                orphaned=self._stop.is_set,
                ledger=self.cfg.spool / LEDGER,
                spool=self.spool,
            )

    def _drain_loop(self) -> None:
        try:
            self._connect()
        except Exception as e:  # a bad config: say so; the episodes stay spooled
            print(f"cell publisher: cannot open the session: {e}", file=sys.stderr)
            return
        assert self.link is not None and self.writer is not None
        while not self._stop.is_set():
            try:
                with self._lock:
                    self.published += self.writer.pump()
                    busy = bool(self.writer.pending())
            except Exception as e:  # a glitch must not end the drain: the spool keeps all
                print(f"cell publisher: {type(e).__name__}: {e} (retrying)", file=sys.stderr)
                busy = True
            self.link.wait(0.05 if busy else 0.5)

    def pending(self) -> int:
        """Episodes not yet acknowledged by a learner."""
        with self._lock:
            return len(self.spool) if self.writer is None else self.writer.pending()

    def close(self) -> dict[str, Any]:
        """Drain for up to ``drain_timeout_s``, stop; what was published and what is left."""
        deadline = time.monotonic() + self.cfg.drain_timeout_s
        while self.pending() and time.monotonic() < deadline:
            time.sleep(0.1)
        self._stop.set()
        self._drain.join(timeout=DRAIN_JOIN_S)
        if self._drain.is_alive():
            print(f"cell publisher: the drain thread did not stop in {DRAIN_JOIN_S} s",
                  file=sys.stderr)  # fmt: skip
        left = self.pending()
        if self.writer is not None:
            self.writer.close()
        # Every zenoh object goes before the interpreter does: a callback that zenoh's
        # threads release during finalisation aborts the process (rc -6 after a run
        # whose episodes had all been played and published).
        if self.link is not None:
            self.link.close()
        if self.session is not None:
            self.session.close()
        if left:
            print(
                f"cell publisher: {left} episodes not acknowledged yet; they stay in "
                f"{self.cfg.spool} and go out with the next run",
                file=sys.stderr,
            )
        return {"submitted": self.submitted, "unacknowledged": left}
