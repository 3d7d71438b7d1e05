"""The central learner: receive episodes over Zenoh, train deictic DQN, publish weights.

Threads and their jobs:

- Zenoh's receive thread runs :meth:`Learner._on_sample`, which only puts the
  raw bytes into a bounded queue. When the queue is full it *blocks* (back-
  pressure, not drop): Zenoh stops reading that link, TCP fills, and the
  actors' reliable, blocking-congestion publishers wait. Nothing is lost.
- The ingest thread decodes (malformed, unknown-version, duplicate and
  stale-stage messages are dropped and counted), waits on the samples-per-
  insert rate limiter, and inserts into (prioritized) replay with the actors'
  initial priorities. Each accepted episode is a training episode: it is
  logged and fed to the curriculum.
- The main thread samples and updates (``workers.train``'s ``Trainer`` holds
  the model, replay, evaluation and curriculum), publishes weights every K
  updates, broadcasts control (task, stage, epsilon) a few times a second,
  writes atomic checkpoints every M updates (policy, resumable state and
  replay), and logs metrics (CSV, TensorBoard, progress bar).

No thread dies silently. An exception while handling one message is logged
with its traceback and counted (``ingest_errors``), and the ingest loop goes on
with the next; should the ingest thread end anyway, the main loop raises, so
the process exits non-zero and its supervisor restarts it. :meth:`Learner.interrupt`
(SIGTERM, Ctrl-C) ends the run as reaching the last episode does: final
evaluation, checkpoint, stop broadcast.
"""

from __future__ import annotations

import csv
import logging
import os
import queue
import random
import signal
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field, replace
from pathlib import Path
from types import FrameType
from typing import Any

import numpy as np
import torch
import zenoh
from safetensors.torch import save as save_safetensors
from tqdm import tqdm

from shared.learning.checkpoint import save_checkpoint
from shared.learning.dqn import linear_epsilon
from workers.evaluate import EvalResult
from workers.learner_state import (
    Counters,
    LearnerStateError,
    load_replay,
    load_state,
    save_replay,
    save_state,
)
from workers.rate_limit import RateLimitConfig, RateLimiter
from workers.train import TrainConfig, Trainer, TrainResult
from workers.transport import Keys, TransportConfig, open_session
from workers.wire import (
    MAX_DEMOS,
    ControlMeta,
    DemoRequest,
    TransitionsMsg,
    UnknownVersion,
    WeightsMeta,
    WireError,
    decode_transitions,
    encode_control,
    encode_weights,
)

STATE_FILE = "learner_state.safetensors"
POLICY_FILE = "checkpoint.safetensors"
REPLAY_FILE = "replay.safetensors"
STREAM_SEP = "|"
"""Between worker id and incarnation in the saved dedup state (ids are key-safe)."""
EPISODES_FILE = "episodes.csv"
"""One row per decoded transitions message and what became of it (appended across
restarts): the learner's side of an episode audit (benchmarks/soak.py)."""
EPISODE_FIELDS = (
    "time",
    "worker_id",
    "incarnation",
    "seq",
    "stage",
    "steps",
    "outcome",
    "episode",
    "learner_id",
)
"""``episode``: the learner's episode count after the message (accepted ones count)."""
LEARNER_FIELDS = (
    "wall_s",
    "updates",
    "episodes",
    "env_steps",
    "updates_per_s",
    "env_steps_per_s",
    "stage",
    "epsilon",
    "success",
    "greedy",
    "loss",
    "weights_version",
    "received",
    "accepted",
    "malformed",
    "unknown_version",
    "duplicates",
    "stale",
    "late",
    "demos",
    "queue_depth",
    "replay",
    "ingest_errors",
    "workers_alive",
    "worker_restarts",
    "rss_mb",
    "replay_mb",
)
"""``rss_mb``: the learner's resident memory; ``replay_mb``: what the replay's rows take of
it (growth beyond it is a leak, benchmarks/soak.py)."""
ACK_EVERY_S = 0.02
"""Shortest interval between control messages sent to return credit after an insert."""
DEMO_WORKER_QUIET_S = 30.0
"""A worker asked for demonstrations that sends nothing for this long is replaced."""
PublishFn = Callable[[str, Path, str], Any]
StatusFn = Callable[[], Mapping[str, int]]
"""Extra counters for the status row and bar (the embedded launcher's worker restarts)."""
log = logging.getLogger(__name__)


@dataclass(frozen=True)
class LearnerConfig:
    """The distributed learner."""

    train: TrainConfig
    """Task, algorithm, episodes, epsilon schedule, DQN and curriculum, as for one process."""
    transport: TransportConfig
    """The learner's Zenoh session (a router that listens, or a client of a router)."""
    run: str = "default"
    """Run name: the ``<run>`` of the key expressions."""
    publish_every: int = 20
    """K: updates between weight publications."""
    checkpoint_every: int = 500
    """M: updates between atomic checkpoints (policy, resumable state, replay)."""
    replay_checkpoint_mb: float = 512.0
    """Most megabytes of replay each checkpoint writes (its newest rows); 0: none."""
    rate: RateLimitConfig | None = None
    """Samples-per-insert limiter; None: one update per transition, like one process."""
    queue_size: int = 64
    """Messages the receive queue holds before Zenoh's callback blocks."""
    control_every_s: float = 0.5
    """Seconds between control broadcasts."""
    status_every_s: float = 1.0
    """Seconds between metric rows and status updates."""
    resume: bool = True
    """Resume from ``out/learner_state.safetensors`` when it exists."""
    tensorboard: bool = True
    """Also write TensorBoard scalars under ``out/tb``."""
    publish: tuple[str, PublishFn, str] | None = None
    """(url, publish_checkpoint function, token): push each checkpoint to a policy server."""


STATS = {
    "received": "messages taken off the receive queue",
    "accepted": "episodes inserted into replay",
    "malformed": "messages that did not decode, or whose arrays do not fit the model",
    "unknown_version": "messages of another wire version",
    "duplicates": "episodes seen before (same worker, incarnation and seq)",
    "stale": "episodes of another curriculum stage than the current one",
    "late": "episodes that arrived after the run had all it needed",
    "demos": "oracle demonstrations taken into the demonstrations' replay",
    "backpressure_waits": "times the Zenoh callback waited for room in the queue",
    "ingest_errors": "unexpected exceptions while handling a message (logged; dropped)",
}
"""What the receive path counts, by name (also the learner.csv columns)."""


def new_stats() -> Counter[str]:
    """Every counter of :data:`STATS` at zero."""
    return Counter(dict.fromkeys(STATS, 0))


@dataclass
class _Seen:
    """Sequence numbers seen from one (worker, incarnation) stream."""

    top: int = -1
    recent: set[int] = field(default_factory=set)

    WINDOW = 4096

    def to_json(self) -> list[Any]:
        return [self.top, sorted(self.recent)]

    @classmethod
    def from_json(cls, d: list[Any]) -> _Seen:
        return cls(int(d[0]), {int(x) for x in d[1]})

    def copy(self) -> _Seen:
        return _Seen(self.top, set(self.recent))

    def add(self, seq: int) -> bool:
        """True when ``seq`` is new."""
        if seq in self.recent or seq <= self.top - self.WINDOW:
            return False
        self.recent.add(seq)
        if seq > self.top:
            self.top = seq
            floor = seq - self.WINDOW
            if len(self.recent) > 2 * self.WINDOW:
                self.recent = {s for s in self.recent if s > floor}
        return True


class Learner:
    """One learner process's state; :meth:`run` trains until ``train.episodes`` arrived."""

    def __init__(self, cfg: LearnerConfig) -> None:
        tcfg = cfg.train
        self.cfg = cfg
        self.out = Path(tcfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        state = None
        if cfg.resume and (self.out / STATE_FILE).is_file():
            state = load_state(self.out / STATE_FILE)
            if state.counters.stage is not None:
                tcfg = replace(
                    tcfg, task_options={**tcfg.task_options, "stage": state.counters.stage}
                )
            _keep_old_logs(self.out, state.counters.updates)
        if tcfg.demos > MAX_DEMOS:
            raise ValueError(f"at most {MAX_DEMOS} demonstrations per stage, got {tcfg.demos}")
        self.trainer = Trainer(tcfg, act=False)
        self.lock = threading.RLock()
        self.episodes = 0
        self.weights_version = -1
        if state is not None:
            c = state.counters
            state.restore(self._modules(), self._optimizers())
            self.trainer.restore_counters(c.updates, c.env_steps)
            self.episodes = c.episodes
            self.weights_version = c.weights_version
        self.resumed = state is not None
        self.replay_restored = 0
        """Transitions read back from ``replay.safetensors`` on resume."""
        if state is not None and (self.out / REPLAY_FILE).is_file():
            self.replay_restored = self._restore_replay(state.counters.stage)
        d = tcfg.dqn
        rate = cfg.rate or RateLimitConfig(
            float(d.batch_size), max(d.learning_starts, d.batch_size), 200.0 * d.batch_size
        )
        self.limiter = RateLimiter(rate, d.batch_size)
        # Restored rows were sampled before: they pass learning-starts, not the target.
        self.limiter.inserted(min(self.replay_restored, rate.min_inserts))
        self.stats: Counter[str] = new_stats()
        self._inserted: dict[tuple[str, int], _Seen] = {}
        """The episodes the replay holds, by stream: saved with each checkpoint, so a
        restarted learner drops a resent episode its restored replay has and takes one
        the dead learner had taken after its last checkpoint (lost with it)."""
        if state is not None:
            for key, d in state.extra.get("inserted", {}).items():
                worker, _, inc = key.rpartition(STREAM_SEP)
                self._inserted[(worker, int(inc))] = _Seen.from_json(d)
        self._seen: dict[tuple[str, int], _Seen] = {k: v.copy() for k, v in self._inserted.items()}
        """Every episode decoded since start (and those restored): the dedup on arrival."""
        self._queue: queue.Queue[bytes] = queue.Queue(maxsize=cfg.queue_size)
        self._stop = threading.Event()
        self._interrupted = threading.Event()
        self._extra: StatusFn | None = None
        self._recent: deque[float] = deque(maxlen=100)
        self._losses: deque[float] = deque(maxlen=100)
        self._last_eval: EvalResult | None = None
        self._weights_raw: bytes | None = None
        self._acks: dict[str, tuple[int, int]] = {}
        self._heard_at: dict[str, float] = {}
        """worker id -> when its last message arrived (who can play demonstrations)."""
        self._demo_got: set[int] = set()
        """Indices of this stage's demonstrations in the trainer's demonstrations' replay."""
        self._demo_worker: str | None = None
        self._demo_seeds: tuple[int | None, list[int]] | None = None
        """(stage, the reset seeds of its demonstrations), made on first request."""
        self._pretrain_due = False
        self._last_control = 0.0
        self.learner_id = f"{random.SystemRandom().getrandbits(48):012x}"
        self.keys = Keys(cfg.run)
        self._log = _AppendCsv(self.out / "learner.csv", LEARNER_FIELDS)
        self._episodes_log = _AppendCsv(self.out / EPISODES_FILE, EPISODE_FIELDS)
        self._tb: Any = None
        if cfg.tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(self.out / "tb"))
        self.session = open_session(cfg.transport)
        self._weights_pub = self.session.declare_publisher(
            self.keys.weights,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._control_pub = self.session.declare_publisher(self.keys.control)
        self._queryable = self.session.declare_queryable(self.keys.weights, self._on_query)
        self._sub = self.session.declare_subscriber(self.keys.all_transitions, self._on_sample)
        self._ingest = threading.Thread(target=self._ingest_loop, name="ingest", daemon=True)
        self._ingest.start()
        self._said_stop = False
        self._heartbeat = threading.Thread(target=self._control_loop, name="control", daemon=True)
        self._heartbeat.start()

    # ----- Zenoh callbacks: hand over bytes, nothing else -----
    def _on_sample(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        while not self._stop.is_set():
            try:
                self._queue.put(raw, timeout=0.5)
                return
            except queue.Full:
                self.stats["backpressure_waits"] += 1

    def _on_query(self, query: zenoh.Query) -> None:
        raw = self._weights_raw
        if raw is not None:
            query.reply(self.keys.weights, raw)

    # ----- state -----
    @property
    def stage(self) -> int | None:
        s = self.trainer.stage
        return s if isinstance(s, int) else None

    @property
    def epsilon(self) -> float:
        t = self.cfg.train
        return linear_epsilon(t.eps_start, t.eps_end, self.episodes / max(t.episodes - 1, 1))

    def _modules(self) -> dict[str, torch.nn.Module]:
        dqn = self.trainer.dqn
        modules: dict[str, torch.nn.Module] = {"online": dqn.online, "target": dqn.target}
        if dqn.value is not None:
            modules["value"] = dqn.value.net
        return modules

    def _optimizers(self) -> dict[str, torch.optim.Optimizer]:
        dqn = self.trainer.dqn
        optimizers: dict[str, torch.optim.Optimizer] = {"q": dqn.optimizer}
        if dqn.value is not None:
            optimizers["value"] = dqn.value.optimizer
        return optimizers

    def _restore_replay(self, stage: int | None) -> int:
        """Load the saved replay when it belongs to this stage and model; rows restored."""
        path = self.out / REPLAY_FILE
        try:
            arrays, at = load_replay(path)
            if at.stage != stage:
                raise LearnerStateError(f"replay of stage {at.stage}, learner at {stage}")
            self.trainer.replay.load_state_dict(arrays)
        except (LearnerStateError, KeyError, ValueError) as e:  # data: it refills
            tqdm.write(f"not restoring replay from {path}: {e}", file=sys.stderr)
            return 0
        n = len(self.trainer.replay)
        tqdm.write(
            f"restored {n} transitions of replay (saved at episode {at.episodes})", file=sys.stderr
        )
        return n

    # ----- receive path -----
    def _ingest_loop(self) -> None:
        while not self._stop.is_set():
            try:
                raw = self._queue.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle(raw)
                if time.monotonic() - self._last_control > ACK_EVERY_S:
                    self.publish_control()  # hand the workers their credit back promptly
            except Exception:  # one bad message or a glitch must not end the receive path
                self.stats["ingest_errors"] += 1
                log.exception("ingest: unexpected error handling a message (dropped)")
                tqdm.write(
                    f"ingest error #{self.stats['ingest_errors']} (see the log); going on",
                    file=sys.stderr,
                )

    def handle(self, raw: bytes) -> bool:
        """Decode, check and insert one transitions message; True when it was accepted.

        Every decoded episode gets a row in ``episodes.csv`` (:data:`EPISODE_FIELDS`)
        with what became of it, so an audit can match it against the worker's ledger.
        """
        s = self.stats
        s["received"] += 1
        try:
            msg = decode_transitions(raw)
        except UnknownVersion:
            s["unknown_version"] += 1
            return False
        except WireError:
            s["malformed"] += 1
            return False
        m = msg.meta
        self._heard_at[m.worker_id] = time.monotonic()
        outcome = self._take(msg)
        # Acknowledged once handled, not on arrival: an episode still waiting for room
        # when the learner dies must stay unacknowledged, so its worker sends it again.
        prev = self._acks.get(m.worker_id)
        if prev is None or prev[0] != m.incarnation or m.seq > prev[1]:
            self._acks[m.worker_id] = (m.incarnation, m.seq)  # a resend never acks backwards
        self._episodes_log.write(
            {
                "time": f"{time.time():.3f}",
                "worker_id": m.worker_id,
                "incarnation": m.incarnation,
                "seq": m.seq,
                "stage": "" if m.stage is None else m.stage,
                "steps": m.steps,
                "outcome": outcome,
                "episode": self.episodes,
                "learner_id": self.learner_id,
            }
        )
        return outcome == "accepted"

    def _take(self, msg: TransitionsMsg) -> str:
        """Insert a decoded episode if it is new, due and fits; the :data:`STATS` name of
        what became of it ('accepted', 'duplicates', 'late', 'stale', 'malformed'), or
        'stopped' when the run ended while it waited for room."""
        s, m = self.stats, msg.meta
        if not self._seen.setdefault((m.worker_id, m.incarnation), _Seen()).add(m.seq):
            outcome = "duplicates"
        elif self.episodes >= self.cfg.train.episodes:
            outcome = "late"
        elif m.stage != self.stage:
            outcome = "stale"
        elif not self._fits(msg):
            outcome = "malformed"
        elif m.demo >= 0:
            return self._take_demo(msg)
        else:
            while not self.limiter.await_insert(0.2):
                if self._stop.is_set():
                    return "stopped"
            with self.lock:
                if m.stage != self.stage:  # the curriculum moved on while we waited
                    outcome = "stale"
                else:
                    self._insert(msg)
                    return "accepted"
        s[outcome] += 1
        return outcome

    def _take_demo(self, msg: TransitionsMsg) -> str:
        """A demonstration we asked for into the trainer's demonstrations (not replay: no
        training episode, no curriculum record); its :data:`STATS` name, or 'demo'."""
        m = msg.meta
        with self.lock:
            if m.stage != self.stage:
                outcome = "stale"
            elif m.demo >= self.cfg.train.demos or m.demo in self._demo_got:
                outcome = "duplicates"  # a replay of one we have (the worker was replaced)
            else:
                self.trainer.add_demo(msg.transitions)
                self.trainer.demo_steps += m.steps
                self._demo_got.add(m.demo)
                self.stats["demos"] += 1
                self._pretrain_due = len(self._demo_got) == self.cfg.train.demos
                return "demo"
        self.stats[outcome] += 1
        return outcome

    def _demo_request(self) -> DemoRequest | None:
        """The demonstrations of this stage still missing, asked of the worker heard most
        recently (another once it goes quiet); None when all are in or none is asked."""
        n = self.cfg.train.demos
        with self.lock:
            if n <= 0 or len(self._demo_got) >= n:
                return None
            now = time.monotonic()
            live = {w: t for w, t in self._heard_at.items() if now - t < DEMO_WORKER_QUIET_S}
            if self._demo_worker not in live:
                self._demo_worker = max(live, key=lambda w: live[w]) if live else None
            if self._demo_worker is None:
                return None
            if self._demo_seeds is None or self._demo_seeds[0] != self.stage:
                self._demo_seeds = (self.stage, self.trainer.demo_seeds())
            missing = [i for i in range(n) if i not in self._demo_got]
            return DemoRequest(
                worker_id=self._demo_worker,
                stage=self.stage,
                indices=missing,
                seeds=self._demo_seeds[1],
            )

    def _fits(self, msg: TransitionsMsg) -> bool:
        t, spec = msg.transitions, self.trainer.spec
        if t.image.shape[1:] != spec.heightmap.shape or (t.held is not None) != (spec.k == 2):
            return False
        if t.held is not None and t.held.shape[1:] != (spec.crop_size, spec.crop_size):
            return False
        n = spec.lattice.size
        finite = (t.reward, t.image, t.next_image, t.hand, t.next_hand, msg.priority)
        return bool(
            np.all((t.action >= 0) & (t.action < n)) and all(np.isfinite(a).all() for a in finite)
        )

    def _insert(self, msg: TransitionsMsg) -> None:
        m, t = msg.meta, self.trainer
        t.replay.add(msg.transitions, msg.priority)
        self._inserted.setdefault((m.worker_id, m.incarnation), _Seen()).add(m.seq)
        t.observe_selections(msg.transitions, msg.q_max)
        self.limiter.inserted(m.steps)
        self.stats["accepted"] += 1
        self.episodes += 1
        t.count_env_steps(m.steps)
        self._recent.append(float(m.success))
        row: dict[str, float | int | str] = {
            "episode": self.episodes,
            "reward": m.episode_return,
            "success": int(m.success),
            "epsilon": round(m.epsilon, 5),
            "loss": f"{np.mean(self._losses):.6g}" if self._losses else "",
            "steps": m.steps,
            "stage": "" if m.stage is None else m.stage,
        }
        t.log_episode(row)
        cur = t.curriculum
        watched = cur is not None and (cur.cfg.greedy_every <= 0 or m.epsilon == 0.0)
        if t.curriculum is not None and watched:
            switch = t.curriculum.record(self.episodes, m.success)
            if switch is not None:
                tqdm.write(
                    f"stage {switch.from_stage} -> {switch.to_stage} after episode "
                    f"{switch.episode} (window success {switch.window_success:.2f})"
                )
                t.advance(switch.to_stage)
                self._demo_got, self._demo_worker = set(), None  # the new stage's, anew
                self.limiter.reset()
                self._recent.clear()
                self.publish_weights()

    # ----- outputs -----
    def publish_weights(self) -> None:
        """Publish the online weights as a new version (and keep them for queries)."""
        with self.lock:
            self.weights_version += 1
            meta = WeightsMeta(
                version=self.weights_version,
                updates=self.trainer.dqn.updates,
                stage=self.stage,
                model=self.trainer.spec,
            )
            state = self.trainer.policy().state_dict()
            tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
            raw = encode_weights(meta, save_safetensors(tensors))
            self._weights_raw = raw
        self._weights_pub.put(raw)
        self.publish_control()

    def _control_loop(self) -> None:
        """Control every ``control_every_s``, from its own thread: a checkpoint, a push to
        the policy server or an evaluation in the main loop never silences it (workers
        take 2 s without control for a learner gone)."""
        while not self._stop.wait(self.cfg.control_every_s):
            try:
                self.publish_control()
            except Exception:  # a glitch must not end the heartbeat
                log.exception("control: unexpected error publishing control (going on)")

    def publish_control(self, stop: bool = False) -> None:
        """Tell the workers task, stage, epsilon, progress and acks; once ``stop`` was
        said, every later control says it too."""
        self._said_stop = self._said_stop or stop
        stop = self._said_stop
        t = self.cfg.train
        meta = ControlMeta(
            learner_id=self.learner_id,
            task=t.task,
            task_options=dict(self.trainer.options),
            stage=self.stage,
            epsilon=self.epsilon,
            gamma=t.dqn.gamma,
            weights_version=self.weights_version,
            updates=self.trainer.dqn.updates,
            episodes=self.episodes,
            greedy_every=0 if t.curriculum is None else t.curriculum.greedy_every,
            stop=stop,
            demos=None if stop else self._demo_request(),
            acks=dict(self._acks),
        )
        self._last_control = time.monotonic()
        self._control_pub.put(encode_control(meta))

    def checkpoint(self) -> Path:
        """Write the policy checkpoint and the resumable state, each atomically."""
        with self.lock:
            path = self.out / POLICY_FILE
            save_checkpoint(
                path, self.trainer.policy(), self.trainer.checkpoint_meta(self.episodes)
            )
            counters = Counters(
                updates=self.trainer.dqn.updates,
                episodes=self.episodes,
                env_steps=self.trainer.env_steps,
                stage=self.stage,
                epsilon=self.epsilon,
                weights_version=self.weights_version,
            )
            inserted = {f"{w}{STREAM_SEP}{i}": v.to_json() for (w, i), v in self._inserted.items()}
            save_state(
                self.out / STATE_FILE,
                self._modules(),
                self._optimizers(),
                counters,
                {"inserted": inserted},
            )
            replay = self.trainer.replay
            rows = int(self.cfg.replay_checkpoint_mb * 2**20) // max(replay.row_nbytes, 1)
            rows_state = replay.state_dict(rows) if rows > 0 else None
        if rows_state is not None:  # written outside the lock: ingest and training go on
            save_replay(self.out / REPLAY_FILE, rows_state, counters)
        if self.cfg.publish is not None:
            url, fn, token = self.cfg.publish
            try:
                fn(url, path, token)
            except Exception as e:  # a policy server being down must not stop training
                tqdm.write(f"publishing {path} to {url} failed: {e}")
        return path

    def _update(self) -> None:
        t = self.trainer
        with self.lock:
            if len(t.replay) < self.cfg.train.dqn.batch_size:
                return
            loss = t.learn()
        self.limiter.sampled(self.cfg.train.dqn.batch_size)
        self._losses.append(loss)

    # ----- the loop -----
    def run(self) -> TrainResult:
        """Train until ``train.episodes`` episodes were accepted, then write the outputs."""
        tcfg = self.cfg.train
        self.publish_weights()
        bar = tqdm(
            total=tcfg.episodes,
            initial=self.episodes,
            desc=f"learner {tcfg.task}",
            unit="ep",
            disable=not tcfg.progress,
        )
        last_status = time.monotonic()
        last_counts = (self.trainer.dqn.updates, self.trainer.env_steps)
        evals_done = self.episodes // tcfg.eval_every if tcfg.eval_every else 0
        try:
            while self.episodes < tcfg.episodes and not self._interrupted.is_set():
                if self.trainer.solved():
                    break
                if not self._ingest.is_alive():
                    raise RuntimeError("the ingest thread ended: nothing more can be learned")
                if self._pretrain_due:
                    with self.lock:
                        self.trainer.pretrain_on_demos()
                        self._pretrain_due = False
                    self.publish_weights()
                if self.limiter.await_sample(0.05):
                    self._update()
                    u = self.trainer.dqn.updates
                    if u % self.cfg.publish_every == 0:
                        self.publish_weights()
                    if u % self.cfg.checkpoint_every == 0:
                        self.checkpoint()
                if tcfg.eval_every and self.episodes // tcfg.eval_every > evals_done:
                    evals_done = self.episodes // tcfg.eval_every
                    with self.lock:
                        self._last_eval = self.trainer.evaluate(self.episodes)
                now = time.monotonic()
                if not self._heartbeat.is_alive():
                    raise RuntimeError("the control thread ended: workers would think us gone")
                if now - last_status >= self.cfg.status_every_s:
                    counts = (self.trainer.dqn.updates, self.trainer.env_steps)
                    rates = [
                        (c - p) / (now - last_status)
                        for c, p in zip(counts, last_counts, strict=True)
                    ]
                    last_status, last_counts = now, counts
                    self._status(bar, rates[0], rates[1])
            if self._interrupted.is_set():
                self.trainer.interrupted = True
                tqdm.write(
                    f"interrupted after {self.episodes} episodes: writing outputs", file=sys.stderr
                )
            with self.lock:
                stand = self._interrupted.is_set() and self._last_eval is not None
                last = self._last_eval if stand else self.trainer.evaluate(self.episodes)
                assert last is not None
                self.trainer.episodes_done = self.episodes
                result = self.trainer.finish(last)
            self.checkpoint()
            for _ in range(5):  # control is best effort: say stop a few times
                self.publish_control(stop=True)
                time.sleep(0.1)
            return result
        finally:
            bar.close()

    def interrupt(self) -> None:
        """End :meth:`run` early, as its last episode would (safe from a signal handler)."""
        self._interrupted.set()

    def report(self, extra: StatusFn) -> None:
        """Add ``extra()``'s counters to every status row and the progress bar."""
        self._extra = extra

    def _status(self, bar: tqdm, ups: float, eps: float) -> None:
        s, replay = self.stats, self.trainer.replay
        success = float(np.mean(self._recent)) if self._recent else 0.0
        greedy = "" if self._last_eval is None else f"{self._last_eval.success_rate:.2f}"
        row: dict[str, float | int | str] = {
            "wall_s": round(time.perf_counter() - self.trainer.t0, 2),
            "updates": self.trainer.dqn.updates,
            "episodes": self.episodes,
            "env_steps": self.trainer.env_steps,
            "updates_per_s": round(ups, 2),
            "env_steps_per_s": round(eps, 2),
            "stage": "" if self.stage is None else self.stage,
            "epsilon": round(self.epsilon, 4),
            "success": round(success, 4),
            "greedy": greedy,
            "loss": f"{np.mean(self._losses):.6g}" if self._losses else "",
            "weights_version": self.weights_version,
            "queue_depth": self._queue.qsize(),
            "replay": len(replay),
            "rss_mb": resident_mb(),
            "replay_mb": round(len(replay) * replay.row_nbytes / 2**20, 1),
            **{k: v for k, v in s.items() if k in LEARNER_FIELDS},
        }
        extra = dict(self._extra()) if self._extra is not None else {}
        row.update(extra)
        self._log.write(row)
        if self._tb is not None:
            step = self.trainer.dqn.updates
            for k in (
                "success",
                "updates_per_s",
                "env_steps_per_s",
                "epsilon",
                "malformed",
                "duplicates",
                "unknown_version",
                "stale",
                "queue_depth",
                "ingest_errors",
            ):
                self._tb.add_scalar(f"learner/{k}", float(row[k]), step)
            if self._last_eval is not None:
                self._tb.add_scalar("learner/greedy_success", self._last_eval.success_rate, step)
        bar.n = min(self.episodes, bar.total)
        bar.set_postfix(
            {
                "stage": row["stage"] or "-",
                "success": f"{success:.2f}",
                "greedy": greedy or "-",
                "upd/s": f"{ups:.0f}",
                "env/s": f"{eps:.0f}",
                **(
                    {"restarts": str(extra["worker_restarts"])}
                    if "worker_restarts" in extra
                    else {}
                ),
            },
            refresh=True,
        )

    def close(self) -> None:
        self._stop.set()
        self.limiter.close()
        self._ingest.join(timeout=5)
        self._heartbeat.join(timeout=5)
        try:
            self.session.close()
        finally:
            self._log.close()
            self._episodes_log.close()
            if self._tb is not None:
                self._tb.close()
            self.trainer.close()


@contextmanager
def stop_on_signals(learner: Learner) -> Iterator[None]:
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


def run_learner(cfg: LearnerConfig) -> TrainResult:
    """Run a learner to the end of its episodes (or SIGTERM / Ctrl-C); returns what a
    one-process run returns."""
    learner = Learner(cfg)
    try:
        with stop_on_signals(learner):
            return learner.run()
    finally:
        learner.close()


def _keep_old_logs(out: Path, updates: int) -> None:
    """A resumed run starts its episode logs afresh; keep the old ones beside them."""
    for name in ("metrics.csv", "eval.csv"):
        p = out / name
        if p.is_file():
            p.replace(out / f"{p.stem}.before-{updates}{p.suffix}")


def resident_mb() -> float | str:
    """This process's resident memory in MB ('' where /proc is not there)."""
    try:
        pages = int(Path("/proc/self/statm").read_text().split()[1])
    except (OSError, IndexError, ValueError):
        return ""
    return round(pages * os.sysconf("SC_PAGE_SIZE") / 2**20, 1)


class _AppendCsv:
    """A CSV log appended to across restarts, flushed row by row."""

    def __init__(self, path: Path, fields: tuple[str, ...]) -> None:
        new = not path.is_file() or path.stat().st_size == 0
        self._file = open(path, "a", newline="")  # noqa: SIM115 (closed by close())
        self._writer = csv.DictWriter(self._file, fieldnames=fields, extrasaction="ignore")
        if new:
            self._writer.writeheader()
            self._file.flush()

    def write(self, row: dict[str, float | int | str]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()
