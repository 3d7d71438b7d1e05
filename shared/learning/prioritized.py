"""Prioritized experience replay (Schaul et al. 2015), proportional variant.

Transition i is sampled with probability p_i^alpha / sum_j p_j^alpha, where
p_i = |TD error| + eps, and its loss is weighted by (N P(i))^-beta normalised
by the largest weight. The paper's deictic runs use alpha = 0.6, beta = 0.4,
eps = 1e-6 (§5.1).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.learning.replay import ReplayBuffer, Sample, Transitions


class SumTree:
    """A binary tree of non-negative leaves whose nodes hold the sums below them."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._size = 1
        while self._size < capacity:
            self._size *= 2
        self._tree = np.zeros(2 * self._size, dtype=np.float64)

    @property
    def total(self) -> float:
        return float(self._tree[1])

    def get(self, index: NDArray[np.int64]) -> NDArray[np.float64]:
        return self._tree[self._size + np.asarray(index)]

    def set(self, index: int, value: float) -> None:
        if not value >= 0:
            raise ValueError(f"priorities must be >= 0, got {value}")
        i = self._size + index
        self._tree[i] = value
        i //= 2
        while i >= 1:
            self._tree[i] = self._tree[2 * i] + self._tree[2 * i + 1]
            i //= 2

    def find(self, mass: float) -> int:
        """The leaf where the running sum of leaves first exceeds ``mass``."""
        i = 1
        while i < self._size:
            left = self._tree[2 * i]
            if mass < left:
                i = 2 * i
            else:
                mass -= left
                i = 2 * i + 1
        return min(i - self._size, self.capacity - 1)


class PrioritizedReplay(ReplayBuffer):
    """A replay ring whose sampling follows stored priorities."""

    def __init__(
        self,
        capacity: int,
        image_shape: tuple[int, int],
        held_shape: tuple[int, int] | None,
        alpha: float = 0.6,
        beta: float = 0.4,
        eps: float = 1e-6,
        maps: str = "float32",
    ) -> None:
        super().__init__(capacity, image_shape, held_shape, maps)
        self.alpha, self.beta, self.eps = alpha, beta, eps
        self._tree = SumTree(capacity)
        self._max_priority = 1.0

    def add(self, t: Transitions, priority: NDArray[np.floating] | None = None) -> None:
        """Store the rows of ``t`` with priorities |priority| + eps (e.g. the actors'
        initial ones); without them, new rows get the largest priority seen so far."""
        slots = self._store(t)
        if priority is not None and len(priority) != len(slots):
            raise ValueError(f"{len(priority)} priorities for {len(slots)} transitions")
        for j, i in enumerate(slots.tolist()):
            p = self._max_priority if priority is None else abs(float(priority[j])) + self.eps
            self._max_priority = max(self._max_priority, p)
            self._tree.set(i, p**self.alpha)

    PRIORITY = "priority"
    """The state's array of tree leaves (p^alpha), beside the columns."""

    def state_dict(self, max_rows: int | None = None) -> dict[str, NDArray[Any]]:
        """The rows and their sampling priorities (leaves p^alpha), oldest first, and the
        largest priority seen (``max_priority``, shape (1,))."""
        order = self._order(max_rows)
        return {
            **super().state_dict(max_rows),
            self.PRIORITY: self._tree.get(order).copy(),
            "max_priority": np.array([self._max_priority]),
        }

    def load_state_dict(self, state: Mapping[str, NDArray[Any]]) -> None:
        """Rows and priorities from :meth:`state_dict`; the sum tree is rebuilt."""
        leaves = np.asarray(state[self.PRIORITY], np.float64)
        if leaves.shape != state["action"].shape[:1] or not np.all(leaves >= 0):
            raise ValueError("replay state priorities do not match its rows")
        super().load_state_dict(state)
        self._tree = SumTree(self.capacity)
        for slot, leaf in enumerate(leaves[-self.capacity :].tolist()):
            self._tree.set(slot, leaf)
        self._max_priority = float(np.asarray(state["max_priority"]).reshape(-1)[0])

    def sample(self, batch_size: int, rng: np.random.Generator) -> Sample:
        """A batch drawn in proportion to priority, with importance-sampling weights."""
        if len(self) == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        total = self._tree.total
        # Stratified: one draw from each of batch_size equal slices of the mass.
        marks = (np.arange(batch_size) + rng.random(batch_size)) * (total / batch_size)
        index = np.array([self._tree.find(float(m)) for m in marks], dtype=np.int64)
        probs = self._tree.get(index) / total
        weight = (len(self) * probs) ** (-self.beta)
        weight /= weight.max()
        return Sample(self.gather(index), index, weight.astype(np.float32))

    def update_priorities(self, index: NDArray[np.int64], td_error: NDArray[np.floating]) -> None:
        """New priorities |td_error| + eps for the transitions at ``index``."""
        for i, e in zip(index.tolist(), np.abs(td_error).tolist(), strict=True):
            p = e + self.eps
            self._max_priority = max(self._max_priority, p)
            self._tree.set(i, p**self.alpha)
