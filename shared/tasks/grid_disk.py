"""grid-disk (paper §2.2, Figures 2-3): pick one disk and place it beside the other.

Two disks sit on distinct cells of an N x N grid. A pick succeeds only on an
occupied cell with an empty hand; a place only on a free cell with a full hand;
anything else changes nothing. Placing a disk horizontally adjacent to the
other (optionally vertically too) gives +1 and ends the episode; episodes are
cut at 10 steps.

The observation is the grid rendered as a heightmap: each cell is ``cell_px``
pixels wide and a disk is a raised disk stamp, plus the hand bit.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from shared.heightmap import Heightmap, centred_origin
from shared.lattice import Action, Lattice
from shared.profiling import OFF, Sections
from shared.tasks.base import Observation, StepResult, check_finite_action

Cell = tuple[int, int]


@dataclass(frozen=True)
class GridDiskConfig:
    """Parameters of a grid-disk instance."""

    size: int = 5
    """N: the grid is N x N cells."""
    vertical: bool = False
    """Also reward vertical adjacency (the paper rewards horizontal only)."""
    max_steps: int = 10
    """Episode length limit."""
    cell_px: int = 3
    """Pixels per cell side in the rendered heightmap."""
    cell_size: float = 0.05
    """Cell side in metres."""
    disk_height: float = 0.05
    """Height of a disk above the table in metres."""


class GridState(NamedTuple):
    """The full underlying state: disks on the grid and whether one is in the hand."""

    disks: tuple[Cell, ...]
    """Occupied cells, sorted."""
    holding: bool


class Outcome(NamedTuple):
    """Result of the deterministic transition function."""

    state: GridState
    reward: float
    terminated: bool


def adjacent(a: Cell, b: Cell, vertical: bool) -> bool:
    """True if cells a and b are horizontal (or, optionally, vertical) neighbours."""
    dr, dc = abs(a[0] - b[0]), abs(a[1] - b[1])
    return (dr == 0 and dc == 1) or (vertical and dr == 1 and dc == 0)


def transition(state: GridState, effector: str, cell: Cell, vertical: bool) -> Outcome:
    """The deterministic grid-disk dynamics T and reward R."""
    if effector == "pick":
        if not state.holding and cell in state.disks:
            rest = tuple(c for c in state.disks if c != cell)
            return Outcome(GridState(rest, True), 0.0, False)
        return Outcome(state, 0.0, False)
    if effector == "place":
        if state.holding and cell not in state.disks:
            done = any(adjacent(cell, other, vertical) for other in state.disks)
            disks = tuple(sorted((*state.disks, cell)))
            return Outcome(GridState(disks, False), 1.0 if done else 0.0, done)
        return Outcome(state, 0.0, False)
    raise ValueError(f"unknown effector {effector!r}")


def disk_stamp(cell_px: int) -> NDArray[np.bool_]:
    """The pixels of one cell that a disk inscribed in it covers."""
    c = (cell_px - 1) / 2.0
    r = np.arange(cell_px) - c
    return (r[:, None] ** 2 + r[None, :] ** 2) <= (cell_px / 2.0) ** 2


def render(state: GridState, cfg: GridDiskConfig) -> NDArray[np.float32]:
    """The grid image I as a float32 heightmap in metres."""
    px = cfg.cell_px
    img = np.zeros((cfg.size * px, cfg.size * px), dtype=np.float32)
    stamp = disk_stamp(px).astype(np.float32) * cfg.disk_height
    for r, c in state.disks:
        img[r * px : (r + 1) * px, c * px : (c + 1) * px] = stamp
    return img


def all_states(cfg: GridDiskConfig) -> list[GridState]:
    """Every non-terminal state: two disks on the grid, or one on it and one in hand."""
    cells = [(r, c) for r in range(cfg.size) for c in range(cfg.size)]
    two = [GridState((a, b), False) for i, a in enumerate(cells) for b in cells[i + 1 :]]
    one = [GridState((a,), True) for a in cells]
    return two + one


class GridDisk:
    """The grid-disk task (names ``grid-disk-3``, ``grid-disk-4``, ``grid-disk-5``)."""

    def __init__(self, cfg: GridDiskConfig | None = None) -> None:
        self.cfg = cfg or GridDiskConfig()
        if self.cfg.size < 2:
            raise ValueError(f"grid-disk needs N >= 2, got {self.cfg.size}")
        self.name = f"grid-disk-{self.cfg.size}"
        self.max_steps = self.cfg.max_steps
        self.crop_size = 3 * self.cfg.cell_px
        self.pixel_size = self.cfg.cell_size / self.cfg.cell_px
        side = self.cfg.size * self.cfg.cell_px
        self.origin = centred_origin((side, side), self.pixel_size)
        self.lattice = Lattice.grid(self.cfg.size, self.cfg.size, self.cfg.cell_size)
        self._rng = np.random.default_rng()
        self._state = GridState((), False)
        self._steps = 0
        self.sections: Sections = OFF

    @property
    def state(self) -> GridState:
        return self._state

    def set_state(self, state: GridState) -> Observation:
        """Put the task in a given state (tests, tabular checks)."""
        self._state = state
        self._steps = 0
        return self._observe()

    def reset(self, seed: int | None = None) -> Observation:
        if seed is not None:
            self._rng = np.random.default_rng(seed)
        n = self.cfg.size
        flat = self._rng.choice(n * n, size=2, replace=False)
        disks = tuple(sorted((int(i) // n, int(i) % n) for i in flat))
        return self.set_state(GridState(disks, False))

    def cell_of(self, action: Action) -> Cell | None:
        """The grid cell under an action's (x, y), or None outside the grid."""
        half = (self.cfg.size - 1) / 2.0
        col = action.x / self.cfg.cell_size + half
        row = half - action.y / self.cfg.cell_size
        r, c = int(np.floor(row + 0.5)), int(np.floor(col + 0.5))
        if 0 <= r < self.cfg.size and 0 <= c < self.cfg.size:
            return (r, c)
        return None

    def step(self, action: Action) -> StepResult:
        check_finite_action(action)
        self._steps += 1
        cell = self.cell_of(action)
        info: dict[str, object] = {"invalid_action": cell is None}
        if cell is None:
            out = Outcome(self._state, 0.0, False)
        else:
            out = transition(self._state, action.effector, cell, self.cfg.vertical)
        self._state = out.state
        truncated = not out.terminated and self._steps >= self.max_steps
        info["success"] = out.terminated
        return StepResult(self._observe(), out.reward, out.terminated, truncated, info)

    def oracle(self) -> Action:
        s = self._state
        if not s.holding:
            # With N >= 2 every cell has a horizontal neighbour, so after any pick
            # the remaining disk has a free cell beside it.
            return self._action("pick", s.disks[0])
        (other,) = s.disks
        return self._action("place", self._free_neighbours(other)[0])

    def close(self) -> None:
        """Nothing to release: grid-disk holds no external resources."""

    def _free_neighbours(self, cell: Cell) -> list[Cell]:
        r, c = cell
        cand = [(r, c - 1), (r, c + 1)]
        if self.cfg.vertical:
            cand += [(r - 1, c), (r + 1, c)]
        n = self.cfg.size
        return [
            (rr, cc)
            for rr, cc in cand
            if 0 <= rr < n and 0 <= cc < n and (rr, cc) not in self._state.disks
        ]

    def _action(self, effector: str, cell: Cell) -> Action:
        half = (self.cfg.size - 1) / 2.0
        x = (cell[1] - half) * self.cfg.cell_size
        y = (half - cell[0]) * self.cfg.cell_size
        return Action(effector, x, y, 0.0)

    def _observe(self) -> Observation:
        hm = Heightmap(render(self._state, self.cfg), self.pixel_size, self.origin)
        return Observation(heightmap=hm, hand=1.0 if self._state.holding else 0.0)


def make(**options: object) -> GridDisk:
    """Build grid-disk with :class:`GridDiskConfig` overrides (``size`` picks N)."""
    return GridDisk(GridDiskConfig(**options))  # type: ignore[arg-type]
