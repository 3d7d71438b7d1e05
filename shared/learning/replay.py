"""Transitions as columns, and uniform experience replay of them.

States are stored as images plus abstract state, so both the flat and the
deictic Q-functions can read them (paper §3.3: "we store the underlying
transition ... in the standard way"). :class:`Transitions` is the one record
of a transition: the fields are named here only, and the same columns travel
from an episode (:meth:`Transitions.of_steps`) through the wire
(``shared.wire``) into replay and out of it as a training batch.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, fields
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from shared.episode import Step


@dataclass(frozen=True, eq=False)
class Transitions:
    """N steps (s, a, r, s', terminated), each field a column with N rows."""

    image: NDArray[np.float32]
    """(N, H, W) heightmaps I_t in metres."""
    hand: NDArray[np.float32]
    """(N,) gripper state theta_t."""
    held: NDArray[np.float32] | None
    """(N, S, S) held-object patches of f_2(s_t) (k = 2), else None."""
    action: NDArray[np.int64]
    """(N,) lattice indices of a_t."""
    reward: NDArray[np.float32]
    """(N,) r_t."""
    next_image: NDArray[np.float32]
    """(N, H, W) I_{t+1}."""
    next_hand: NDArray[np.float32]
    """(N,) theta_{t+1}."""
    next_held: NDArray[np.float32] | None
    """(N, S, S) held patches of f_2(s_{t+1}) (k = 2), else None."""
    terminated: NDArray[np.float32]
    """(N,) 1.0 where s_{t+1} is terminal (no bootstrapping past it)."""
    offset: NDArray[np.float32] = None  # type: ignore[assignment]  # zeros, post_init
    """(N, 3) where a_t was executed from its lattice pose, (dx, dy, dtheta) in metres and
    radians (``shared.episode.Decision.offset``); Q' is learned at that pose. Left out
    (None): zeros, every row at its lattice pose."""

    OPTIONAL = ("held", "next_held")
    """Columns present together, only when k = 2."""
    DEFAULTED = ("offset",)
    """Columns a record may leave out, read as zeros: records made before executed
    offsets were kept (every action at its lattice pose) stay readable."""

    def __post_init__(self) -> None:
        n = int(self.action.shape[0])
        if self.offset is None:
            object.__setattr__(self, "offset", np.zeros((n, 3), np.float32))
        elif self.offset.shape != (n, 3):
            raise ValueError(f"offset must be ({n}, 3), got {self.offset.shape}")

    @classmethod
    def columns(cls, held: bool) -> tuple[str, ...]:
        """The column names a k = 1 (``held`` False) or k = 2 record has."""
        return tuple(f.name for f in fields(cls) if held or f.name not in cls.OPTIONAL)

    def __len__(self) -> int:
        return int(self.action.shape[0])

    def arrays(self) -> dict[str, NDArray[Any]]:
        """The columns by name (the optional ones only when present)."""
        out = {f.name: getattr(self, f.name) for f in fields(self)}
        return {k: v for k, v in out.items() if v is not None}

    @classmethod
    def from_arrays(cls, arrays: Mapping[str, NDArray[Any]]) -> Transitions:
        """Columns by name, as :meth:`arrays` gives them; ValueError when they disagree."""
        held = all(k in arrays for k in cls.OPTIONAL)
        want = set(cls.columns(held))
        got = set(arrays) & {f.name for f in fields(cls)}
        if got | (want & set(cls.DEFAULTED)) != want:
            raise ValueError(f"transition columns {sorted(got)} are not {sorted(want)}")
        want &= got
        n = arrays["action"].shape[:1]
        if any(arrays[k].shape[:1] != n for k in want):
            raise ValueError("transition columns do not all have the same number of rows")
        for a, b in (("image", "next_image"), ("held", "next_held")):
            if a in want and (arrays[a].ndim != 3 or arrays[a].shape != arrays[b].shape):
                raise ValueError(f"{a} and {b} must both be (N, rows, cols)")
        kinds = {"action": np.int64}
        cols: dict[str, Any] = {
            f.name: (
                None
                if f.name not in want
                else np.asarray(arrays[f.name], dtype=kinds.get(f.name, np.float32))
            )
            for f in fields(cls)
        }
        return cls(**cols)

    @classmethod
    def concat(cls, parts: Sequence[Transitions]) -> Transitions:
        """The rows of ``parts``, in order (all k = 1 or all k = 2)."""
        cols: dict[str, Any] = {}
        for f in fields(cls):
            values = [getattr(p, f.name) for p in parts]
            cols[f.name] = None if values[0] is None else np.concatenate(values)
        return cls(**cols)

    @classmethod
    def of_steps(cls, steps: Sequence[Step]) -> Transitions:
        """The transitions of episode steps (``shared.episode.Step``)."""
        held = bool(steps) and steps[0].state.held is not None

        def col(get: Any, dtype: Any) -> NDArray[Any]:
            return np.asarray([get(s) for s in steps], dtype=dtype)

        return cls(
            image=col(lambda s: s.observation.heightmap.data, np.float32),
            hand=col(lambda s: s.state.hand, np.float32),
            held=col(lambda s: s.state.held, np.float32) if held else None,
            action=col(lambda s: s.decision.index, np.int64),
            reward=col(lambda s: s.result.reward, np.float32),
            next_image=col(lambda s: s.result.observation.heightmap.data, np.float32),
            next_hand=col(lambda s: s.next_state.hand, np.float32),
            next_held=col(lambda s: s.next_state.held, np.float32) if held else None,
            terminated=col(lambda s: s.result.terminated, np.float32),
            offset=col(lambda s: s.decision.offset, np.float32).reshape(-1, 3),
        )


class Sample(NamedTuple):
    """A training batch: the transitions, where they sit in replay, and their loss weights."""

    batch: Transitions
    slots: NDArray[np.int64]
    """Where each row sits in the buffer (for new priorities)."""
    weight: NDArray[np.float32] | None
    """Importance-sampling weights (prioritized replay); None for uniform sampling."""


MAP_PRECISIONS = {"float32": np.float32, "float16": np.float16}
"""How a replay may store its heightmaps and held patches (``ReplayBuffer.maps``)."""


class ReplayBuffer:
    """A fixed-capacity ring of transition columns; the oldest row is overwritten first.

    Heightmaps and held patches are stored at ``maps`` precision: ``float16`` keeps
    a height to 1 part in 2,048 (0.03 mm at 5 cm, 0.12 mm at 20 cm, far below a 3 mm
    pixel) in half the bytes; :meth:`gather` hands them out as float32 again.
    """

    def __init__(
        self,
        capacity: int,
        image_shape: tuple[int, int],
        held_shape: tuple[int, int] | None,
        maps: str = "float32",
    ) -> None:
        if capacity < 1:
            raise ValueError(f"replay capacity must be >= 1, got {capacity}")
        if maps not in MAP_PRECISIONS:
            raise ValueError(f"replay maps must be one of {sorted(MAP_PRECISIONS)}, got {maps!r}")
        self.capacity = capacity
        self.held = held_shape is not None
        self.maps = maps
        shapes: dict[str, tuple[int, ...]] = {"image": image_shape, "next_image": image_shape}
        if held_shape is not None:
            shapes |= {"held": held_shape, "next_held": held_shape}
        maps_of = set(shapes)  # the heightmaps and held patches, at ``maps`` precision
        shapes["offset"] = (3,)

        def dtype(name: str) -> Any:
            if name == "action":
                return np.int64
            return MAP_PRECISIONS[maps] if name in maps_of else np.float32

        self._cols: dict[str, NDArray[Any]] = {
            name: np.zeros((capacity, *shapes.get(name, ())), dtype(name))
            for name in Transitions.columns(self.held)
        }
        self._next = 0
        self._size = 0

    def __len__(self) -> int:
        return self._size

    @property
    def row_nbytes(self) -> int:
        """Bytes one stored transition takes (what a saved state costs per row)."""
        return sum(col[0].nbytes for col in self._cols.values())

    def _order(self, max_rows: int | None) -> NDArray[np.int64]:
        """Slots of the stored rows, oldest first; only the newest ``max_rows`` of them."""
        start = self._next if self._size == self.capacity else 0
        order = (start + np.arange(self._size)) % self.capacity
        return order if max_rows is None else order[max(self._size - max_rows, 0) :]

    def state_dict(self, max_rows: int | None = None) -> dict[str, NDArray[Any]]:
        """The stored rows, oldest first, as column arrays (copies; the newest ``max_rows``
        of them when given). :meth:`load_state_dict` takes them back, into a buffer of
        any capacity."""
        order = self._order(max_rows)
        return {name: col[order] for name, col in self._cols.items()}

    def load_state_dict(self, state: Mapping[str, NDArray[Any]]) -> None:
        """Replace the contents with rows :meth:`state_dict` gave (ValueError if they do
        not fit this buffer's columns and shapes)."""
        # The newest rows that fit, in slots 0, 1, ...: a smaller buffer keeps the newest.
        cols = {name: state[name][-self.capacity :] for name in self._cols if name in state}
        if set(cols) | set(Transitions.DEFAULTED) != set(self._cols):
            raise ValueError(f"replay state columns {sorted(state)} are not {sorted(self._cols)}")
        for name, col in self._cols.items():
            if name in cols and cols[name].shape[1:] != col.shape[1:]:
                raise ValueError(
                    f"replay state {name}: rows {cols[name].shape[1:]}, want {col.shape[1:]}"
                )
        self._next = self._size = 0
        self._store(Transitions.from_arrays(cols))

    def add(self, t: Transitions, priority: NDArray[np.floating] | None = None) -> None:
        """Store the rows of ``t``. ``priority`` is for prioritized replay and ignored here."""
        self._store(t)

    def _store(self, t: Transitions) -> NDArray[np.int64]:
        """Write the rows of ``t`` into the ring; returns the slots they took."""
        if (t.held is not None) != self.held:
            raise ValueError(
                "this buffer stores held patches (k = 2); got None"
                if self.held
                else "this buffer stores no held patches (k = 1)"
            )
        n = len(t)
        slots = (self._next + np.arange(n)) % self.capacity
        arrays = t.arrays()
        for name, col in self._cols.items():
            col[slots] = arrays[name]
        self._next = int((self._next + n) % self.capacity)
        self._size = min(self._size + n, self.capacity)
        return slots

    def sample(self, batch_size: int, rng: np.random.Generator) -> Sample:
        """A uniform batch."""
        if self._size == 0:
            raise ValueError("cannot sample from an empty replay buffer")
        index = rng.integers(0, self._size, size=batch_size)
        return Sample(self.gather(index), index, None)

    def update_priorities(self, index: NDArray[np.int64], td_error: NDArray[np.floating]) -> None:
        """New TD errors of sampled rows (used by prioritized replay; nothing here)."""
        return None

    def gather(self, idx: NDArray[np.int64]) -> Transitions:
        """The transitions stored at ``idx``."""
        cols: dict[str, Any] = {
            name: col[idx].astype(np.float32) if col.dtype == np.float16 else col[idx]
            for name, col in self._cols.items()
        }
        every: dict[str, Any] = {f.name: cols.get(f.name) for f in fields(Transitions)}
        return Transitions(**every)
