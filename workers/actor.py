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

import os
import random
import re
import socket
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import torch
import zenoh
from numpy.typing import NDArray
from safetensors.torch import load as load_safetensors

from shared.abstraction import AbstractState, HistoryTracker
from shared.heightmap import HeightmapContract
from shared.lattice import Lattice, index_to_action
from shared.learning.dense import DenseDeicticQ
from shared.learning.device import resolve_device
from shared.learning.networks import ConvConfig
from shared.learning.qmodels import DeicticQ, QFunction, build_qmodel, state_batch
from shared.tasks import Observation, Task, make_task
from workers.evaluate import is_success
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
    query_every_s: float = 1.0
    """How often to ask for weights while the control message says ours are stale."""
    window: int = 4
    """Flow control: episodes in flight beyond the learner's last acknowledgement."""
    credit_timeout_s: float = 5.0
    """Publish anyway after waiting this long for credit (episodes lost with a router)."""
    control_stale_s: float = 2.0
    """Without control for this long the learner counts as gone: act and publish freely."""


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


class Policy:
    """The actor's copy of the Q-function, rebuilt when the lattice changes."""

    def __init__(self, meta: WeightsMeta, blob: bytes, device: torch.device) -> None:
        self.version = meta.version
        self.stage = meta.stage
        self.k = int(meta.model["k"])
        self.model_spec = meta.model
        q = model_from_spec(meta.model)
        q.load_state_dict(load_safetensors(blob), strict=True)
        model: QFunction | DenseDeicticQ = q
        if meta.dense and isinstance(q, DeicticQ):
            model = DenseDeicticQ(q)
        self.model = model.to(device).eval()
        self.device = device

    def load(self, meta: WeightsMeta, blob: bytes) -> None:
        """Swap in newer weights of the same model."""
        target = self.model.q if isinstance(self.model, DenseDeicticQ) else self.model
        target.load_state_dict(load_safetensors(blob), strict=True)
        self.version = meta.version

    @torch.no_grad()
    def q_values(self, obs: Observation, state: AbstractState) -> torch.Tensor:
        return self.model.all_q(state_batch([obs], [state], self.device))[0]

    @torch.no_grad()
    def explore(self, obs: Observation, state: AbstractState, rng: np.random.Generator) -> int:
        """A uniformly random action among those the model allows."""
        mask = self.model.action_mask(state_batch([obs], [state], self.device))
        if mask is None:
            return int(rng.integers(self.model.lattice.size))
        return int(rng.choice(np.flatnonzero(mask[0].cpu().numpy())))


def model_from_spec(spec: dict[str, Any]) -> QFunction:
    """A fresh Q-function from CheckpointMeta-style fields (as weights messages carry)."""
    return build_qmodel(
        spec["algo"],
        Lattice.from_dict(spec["lattice"]),
        HeightmapContract.from_dict(spec["heightmap"]),
        int(spec["crop_size"]),
        int(spec["k"]),
        ConvConfig.from_dict(spec["network"]),
        float(spec.get("min_patch_height", 0.0)),
        float(spec.get("hierarchy_eta", 0.0)),
        bool(spec.get("hand_mask", False)),
    )


@dataclass
class _Episode:
    """Steps of one episode, gathered for one transitions message."""

    image: list[NDArray[np.float32]] = field(default_factory=list)
    hand: list[float] = field(default_factory=list)
    held: list[NDArray[np.float32]] = field(default_factory=list)
    action: list[int] = field(default_factory=list)
    reward: list[float] = field(default_factory=list)
    next_image: list[NDArray[np.float32]] = field(default_factory=list)
    next_hand: list[float] = field(default_factory=list)
    next_held: list[NDArray[np.float32]] = field(default_factory=list)
    terminated: list[bool] = field(default_factory=list)
    priority: list[float] = field(default_factory=list)

    def arrays(self) -> dict[str, NDArray[Any]]:
        out: dict[str, NDArray[Any]] = {
            "image": np.stack(self.image).astype(np.float32),
            "hand": np.asarray(self.hand, np.float32),
            "action": np.asarray(self.action, np.int64),
            "reward": np.asarray(self.reward, np.float32),
            "next_image": np.stack(self.next_image).astype(np.float32),
            "next_hand": np.asarray(self.next_hand, np.float32),
            "terminated": np.asarray(self.terminated, np.bool_),
            "priority": np.asarray(self.priority, np.float32),
        }
        if self.held:
            out["held"] = np.stack(self.held).astype(np.float32)
            out["next_held"] = np.stack(self.next_held).astype(np.float32)
        return out


class Actor:
    """One worker: a Zenoh session, a task, a policy copy; :meth:`run` acts until told to stop."""

    def __init__(self, cfg: ActorConfig) -> None:
        self.cfg = cfg
        self.keys = Keys(cfg.run)
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        self.rng = np.random.default_rng(cfg.seed)
        self.incarnation = random.SystemRandom().getrandbits(62)
        self.seq = 0
        self.episodes = 0
        self.weights_swaps = 0
        self._inbox = _Inbox()
        self.control: ControlMeta | None = None
        self.policy: Policy | None = None
        self.task: Task | None = None
        self._task_key: tuple[str, str] | None = None
        self._last_query = 0.0
        self._control_at = 0.0
        self._learner_id = ""
        self._base = 0
        self.credit_timeouts = 0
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

    def _on_weights(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._inbox.lock:
            self._inbox.weights = raw

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._on_weights(reply.ok)

    def close(self) -> None:
        if self.task is not None:
            self.task.close()
            self.task = None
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
                self._take_weights(meta, blob)
        c = self.control
        stale = self.policy is None or (c is not None and c.weights_version > self.policy.version)
        now = time.monotonic()
        if c is not None and stale and now - self._last_query > self.cfg.query_every_s:
            self._last_query = now
            self.session.get(self.keys.weights, self._on_reply, timeout=2.0)

    def _take_weights(self, meta: WeightsMeta, blob: bytes) -> None:
        p = self.policy
        if p is not None and meta.version <= p.version and meta.stage == p.stage:
            return
        if p is None or meta.model != p.model_spec:
            self.policy = Policy(meta, blob, self.device)
        else:
            p.load(meta, blob)
            p.stage = meta.stage
        self.weights_swaps += 1

    def _ready(self) -> bool:
        """Control and weights of the same stage are in hand, and the task matches them."""
        c, p = self.control, self.policy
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

    def run(self) -> int:
        """Act until the learner says stop (or ``max_episodes``); returns episodes published."""
        while True:
            self.poll()
            if self.control is not None and self.control.stop:
                return self.episodes
            if not self._ready():
                time.sleep(0.02)
                continue
            self.run_episode()
            if self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes:
                return self.episodes

    def run_episode(self) -> None:
        """One epsilon-greedy episode, published as one message."""
        c, p, task = self.control, self.policy, self.task
        assert c is not None and p is not None and task is not None
        eps, gamma, stage = c.epsilon, c.gamma, c.stage
        if c.greedy_every > 0 and self.episodes % c.greedy_every == c.greedy_every - 1:
            eps = 0.0  # an episode the curriculum watches
        obs = task.reset()
        tracker = HistoryTracker(p.k, task.crop_size)
        state = tracker.reset(obs.hand)
        ep = _Episode()
        version = p.version
        total, solved = 0.0, False
        q = p.q_values(obs, state)
        while True:
            greedy = self.rng.random() >= eps
            a = int(q.argmax()) if greedy else p.explore(obs, state, self.rng)
            action = index_to_action(p.model.lattice, a)
            res = task.step(action)
            nxt = tracker.step(obs.heightmap, action, res.observation.hand)
            ep.image.append(obs.heightmap.data)
            ep.hand.append(state.hand)
            ep.action.append(a)
            ep.reward.append(res.reward)
            ep.next_image.append(res.observation.heightmap.data)
            ep.next_hand.append(nxt.hand)
            ep.terminated.append(res.terminated)
            if state.held is not None and nxt.held is not None:
                ep.held.append(state.held)
                ep.next_held.append(nxt.held)
            total += res.reward
            solved = solved or is_success(res)
            done = res.terminated or res.truncated
            q_next = None if res.terminated else p.q_values(res.observation, nxt)
            # Ape-X initial priority, with the weights that acted.
            bootstrap = 0.0 if q_next is None else gamma * float(q_next.max())
            ep.priority.append(abs(res.reward + bootstrap - float(q[a])))
            if done:
                break
            obs, state = res.observation, nxt
            assert q_next is not None
            self.poll()  # new weights are taken between steps
            if self.policy is not p:
                break  # the lattice changed (new stage): this episode is void
            q = q_next if self.policy.version == version else p.q_values(obs, state)
            version = p.version
        if self.policy is not p:
            return
        self._await_credit()
        meta = TransitionsMeta(
            worker_id=self.cfg.worker_id,
            incarnation=self.incarnation,
            seq=self.seq,
            stage=stage,
            weights_version=version,
            epsilon=eps,
            episode_return=total,
            success=solved,
            steps=len(ep.action),
        )
        self.publisher.put(encode_transitions(meta, ep.arrays()))
        self.seq += 1
        self.episodes += 1

    def _await_credit(self) -> None:
        """Hold the next episode while ``window`` are in flight beyond the learner's ack.

        Zenoh's blocking congestion control alone pushes back only once socket
        and queue buffers (megabytes) are full, by which time the queued
        episodes are stale; this keeps the pipe a few episodes deep.
        """
        t0 = time.monotonic()
        while True:
            c, now = self.control, time.monotonic()
            if c is None or now - self._control_at > self.cfg.control_stale_s:
                return  # no learner in sight: publish anyway (into the void if it is down)
            if c.learner_id != self._learner_id:
                self._learner_id, self._base = c.learner_id, self.seq
            ack = c.acks.get(self.cfg.worker_id)
            mine = ack is not None and ack[0] == self.incarnation
            acked = max(ack[1] if mine and ack is not None else -1, self._base - 1)
            if self.seq - acked <= self.cfg.window:
                return
            if now - t0 > self.cfg.credit_timeout_s:
                self.credit_timeouts += 1
                return
            time.sleep(0.002)
            self.poll()


def run_actor(cfg: ActorConfig) -> int:
    """Run one worker until its learner stops; returns the episodes it published."""
    actor = Actor(cfg)
    try:
        return actor.run()
    finally:
        actor.close()
