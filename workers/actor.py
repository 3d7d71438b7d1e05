"""The actor worker (Ape-X style): act epsilon-greedily, publish episodes, follow the learner.

An actor takes everything it needs from the learner: the task, its options and
curriculum stage, epsilon and gamma arrive on ``deictic/<run>/control``, and
versioned weights with the model's description on ``deictic/<run>/weights``
(also asked for with a query when the control message says a newer version
exists than the one the actor holds, e.g. after a restart). New weights are
swapped in between steps, never mid-step, so an episode never stalls on them.

Each finished episode is one ``transitions`` message with the worker id, a
per-process incarnation, a sequence number and each step's initial priority
|r + gamma max_a' Q(s', a') - Q(s, a)| computed here with the local weights.
Publishing is reliable with blocking congestion control, so a learner that
cannot keep up slows its actors down instead of losing their data.
"""

from __future__ import annotations

import csv
import os
import random
import re
import socket
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np
import torch
import zenoh
from numpy.typing import NDArray
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors

from shared import seeding
from shared.abstraction import HistoryTracker
from shared.episode import EpisodeSummary, PassiveObserver, Step, StopEpisode, run_episode
from shared.learning.device import resolve_device
from shared.learning.policy import OraclePolicy, QPolicy
from shared.learning.replay import Transitions
from shared.learning.spec import Evaluator, evaluator, trainable
from shared.tasks import Task, make_task
from workers.train import DemoAdder
from workers.transport import Keys, TransportConfig, open_session
from workers.wire import (
    ControlMeta,
    TransitionsMeta,
    WeightsMeta,
    WireError,
    decode_control,
    decode_weights,
    encode_transitions,
)


@dataclass(frozen=True)
class FollowConfig:
    """How a worker follows its learner: weight queries, credit and back-off."""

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


@dataclass(frozen=True)
class ActorConfig:
    """One actor worker process."""

    transport: TransportConfig
    """How to reach the learner (or the router in front of it)."""
    run: str = "default"
    """Run name: the ``<run>`` of the key expressions."""
    worker_id: str = field(default_factory=lambda: default_worker_id())
    """Names this worker's transitions key (unique per host and process by default)."""
    seed: int = 0
    """Seeds the task and exploration (worker i should get its own)."""
    device: str = "cpu"
    """'auto', 'cpu' or 'cuda'."""
    threads: int = 1
    """torch CPU threads."""
    max_episodes: int = 0
    """Stop after this many episodes (0: until the learner says stop)."""
    follow: FollowConfig = field(default_factory=FollowConfig)
    """Weight queries, flow-control credit and back-off without a learner."""
    parent_pid: int = 0
    """Exit once this process is no longer our parent (an embedded launcher); 0: never."""
    ledger: Path | None = None
    """Append one CSV row per published episode here (:data:`LEDGER_FIELDS`): what an
    audit counts against the learner's ``episodes.csv`` (benchmarks/soak.py)."""


UNACKED_MAX = 64
"""Published episodes kept for a resend until a learner acknowledges them (the flow
control window keeps far fewer in flight; this bounds memory should acks stop)."""
LEDGER_FIELDS = ("worker_id", "incarnation", "seq", "stage", "steps", "time")
"""Columns of a worker's ledger; ``time`` is the Unix time of the publish."""


def default_worker_id() -> str:
    """``<hostname>-<pid>``: unique across containers, where every pid may be 1."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"


@dataclass
class _Inbox:
    """What the Zenoh callbacks leave for the acting loop: the latest of each, raw."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    control: bytes | None = None
    weights: bytes | None = None
    malformed: int = 0
    arrived: threading.Event = field(default_factory=threading.Event)
    """Set by every callback: wakes an idle actor as soon as its learner speaks."""


class ModelCopy:
    """The actor's copy of the learner's model, rebuilt when the model spec changes."""

    def __init__(self, meta: WeightsMeta, blob: bytes, device: torch.device) -> None:
        self.version = meta.version
        self.stage = meta.stage
        self.spec = meta.model
        q = self.spec.build()
        q.load_state_dict(load_safetensors(blob), strict=True)
        self.model: Evaluator = evaluator(q).to(device).eval()
        self.device = device

    def load(self, meta: WeightsMeta, blob: bytes) -> None:
        """Swap in newer weights of the same model."""
        trainable(self.model).load_state_dict(load_safetensors(blob), strict=True)
        self.version = meta.version


class _Publisher(PassiveObserver):
    """Gathers an episode's steps with their initial priorities; follows the learner.

    A step's priority |r + gamma max_a' Q(s', a') - Q(s, a)| takes max Q(s') from the
    next step's selection, or from one more evaluation when the episode is cut at
    its step limit. Between steps the actor takes new control and weights; when the
    model itself changed (a new stage) the episode is void.
    """

    def __init__(self, actor: Actor, copy: ModelCopy, policy: QPolicy, gamma: float) -> None:
        self.actor, self.copy, self.model, self.gamma = actor, copy, policy, gamma
        self.steps: list[Step] = []
        self.priority: list[float] = []

    def _settle(self, q_next_max: float) -> None:
        last = self.steps[-1]
        q = last.decision.q
        assert q is not None
        self.priority.append(abs(last.result.reward + self.gamma * q_next_max - q))

    def step(self, step: Step) -> None:
        if self.steps:
            self._settle(float(step.decision.info["q_max"]))
        self.steps.append(step)
        if step.result.terminated:
            self._settle(0.0)
        elif step.done:
            q_next = self.model.q_values(step.result.observation, step.next_state)
            self._settle(float(q_next.max()))
        else:
            self.actor.poll()  # new weights are taken between steps
            if self.actor.model is not self.copy:
                raise StopEpisode  # the model changed (new stage): this episode is void


class Actor:
    """One worker: a Zenoh session, a task, a policy copy; :meth:`run` acts until told to stop."""

    def __init__(self, cfg: ActorConfig) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        self.rng = seeding.generator(cfg.seed, "explore")
        self.incarnation = random.SystemRandom().getrandbits(62)
        self.seq = 0
        self.episodes = 0
        self.weights_swaps = 0
        self._inbox = _Inbox()
        self.control: ControlMeta | None = None
        self.model: ModelCopy | None = None
        self.task: Task | None = None
        self._task_key: tuple[str, str] | None = None
        self._last_query = 0.0
        self._control_at = 0.0
        self._learner_id = ""
        self._base = 0
        self._unacked: dict[int, bytes] = {}
        """seq -> message of the published episodes no learner has acknowledged yet."""
        self._lost_sight = False
        """The learner's control went stale since we last published: resend on return."""
        self.resent = 0
        self.credit_timeouts = 0
        self.demos = 0
        """Oracle demonstrations played for a learner that asked (wire.DemoRequest)."""
        self._demos_played: set[tuple[str, int | None, int]] = set()
        """(learner id, stage, index) of the demonstrations played: each once per learner."""
        self._ledger_file = None if cfg.ledger is None else _open_ledger(cfg.ledger)
        self.session = open_session(cfg.transport)
        self._subs = [
            self.session.declare_subscriber(self.keys.control, self._on_control),
            self.session.declare_subscriber(self.keys.weights, self._on_weights),
        ]
        self.publisher = self.session.declare_publisher(
            self.keys.transitions(cfg.worker_id),
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )

    # Zenoh callbacks: keep the newest raw bytes, nothing more.
    def _on_control(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._inbox.lock:
            self._inbox.control = raw
        self._inbox.arrived.set()

    def _on_weights(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._inbox.lock:
            self._inbox.weights = raw
        self._inbox.arrived.set()

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._on_weights(reply.ok)

    def close(self) -> None:
        if self.task is not None:
            self.task.close()
            self.task = None
        if self._ledger_file is not None:
            self._ledger_file.close()
        self.session.close()

    def poll(self) -> None:
        """Take in the newest control and weights (called between steps)."""
        with self._inbox.lock:
            control, weights = self._inbox.control, self._inbox.weights
            self._inbox.control = self._inbox.weights = None
        if control is not None:
            try:
                self.control = decode_control(control)
                self._control_at = time.monotonic()
            except WireError:
                self._inbox.malformed += 1
        if weights is not None:
            try:
                meta, blob = decode_weights(weights)
            except WireError:
                self._inbox.malformed += 1
            else:
                try:
                    self._take_weights(meta, blob)
                except (SafetensorError, RuntimeError, ValueError, KeyError) as e:
                    # A blob that is no state dict of its model: drop it, like bad bytes,
                    # rather than crash-loop on the same newest weights.
                    self._inbox.malformed += 1
                    print(f"worker {self.cfg.worker_id}: bad weights dropped: {e}", file=sys.stderr)
        c = self.control
        stale = self.model is None or (c is not None and c.weights_version > self.model.version)
        now = time.monotonic()
        if c is not None and stale and now - self._last_query > self.cfg.follow.query_every_s:
            self._last_query = now
            self.session.get(self.keys.weights, self._on_reply, timeout=2.0)

    def _take_weights(self, meta: WeightsMeta, blob: bytes) -> None:
        p = self.model
        if p is not None and meta.version <= p.version and meta.stage == p.stage:
            return
        if p is None or not meta.model.same_as(p.spec):
            self.model = ModelCopy(meta, blob, self.device)
        else:
            p.load(meta, blob)
            p.stage = meta.stage
        self.weights_swaps += 1

    def _ready(self) -> bool:
        """Control and weights of the same stage are in hand, and the task matches them."""
        c, p = self.control, self.model
        if c is None or p is None or p.stage != c.stage:
            return False
        key = (c.task, repr(sorted(c.task_options.items())))
        if key != self._task_key:
            if self.task is not None:
                self.task.close()
            self.task = make_task(c.task, **c.task_options)
            self._task_key = key
            self.task.reset(seed=self.cfg.seed)
        return True

    def learner_alive(self) -> bool:
        """Control arrived within ``control_stale_s``: a learner is there to act for."""
        return (
            self.control is not None
            and time.monotonic() - self._control_at <= self.cfg.follow.control_stale_s
        )

    def heard(self) -> bool:
        """Someone (the learner) subscribes to our transitions, as far as Zenoh knows.

        False from the moment the router or the learner goes until its return, even
        when that is quicker than ``control_stale_s``: a publish then goes nowhere.
        """
        status: Any = self.publisher.matching_status  # a MatchingStatus (the stub says bool)
        return bool(status.matching)

    def orphaned(self) -> bool:
        """The launcher that started us (``parent_pid``) is gone."""
        return bool(self.cfg.parent_pid) and os.getppid() != self.cfg.parent_pid

    def run(self) -> int:
        """Act until the learner says stop (or ``max_episodes``); returns episodes published.

        Without a learner (none yet, or its control stopped) the actor does not act:
        acting into the void only burns a core. It waits on the next message with a
        back-off sleep (20 ms doubling to ``idle_max_s``), so it idles at near-zero CPU
        and resumes the moment control arrives again.
        """
        idle, waiting = 0.0, False
        while True:
            if self.orphaned():
                print(f"worker {self.cfg.worker_id}: parent gone, exiting", file=sys.stderr)
                return self.episodes
            self._inbox.arrived.clear()
            self.poll()
            if self.control is not None and self.control.stop:
                return self.episodes
            if not self.learner_alive() or not self._ready():
                self._lost_sight |= not self.learner_alive() or not self.heard()
                if not waiting and not self.learner_alive():
                    print(f"worker {self.cfg.worker_id}: waiting for the learner", file=sys.stderr)
                    waiting = True
                idle = min(max(2 * idle, 0.02), self.cfg.follow.idle_max_s)
                self._inbox.arrived.wait(idle)
                continue
            if waiting:
                print(f"worker {self.cfg.worker_id}: learner found, acting", file=sys.stderr)
            idle, waiting = 0.0, False
            self._follow(self.control)
            due = self._demo_due()
            if due is not None:
                self.play_demo(*due)
                continue
            self.run_episode()
            if self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes:
                return self.episodes

    def run_episode(self) -> None:
        """One epsilon-greedy episode, published as one message."""
        c, copy, task = self.control, self.model, self.task
        assert c is not None and copy is not None and task is not None
        eps, stage = c.epsilon, c.stage
        if c.greedy_every > 0 and self.episodes % c.greedy_every == c.greedy_every - 1:
            eps = 0.0  # an episode the curriculum watches
        policy = QPolicy(copy.model, copy.device, eps, self.rng, always_q=True)
        episode = _Publisher(self, copy, policy, c.gamma)
        tracker = HistoryTracker(copy.spec.k, task.crop_size)
        start = seeding.episode_seed(self.cfg.seed, "train", self.episodes)
        summary = run_episode(task, policy, tracker, (episode,), seed=start)
        if summary.stopped:
            return
        q_max = np.asarray([s.decision.info["q_max"] for s in episode.steps])
        if self._publish(episode.steps, summary, stage, copy.version, eps, episode.priority, q_max):
            self.episodes += 1

    def _demo_due(self) -> tuple[int, int] | None:
        """(index, reset seed) of the next demonstration the learner asks of us, if any."""
        c = self.control
        r = None if c is None else c.demos
        if c is None or r is None or r.worker_id != self.cfg.worker_id or r.stage != c.stage:
            return None
        for i in r.indices:
            if i < len(r.seeds) and (c.learner_id, r.stage, i) not in self._demos_played:
                return i, r.seeds[i]
        return None

    def play_demo(self, index: int, seed: int) -> None:
        """Play demonstration ``index`` with the task's oracle on the current lattice and
        publish it like an episode (acknowledged, resent), marked as a demonstration."""
        c, copy, task = self.control, self.model, self.task
        assert c is not None and copy is not None and task is not None
        self._demos_played.add((c.learner_id, c.stage, index))
        adder = DemoAdder()
        policy = OraclePolicy(task, copy.spec.lattice)
        tracker = HistoryTracker(copy.spec.k, task.crop_size)
        summary = run_episode(task, policy, tracker, (adder,), seed=seed)
        if summary.stopped or not adder.steps:
            return
        n = len(adder.steps)
        ones, zeros = np.ones(n, np.float32), np.zeros(n, np.float32)
        if self._publish(adder.steps, summary, c.stage, copy.version, 0.0, ones, zeros, index):
            self.demos += 1

    def _publish(
        self,
        steps: list[Step],
        summary: EpisodeSummary,
        stage: int | None,
        version: int,
        eps: float,
        priority: Sequence[float] | NDArray[np.float32],
        q_max: NDArray[np.float32],
        demo: int = -1,
    ) -> bool:
        """Send one episode once there is credit, keep it for a resend, log it; False
        when the run ended while it waited for a learner (it is not sent)."""
        if not self._await_credit():
            return False
        meta = TransitionsMeta(
            worker_id=self.cfg.worker_id,
            incarnation=self.incarnation,
            seq=self.seq,
            stage=stage,
            weights_version=version,
            epsilon=eps,
            episode_return=summary.reward,
            success=summary.success,
            steps=summary.steps,
            demo=demo,
        )
        transitions = Transitions.of_steps(steps)
        raw = encode_transitions(meta, transitions, np.asarray(priority), q_max)
        self.publisher.put(raw)
        self._unacked[self.seq] = raw
        while len(self._unacked) > UNACKED_MAX:
            del self._unacked[next(iter(self._unacked))]
        if self._ledger_file is not None:
            row = (self.cfg.worker_id, self.incarnation, self.seq, stage, summary.steps)
            csv.writer(self._ledger_file).writerow((*row, time.time()))
            self._ledger_file.flush()
        self.seq += 1
        return True

    def _await_credit(self) -> bool:
        """Hold the next episode while ``window`` are in flight beyond the learner's ack.

        Zenoh's blocking congestion control alone pushes back only once socket
        and queue buffers (megabytes) are full, by which time the queued
        episodes are stale; this keeps the pipe a few episodes deep. With no
        learner in sight (it or the router restarts: no control, or no subscriber
        to our key) the episode is held, not published into the void, and goes
        out once one is back, after the unacknowledged ones (:meth:`_follow`). False: the run
        ended meanwhile (stop, or our launcher is gone), so it is not published.
        """
        t0, idle = time.monotonic(), 0.0
        while True:
            c, now = self.control, time.monotonic()
            if (c is not None and c.stop) or self.orphaned():
                return False
            gone = c is None or now - self._control_at > self.cfg.follow.control_stale_s
            if gone or not self.heard():
                idle = min(max(2 * idle, 0.02), self.cfg.follow.idle_max_s)
                self._inbox.arrived.clear()
                self.poll()
                self._inbox.arrived.wait(idle)
                self._lost_sight = True
                t0 = time.monotonic()  # the credit timeout counts from the learner's return
                continue
            assert c is not None
            idle = 0.0
            self._follow(c)
            acked = max(self._acked(c), self._base - 1)
            if self.seq - acked <= self.cfg.follow.window:
                return True
            if now - t0 > self.cfg.follow.credit_timeout_s:
                self.credit_timeouts += 1
                return True
            self._inbox.arrived.clear()
            self.poll()
            self._inbox.arrived.wait(0.05)  # credit comes with the next control message

    def _acked(self, c: ControlMeta) -> int:
        """The last seq of this incarnation that ``c``'s learner acknowledged (-1: none)."""
        ack = c.acks.get(self.cfg.worker_id)
        return ack[1] if ack is not None and ack[0] == self.incarnation else -1

    def _follow(self, c: ControlMeta | None) -> None:
        """Keep the unacknowledged episodes in step with the learner we hear.

        Drops what it acknowledged. A new learner (restarted from its checkpoint)
        never had them, and one we lost sight of (a router restart) may have
        missed them: both get them again. The learner drops what it has already
        seen (same worker, incarnation and seq), so a resend never counts twice.
        """
        if c is None:
            return
        if not self.heard():
            self._lost_sight = True  # nobody would get a resend now: later
            return
        acked = self._acked(c)
        for seq in [s for s in self._unacked if s <= acked]:
            del self._unacked[seq]
        new = c.learner_id != self._learner_id
        if new:
            self._learner_id = c.learner_id
            self._base = min(self._unacked, default=self.seq)
        if (new or self._lost_sight) and self._unacked:
            for raw in self._unacked.values():
                self.publisher.put(raw)
            self.resent += len(self._unacked)
        self._lost_sight = False


def _open_ledger(path: Path) -> TextIO:
    """The ledger, opened for appending (header first when it is new)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    new = not path.is_file() or path.stat().st_size == 0
    f = path.open("a", newline="")
    if new:
        csv.writer(f).writerow(LEDGER_FIELDS)
        f.flush()
    return f


def run_actor(cfg: ActorConfig) -> int:
    """Run one worker until its learner stops; returns the episodes it published."""
    actor = Actor(cfg)
    try:
        return actor.run()
    finally:
        actor.close()
