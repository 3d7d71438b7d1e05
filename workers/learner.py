"""The Zenoh learner: ingest episodes from workers, drive the learner core, talk back.

It keeps only what being a service over Zenoh takes: ingest, dedup, acks, the
rate limiter and control. The core learns (``workers.core``), the run log is
what a reader opens (``workers.run_log``), the run state what a restart resumes.

Threads: Zenoh's receive callback only queues raw bytes, and *blocks* when the
bounded queue is full (back-pressure, not drop: TCP fills and the actors'
reliable, blocking publishers wait). The ingest thread decodes, drops and counts
malformed, unknown-version, duplicate and stale messages, waits on the rate
limiter and hands episodes to the core. The control thread broadcasts task,
stage, epsilon and acks. The main thread updates, publishes weights every K
updates, evaluates, checkpoints every M and writes status rows. No thread dies
silently: an error on one message is logged and counted (``ingest_errors``); a
thread that ends anyway makes the main loop raise, so the supervisor restarts
the process. :meth:`Learner.interrupt` (SIGTERM) ends the run as its last episode.
"""

from __future__ import annotations

import logging
import queue
import random
import sys
import threading
import time
from collections import Counter, deque
from collections.abc import Callable, Mapping
from dataclasses import asdict
from pathlib import Path

import numpy as np
import zenoh
from safetensors.torch import save as save_safetensors
from tqdm import tqdm

from shared.learning.checkpoint import save_checkpoint
from shared.transport import Keys, open_session
from shared.wire import (
    MAX_DEMOS,
    ControlMeta,
    TransitionsMeta,
    TransitionsMsg,
    UnknownVersion,
    WireError,
    decode_transitions,
    encode_control,
)
from workers.cell_store import CellStore
from workers.config import LearnerConfig, TrainResult
from workers.core import LearnerCore
from workers.dedup import StreamDedup
from workers.demo_desk import DemoDesk
from workers.evaluate import EvalResult
from workers.gate import Gate
from workers.learner_status import EpisodeLog, StatusWriter, new_stats
from workers.rate_limit import RateLimitConfig, RateLimiter
from workers.run_log import CHECKPOINT_FILE, RunLog, resume_state
from workers.run_state import BackgroundSaver
from workers.signals import stop_on_signals
from workers.wire import WeightsMeta, encode_weights, fits_model

ACK_EVERY_S = 0.02
"""Shortest interval between control messages sent to return credit after an insert."""
log = logging.getLogger(__name__)


class Learner:
    """One learner process; :meth:`run` trains until ``train.episodes`` arrived."""

    def __init__(self, cfg: LearnerConfig) -> None:
        tcfg = cfg.train
        if tcfg.demos > MAX_DEMOS:
            raise ValueError(f"at most {MAX_DEMOS} demonstrations per stage, got {tcfg.demos}")
        self.cfg = cfg
        self.out = Path(tcfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        saved = resume_state(tcfg)
        self.resumed = saved is not None
        self.core = LearnerCore(tcfg, saved)
        self.log = RunLog(tcfg, None if saved is None else saved.section("log"))
        self.log.write_settings(self.core.options, {"flywheel": asdict(cfg.flywheel)})
        own = {} if saved is None else saved.section("learner")
        self.weights_version = int(own.get("weights_version", -1))
        self.replay_restored = self.core.replay_restored
        """Transitions read back from the saved replay on resume."""
        if self.replay_restored:
            tqdm.write(f"restored {self.replay_restored} transitions of replay", file=sys.stderr)
        self.lock = threading.RLock()
        d = tcfg.dqn
        rate = cfg.rate or RateLimitConfig(
            float(d.batch_size), max(d.learning_starts, d.batch_size), 200.0 * d.batch_size
        )
        self.limiter = RateLimiter(rate, d.batch_size)
        # Restored rows were sampled before: they pass learning-starts, not the target.
        self.limiter.inserted(min(self.replay_restored, rate.min_inserts))
        self.stats: Counter[str] = new_stats()
        self.dedup = StreamDedup.from_json(own.get("inserted", {}))
        """Episodes seen (on arrival) and those the replay holds (saved with the state)."""
        self.cells = CellStore(self.out)
        """Accepted cell episodes, on disk before they are acknowledged: read back whole."""
        if len(self.cells) and not tcfg.resume:
            raise ValueError(
                f"{self.out} holds {len(self.cells)} accepted cell episodes: --resume to go on "
                "learning from them, or start afresh in another --out"
            )
        for stored in self.cells.stored():
            m = stored.meta
            self.core.add_cell_transitions(stored.transitions, stored.q_max, self._cell_demo(m))
            self.dedup.arrived(m.worker_id, m.incarnation, m.seq)
            self.dedup.inserted(m.worker_id, m.incarnation, m.seq)
            self.limiter.inserted(m.steps)
        if len(self.cells):
            tqdm.write(f"restored {len(self.cells)} cell episodes", file=sys.stderr)
        fly = cfg.flywheel
        self.gate: Gate | None = None
        """Sim validation before each push (``--gate-episodes``), or None."""
        if fly.gate_episodes and cfg.publish is not None:
            self.gate = Gate(self.core, fly.gate_episodes, fly.gate_margin, self.out)
            ref = own.get("gate_reference")
            if ref is None:
                ref = self.gate.measure_reference(self.core)
            self.gate.reference = float(ref)
            tqdm.write(f"gate: the starting policy scores {ref:.3f} on its scenes", file=sys.stderr)
        self._offered_at = int(own.get("offered_at", self.core.cell_episodes))
        """Cell episodes accepted when a version was last offered to the server."""
        self._queue: queue.Queue[bytes] = queue.Queue(maxsize=cfg.queue_size)
        self._cell_queue: queue.Queue[bytes] = queue.Queue(maxsize=cfg.queue_size)
        """Cells' episodes: their own queue and ingest thread, so that they never wait
        behind sim episodes the rate limiter holds back."""
        self._books = threading.Lock()
        """Around the arrival dedup, the acks and the episode log (two ingest threads)."""
        self._stop = threading.Event()
        self._interrupted = threading.Event()
        self._recent: deque[float] = deque(own.get("recent", ()), maxlen=100)
        """Success of the last accepted episodes (the status rows)."""
        self._losses: deque[float] = deque(own.get("losses", ()), maxlen=100)
        """The last updates' losses (each episode row's ``loss``)."""
        self._last_eval: EvalResult | None = None
        self._weights_raw: bytes | None = None
        self._acks: dict[str, tuple[int, int]] = {}
        self.demo_desk = DemoDesk()
        """Which worker plays the stage's demonstrations."""
        self._pretrain_due = False
        self._last_control = 0.0
        self._said_stop = False
        self._saver = BackgroundSaver()
        self.learner_id = f"{random.SystemRandom().getrandbits(48):012x}"
        self.keys = Keys(cfg.run)
        self._episodes_log = EpisodeLog(self.out)
        self.status = StatusWriter(self.out, cfg.tensorboard)
        self.session = open_session(cfg.transport)
        self._weights_pub = self.session.declare_publisher(
            self.keys.weights,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
        )
        self._control_pub = self.session.declare_publisher(self.keys.control)
        self._queryable = self.session.declare_queryable(self.keys.weights, self._on_query)
        self._sub = self.session.declare_subscriber(self.keys.all_transitions, self._on_sample)
        self._cell_sub = self.session.declare_subscriber(self.keys.all_cells, self._on_cell)
        self._ingests = [
            threading.Thread(target=self._ingest_loop, args=(q,), name=name, daemon=True)
            for q, name in ((self._queue, "ingest"), (self._cell_queue, "cell-ingest"))
        ]
        for t in self._ingests:
            t.start()
        self._heartbeat = threading.Thread(target=self._control_loop, name="control", daemon=True)
        self._heartbeat.start()

    @property
    def episodes(self) -> int:
        """Episodes taken so far: the sim workers' training episodes and the cells'."""
        return self.core.episodes + self.core.cell_episodes

    def _on_sample(self, sample: zenoh.Sample, into: queue.Queue[bytes] | None = None) -> None:
        raw = sample.payload.to_bytes()
        q = self._queue if into is None else into
        while not self._stop.is_set():
            try:
                q.put(raw, timeout=0.5)
                return
            except queue.Full:
                self.stats["backpressure_waits"] += 1

    def _on_cell(self, sample: zenoh.Sample) -> None:
        self._on_sample(sample, self._cell_queue)

    def _on_query(self, query: zenoh.Query) -> None:
        raw = self._weights_raw
        if raw is not None:
            query.reply(self.keys.weights, raw)

    def _ingest_loop(self, q: queue.Queue[bytes]) -> None:
        while not self._stop.is_set():
            try:
                raw = q.get(timeout=0.1)
            except queue.Empty:
                continue
            try:
                self.handle(raw)
                if time.monotonic() - self._last_control > ACK_EVERY_S:
                    self.publish_control()  # hand the workers their credit back promptly
            except Exception:  # one bad message or a glitch must not end the receive path
                self.stats["ingest_errors"] += 1
                log.exception("ingest: unexpected error handling a message (dropped)")
                n = self.stats["ingest_errors"]
                tqdm.write(f"ingest error #{n} (see the log); going on", file=sys.stderr)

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
        self.demo_desk.heard(m.worker_id)
        outcome = self._take(msg, raw)
        # Acknowledged once handled, not on arrival: an episode still waiting for room
        # when the learner dies must stay unacknowledged, so its worker sends it again.
        with self._books:
            prev = self._acks.get(m.worker_id)
            if prev is None or prev[0] != m.incarnation or m.seq > prev[1]:
                self._acks[m.worker_id] = (m.incarnation, m.seq)  # never acks backwards
            self._episodes_log.write(m, outcome, self.episodes, self.learner_id)
        return outcome == "accepted"

    def _take(self, msg: TransitionsMsg, raw: bytes) -> str:
        """Insert a decoded episode if it is new, due and fits; the :data:`STATS` name of
        what became of it, or 'stopped' when the run ended while it waited for room."""
        m = msg.meta
        with self._books:
            new = self.dedup.arrived(m.worker_id, m.incarnation, m.seq)
        if not new:
            outcome = "duplicates"
        elif self.episodes >= self.core.budget:
            outcome = "late"
        elif m.source == "cell":
            outcome = self._take_cell(msg, raw)
            if outcome == "accepted":
                return outcome
        elif m.stage != self.core.stage:
            outcome = "stale"
        elif not fits_model(msg, self.core.spec):
            outcome = "malformed"
        elif m.demo >= 0:
            outcome = self._take_demo(msg)
            if outcome == "demos":
                self.stats["demos"] += 1
                return "demo"
        else:
            while not self.limiter.await_insert(0.2):
                if self._stop.is_set():
                    return "stopped"
            with self.lock:
                if m.stage != self.core.stage:  # the curriculum moved on while we waited
                    outcome = "stale"
                else:
                    self._insert(msg)
                    return "accepted"
        self.stats[outcome] += 1
        return outcome

    def _cell_demo(self, meta: TransitionsMeta) -> bool:
        """Whether a cell episode is also a demonstration (``flywheel.cell_demos``: its
        successes are)."""
        return self.cfg.flywheel.cell_demos and meta.success

    def _take_cell(self, msg: TransitionsMsg, raw: bytes) -> str:
        """A robot cell's episode into the cell store (on disk first: it is acknowledged
        once this returns) and the cell replay: 'accepted' or 'malformed'."""
        m = msg.meta
        if not fits_model(msg, self.core.spec):
            return "malformed"
        with self.lock:
            self.cells.add(raw, msg, self.core.updates)
            self.core.add_cell_transitions(msg.transitions, msg.q_max, self._cell_demo(m))
            self.dedup.inserted(m.worker_id, m.incarnation, m.seq)
        self.limiter.inserted(m.steps)
        self.stats["accepted"] += 1
        self.stats["cell_episodes"] += 1
        return "accepted"

    def _take_demo(self, msg: TransitionsMsg) -> str:
        """A demonstration we asked for into the core's demonstrations (no training
        episode, no curriculum record): 'demos', 'stale' or 'duplicates'."""
        m = msg.meta
        with self.lock:
            if m.stage != self.core.stage:
                return "stale"
            if not self.core.add_demo(m.demo, msg.transitions):
                return "duplicates"  # a replay of one we have (the worker was replaced)
            self._pretrain_due = not self.core.demos_missing()
            return "demos"

    def _insert(self, msg: TransitionsMsg) -> None:
        m, core = msg.meta, self.core
        core.add_transitions(msg.transitions, priority=msg.priority, q_max=msg.q_max)
        self.dedup.inserted(m.worker_id, m.incarnation, m.seq)
        self.limiter.inserted(m.steps)
        self.stats["accepted"] += 1
        self._recent.append(float(m.success))
        self.log.log_episode(
            {
                "episode": core.episodes + 1,
                "reward": m.episode_return,
                "success": int(m.success),
                "epsilon": round(m.epsilon, 5),
                "loss": f"{np.mean(self._losses):.6g}" if self._losses else "",
                "steps": m.steps,
                "stage": "" if m.stage is None else m.stage,
            }
        )
        score = float(m.success) if m.score is None else m.score
        switch = core.add_episode(score, core.watch.counts(m.epsilon))
        if switch is not None:
            tqdm.write(
                f"stage {switch.from_stage} -> {switch.to_stage} after episode "
                f"{switch.episode} (window success {switch.window_success:.2f})"
            )
            self.demo_desk.reset()  # the new stage's demonstrations, anew
            self.limiter.reset()
            self._recent.clear()
            self.publish_weights()

    def publish_weights(self) -> None:
        """Publish the online weights as a new version (and keep them for queries)."""
        with self.lock:
            self.weights_version += 1
            meta = WeightsMeta(
                version=self.weights_version,
                updates=self.core.updates,
                stage=self.core.stage,
                model=self.core.spec,
            )
            raw = encode_weights(meta, save_safetensors(self.core.weights()))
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
        t, core = self.cfg.train, self.core
        meta = ControlMeta(
            learner_id=self.learner_id,
            task=t.task,
            task_options=core.scene_options,
            stage=core.stage,
            epsilon=core.epsilon(),
            gamma=t.dqn.gamma,
            weights_version=self.weights_version,
            updates=core.updates,
            episodes=core.episodes,
            greedy_every=core.watch.greedy_every,
            stop=stop,
            demos=None if stop else self.demo_desk.request(self.core, self.lock),
            acks=self._acks_now(),
            refine=t.refine,
            explore_offsets=t.explore_offsets,
            exact_demos=t.exact_demos,
        )
        self._last_control = time.monotonic()
        self._control_pub.put(encode_control(meta))

    def _acks_now(self) -> dict[str, tuple[int, int]]:
        with self._books:
            return dict(self._acks)

    def checkpoint(self, wait: bool = False) -> Path:
        """Write the policy checkpoint, then the run state in the background (``wait``:
        before returning); the policy is pushed to a policy server when one is set."""
        with self.lock:
            path = self.out / CHECKPOINT_FILE
            save_checkpoint(path, self.core.q_function(), self.core.checkpoint_meta())
            rows = int(self.cfg.replay_checkpoint_mb * 2**20) // max(self.core.replay.row_nbytes, 1)
            state = self.core.state(
                replay_rows=rows,
                log=self.log.state(self.core),
                learner={
                    "weights_version": self.weights_version,
                    "inserted": self.dedup.to_json(),
                    "losses": list(self._losses),
                    "recent": list(self._recent),
                    "gate_reference": None if self.gate is None else self.gate.reference,
                    "offered_at": self._offered_at,
                },
            )
        self._saver.save(self.out, state, wait)
        if self.cfg.publish is not None and not self.cfg.flywheel.push_every_cells:
            self.offer(path)
        return path

    def offer(self, path: Path) -> bool:
        """Push checkpoint ``path`` (the model as it is now) to the policy server, once it
        passes the gate when there is one; whether it was pushed."""
        assert self.cfg.publish is not None
        decision = None
        if self.gate is not None:
            with self.lock:
                decision = self.gate.check(self.core)
            if not decision.passed:
                self.gate.record(self.core, decision, pushed=False)
                tqdm.write(
                    f"gate: not pushed, {decision.candidate.success_rate:.3f} against "
                    f"{decision.reference:.3f} - {self.gate.margin}",
                    file=sys.stderr,
                )
                return False
        url, fn, token = self.cfg.publish
        pushed = False
        try:
            fn(url, path, token)
            pushed = True
        except Exception as e:  # a policy server being down must not stop training
            tqdm.write(f"publishing {path} to {url} failed: {e}")
        if self.gate is not None and decision is not None:
            self.gate.record(self.core, decision, pushed)
        return pushed

    def update(self) -> float | None:
        """One update when replay holds a batch; its loss (None: not yet)."""
        with self.lock:
            if not self.core.can_sample():
                return None
            loss = self.core.step(self.cfg.flywheel.cell_fraction)
        self.limiter.sampled(self.cfg.train.dqn.batch_size)
        self._losses.append(loss)
        return loss

    def run(self) -> TrainResult:
        """Train until ``train.episodes`` more episodes were accepted (sim and cell), then
        write the outputs."""
        tcfg, core = self.cfg.train, self.core
        self.publish_weights()
        bar = tqdm(
            total=core.budget,
            initial=self.episodes,
            desc=f"learner {tcfg.task}",
            unit="ep",
            disable=not tcfg.progress,
        )
        evals_done = self.episodes // tcfg.eval_every if tcfg.eval_every else 0
        self.status.start(core)
        try:
            while self.episodes < core.budget and not self._interrupted.is_set():
                if self.log.solved(core.final_stage):
                    break
                if not all(t.is_alive() for t in self._ingests):
                    raise RuntimeError("an ingest thread ended: nothing more can be learned")
                if self._pretrain_due:
                    with self.lock:
                        core.pretrain_on_demos()
                        self._pretrain_due = False
                    self.publish_weights()
                if self.limiter.await_sample(0.05) and self.update() is not None:
                    if core.updates % self.cfg.publish_every == 0:
                        self.publish_weights()
                    if core.updates % self.cfg.checkpoint_every == 0:
                        self.checkpoint()
                self._offer_due()
                if tcfg.eval_every and self.episodes // tcfg.eval_every > evals_done:
                    evals_done = self.episodes // tcfg.eval_every
                    with self.lock:
                        self._last_eval = self.log.evaluate(core, self.episodes)
                if not self._heartbeat.is_alive():
                    raise RuntimeError("the control thread ended: workers would think us gone")
                if self.status.due(self.cfg.status_every_s):
                    self._status(bar)
            interrupted = self._interrupted.is_set()
            if interrupted:
                tqdm.write(
                    f"interrupted after {self.episodes} episodes: writing outputs", file=sys.stderr
                )
            with self.lock:
                stand = interrupted and self._last_eval is not None
                last = self._last_eval if stand else self.log.evaluate(core, self.episodes)
                assert last is not None
                result = self.log.finish(core, last, interrupted)
            self.checkpoint(wait=True)
            for _ in range(5):  # control is best effort: say stop a few times
                self.publish_control(stop=True)
                time.sleep(0.1)
            return result
        finally:
            bar.close()

    def _offer_due(self) -> None:
        """With ``push_every_cells``: a checkpoint offered to the server after every N
        accepted cell episodes (an update past the last offer: a new version)."""
        every = self.cfg.flywheel.push_every_cells
        cells = self.core.cell_episodes
        if not every or self.cfg.publish is None or cells - self._offered_at < every:
            return
        self._offered_at = cells
        self.offer(self.checkpoint())

    def interrupt(self) -> None:
        """End :meth:`run` early, as its last episode would (safe from a signal handler)."""
        self._interrupted.set()

    def report(self, extra: Callable[[], Mapping[str, int]]) -> None:
        """Add ``extra()``'s counters to every status row and the progress bar."""
        self.status.extra = extra

    def _status(self, bar: tqdm) -> None:
        self.status.write(
            bar,
            self.core,
            wall_s=self.log.wall_s,
            success=float(np.mean(self._recent)) if self._recent else 0.0,
            last_eval=self._last_eval,
            loss=f"{np.mean(self._losses):.6g}" if self._losses else "",
            weights_version=self.weights_version,
            queue_depth=self._queue.qsize(),
            stats=self.stats,
        )

    def close(self) -> None:
        self._stop.set()
        self.limiter.close()
        for t in self._ingests:
            t.join(timeout=5)
        self._heartbeat.join(timeout=5)
        self._saver.join()
        try:
            self.session.close()
        finally:
            self._episodes_log.close()
            self.status.close()
            self.log.close()
            self.cells.close()
            if self.gate is not None:
                self.gate.close()


def run_learner(cfg: LearnerConfig) -> TrainResult:
    """Run a learner to the end of its episodes (or SIGTERM / Ctrl-C); returns what a
    one-process run returns."""
    learner = Learner(cfg)
    try:
        with stop_on_signals(learner):
            return learner.run()
    finally:
        learner.close()
