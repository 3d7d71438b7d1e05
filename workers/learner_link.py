"""An actor's link to its learner: control in, versioned weights in (Acme's variable client).

Control (task, options, stage, epsilon, gamma, acks) arrives on
``deictic/<run>/control`` and weights with the model's description on
``deictic/<run>/weights``, also asked for with a query when control says a newer
version exists than the one held (after a restart). The Zenoh callbacks only keep
the newest raw bytes; :meth:`LearnerLink.update` decodes them, between steps, so
an episode never stalls on new weights.
"""

from __future__ import annotations

import sys
import threading
import time
from dataclasses import dataclass, field

import torch
import zenoh
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors

from shared.learning.spec import Evaluator, evaluator, trainable
from workers.config import FollowConfig
from workers.transport import Keys
from workers.wire import ControlMeta, WeightsMeta, WireError, decode_control, decode_weights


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


@dataclass
class _Inbox:
    """What the Zenoh callbacks leave for the acting loop: the latest of each, raw."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    control: bytes | None = None
    weights: bytes | None = None
    arrived: threading.Event = field(default_factory=threading.Event)
    """Set by every callback: wakes an idle actor as soon as its learner speaks."""


class LearnerLink:
    """The newest control and model from the learner, taken in by :meth:`update`."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        follow: FollowConfig,
        device: torch.device,
        worker_id: str,
    ) -> None:
        self.session, self.keys, self.follow, self.device = session, keys, follow, device
        self.worker_id = worker_id
        """Named in the messages this link prints."""
        self.control: ControlMeta | None = None
        self.model: ModelCopy | None = None
        self.malformed = 0
        """Control or weights messages that did not decode or load (dropped)."""
        self.weights_swaps = 0
        self._inbox = _Inbox()
        self._control_at = 0.0
        self._last_query = 0.0
        self._subs = [
            session.declare_subscriber(keys.control, self._on_control),
            session.declare_subscriber(keys.weights, self._on_weights),
        ]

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

    def update(self) -> None:
        """Take in the newest control and weights (between steps); ask for weights while
        control says ours are stale."""
        with self._inbox.lock:
            control, weights = self._inbox.control, self._inbox.weights
            self._inbox.control = self._inbox.weights = None
        if control is not None:
            try:
                self.control = decode_control(control)
                self._control_at = time.monotonic()
            except WireError:
                self.malformed += 1
        if weights is not None:
            try:
                meta, blob = decode_weights(weights)
                self._take_weights(meta, blob)
            except WireError:
                self.malformed += 1
            except (SafetensorError, RuntimeError, ValueError, KeyError) as e:
                # A blob that is no state dict of its model: drop it, like bad bytes,
                # rather than crash-loop on the same newest weights.
                self.malformed += 1
                print(f"worker {self.worker_id}: bad weights dropped: {e}", file=sys.stderr)
        c = self.control
        stale = self.model is None or (c is not None and c.weights_version > self.model.version)
        now = time.monotonic()
        if c is not None and stale and now - self._last_query > self.follow.query_every_s:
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

    def learner_alive(self) -> bool:
        """Control arrived within ``control_stale_s``: a learner is there to act for."""
        return (
            self.control is not None
            and time.monotonic() - self._control_at <= self.follow.control_stale_s
        )

    def wait(self, timeout: float) -> None:
        """Sleep until the learner next speaks, or ``timeout`` seconds, then take it in."""
        self._inbox.arrived.clear()
        self.update()
        self._inbox.arrived.wait(timeout)

    def stopped(self) -> bool:
        """The learner said stop."""
        return self.control is not None and self.control.stop
