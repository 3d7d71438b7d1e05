"""An actor's link to its learner: control in (``shared.control_link``), and versioned
weights in (Acme's variable client).

Weights arrive with the model's description on ``deictic/<run>/weights``, also
asked for with a query when control says a newer version exists than the one
held (after a restart). The Zenoh callback only keeps the newest raw bytes;
:meth:`LearnerLink.update` decodes them, between steps, so an episode never
stalls on new weights.
"""

from __future__ import annotations

import sys
import threading
import time

import torch
import zenoh
from safetensors import SafetensorError
from safetensors.torch import load as load_safetensors

from shared.control_link import ControlLink, FollowConfig
from shared.learning.spec import Evaluator, evaluator, trainable
from shared.transport import Keys
from shared.wire import WireError
from workers.wire import WeightsMeta, decode_weights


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


class LearnerLink(ControlLink):
    """The newest control and model from the learner, taken in by :meth:`update`."""

    def __init__(
        self,
        session: zenoh.Session,
        keys: Keys,
        follow: FollowConfig,
        device: torch.device,
        worker_id: str,
    ) -> None:
        super().__init__(session, keys, follow)
        self.device = device
        self.worker_id = worker_id
        """Named in the messages this link prints."""
        self.model: ModelCopy | None = None
        self.weights_swaps = 0
        self._weights_raw: bytes | None = None
        self._weights_lock = threading.Lock()
        self._last_query = 0.0
        self._subs.append(session.declare_subscriber(keys.weights, self._on_weights))

    def _on_weights(self, sample: zenoh.Sample) -> None:
        raw = sample.payload.to_bytes()
        with self._weights_lock:
            self._weights_raw = raw
        self.arrived.set()

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._on_weights(reply.ok)

    def update(self) -> None:
        """Take in the newest control and weights (between steps); ask for weights while
        control says ours are stale."""
        super().update()
        with self._weights_lock:
            weights, self._weights_raw = self._weights_raw, None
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
