"""Dynamic batching of one policy's forward passes (as Triton's dynamic batcher does).

Every /v1/act request scores one state. Requests that arrive while a forward
pass runs queue up, and the next pass scores them together, up to
``max_batch`` states in one batch: under load the server runs one batched pass
where it ran many single ones, and a lone request waits for nobody (no timer:
it is scored at once, in a batch of one).

There is no batching thread: the first request to find no pass running leads,
takes what is queued and runs it; the others wait for their row. A request
whose row the leader did not take (more than ``max_batch`` queued) leads next.
Each answer is its own state's row of the batch: the same actions ranked in the
same order as unbatched, Q equal to within float32 summation order
(``tests/test_server_batching.py``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor

from shared.learning.qmodels import StateBatch


@dataclass
class _Job:
    image: NDArray[np.float32]
    hand: float
    held: NDArray[np.float32] | None
    done: bool = False
    result: Tensor | None = None
    error: BaseException | None = None
    batch: int = 0
    """How many states the pass that scored this one held."""


@dataclass
class BatchStats:
    """What the batcher did, for /metrics."""

    passes: int = 0
    states: int = 0
    largest: int = 0
    lock: threading.Lock = field(default_factory=threading.Lock, repr=False)


class Batcher:
    """Scores single states of one policy, gathering concurrent ones into one pass."""

    def __init__(
        self,
        run: Callable[[StateBatch], Tensor],
        device: torch.device,
        max_batch: int = 8,
        on_pass: Callable[[int], None] | None = None,
    ) -> None:
        """``run`` scores a StateBatch (B rows of every action's Q, on any device);
        ``on_pass`` hears the size of every pass that succeeded (metrics)."""
        if max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {max_batch}")
        self._run = run
        self.device = device
        self.max_batch = max_batch
        self._cv = threading.Condition()
        self._pending: list[_Job] = []
        self._leading = False
        self._on_pass = on_pass
        self.stats = BatchStats()

    def __call__(
        self, image: NDArray[np.float32], hand: float, held: NDArray[np.float32] | None
    ) -> Tensor:
        """(n_actions,) float32 Q of every action of one state, on the CPU."""
        job = _Job(image, hand, held)
        with self._cv:
            self._pending.append(job)
            while not job.done:
                if self._leading:
                    self._cv.wait()
                    continue
                self._leading = True
                batch = self._pending[: self.max_batch]
                del self._pending[: self.max_batch]
                self._cv.release()
                try:
                    self._score(batch)
                finally:
                    self._cv.acquire()
                    self._leading = False
                    self._cv.notify_all()
        if job.error is not None:
            raise job.error
        assert job.result is not None
        return job.result

    def _score(self, batch: list[_Job]) -> None:
        """One forward pass over ``batch``; each job gets its row, or the pass's error."""
        try:
            image = torch.from_numpy(np.stack([j.image for j in batch])).to(self.device)
            hand = torch.tensor([j.hand for j in batch], dtype=torch.float32, device=self.device)
            held = None
            if batch[0].held is not None:
                held = torch.from_numpy(np.stack([j.held for j in batch])).to(self.device)  # type: ignore[misc]
            q = self._run(StateBatch(image, hand, held)).float().cpu()
        except BaseException as e:  # every waiter hears of it, then the leader raises too
            for j in batch:
                j.error, j.done = e, True
            return
        for i, j in enumerate(batch):
            j.result, j.batch, j.done = q[i], len(batch), True
        with self.stats.lock:
            self.stats.passes += 1
            self.stats.states += len(batch)
            self.stats.largest = max(self.stats.largest, len(batch))
        if self._on_pass is not None:
            self._on_pass(len(batch))
