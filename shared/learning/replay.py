"""Uniform experience replay of underlying transitions (s, a, r, s', done).

States are stored as images plus abstract state, so both the flat and the
deictic Q-functions can read them (paper §3.3: "we store the underlying
transition ... in the standard way").
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray


@dataclass(frozen=True, eq=False)
class Transition:
    """One environment step, with abstract states before and after."""

    image: NDArray[np.float32]
    hand: float
    held: NDArray[np.float32] | None
    action: int
    reward: float
    next_image: NDArray[np.float32]
    next_hand: float
    next_held: NDArray[np.float32] | None
    terminated: bool


@dataclass(frozen=True, eq=False)
class TransitionBatch:
    """Stacked transitions, as numpy arrays."""

    image: NDArray[np.float32]
    hand: NDArray[np.float32]
    held: NDArray[np.float32] | None
    action: NDArray[np.int64]
    reward: NDArray[np.float32]
    next_image: NDArray[np.float32]
    next_hand: NDArray[np.float32]
    next_held: NDArray[np.float32] | None
    terminated: NDArray[np.float32]


class ReplayBuffer:
    """A fixed-capacity ring buffer; the oldest transition is overwritten first."""

    def __init__(
        self, capacity: int, image_shape: tuple[int, int], held_shape: tuple[int, int] | None
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._image = np.zeros((capacity, *image_shape), np.float32)
        self._next_image = np.zeros_like(self._image)
        self._held = None if held_shape is None else np.zeros((capacity, *held_shape), np.float32)
        self._next_held = None if self._held is None else np.zeros_like(self._held)
        self._hand = np.zeros(capacity, np.float32)
        self._next_hand = np.zeros(capacity, np.float32)
        self._action = np.zeros(capacity, np.int64)
        self._reward = np.zeros(capacity, np.float32)
        self._terminated = np.zeros(capacity, np.float32)
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    def add(self, t: Transition) -> None:
        i = self._next
        self._image[i] = t.image
        self._next_image[i] = t.next_image
        if self._held is not None and self._next_held is not None:
            if t.held is None or t.next_held is None:
                raise ValueError("this buffer stores held patches (k = 2); got None")
            self._held[i] = t.held
            self._next_held[i] = t.next_held
        self._hand[i] = t.hand
        self._next_hand[i] = t.next_hand
        self._action[i] = t.action
        self._reward[i] = t.reward
        self._terminated[i] = float(t.terminated)
        self._next = (i + 1) % self.capacity
        self._size = min(self._size + 1, self.capacity)

    def sample(self, batch_size: int, rng: np.random.Generator) -> TransitionBatch:
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        return self.gather(rng.integers(0, self._size, size=batch_size))

    def gather(self, idx: NDArray[np.int64]) -> TransitionBatch:
        """The transitions stored at ``idx``."""
        return TransitionBatch(
            image=self._image[idx],
            hand=self._hand[idx],
            held=None if self._held is None else self._held[idx],
            action=self._action[idx],
            reward=self._reward[idx],
            next_image=self._next_image[idx],
            next_hand=self._next_hand[idx],
            next_held=None if self._next_held is None else self._next_held[idx],
            terminated=self._terminated[idx],
        )
