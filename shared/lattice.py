"""SE(2) action lattices: positions x orientations x effectors, and index <-> pose.

An action index decomposes as ``index = (effector * n_orientations + orientation)
* n_positions + position``. Each orientation may carry its own set of positions
(the SE(2)-scale issue rotates the lattice per orientation), so positions are
stored as an (n_orientations, n_positions, 2) array of workspace (x, y) metres.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from shared.geometry import wrap_angle

EFFECTORS: tuple[str, ...] = ("pick", "place")
"""The effector motions a_e, in index order."""


class Action(NamedTuple):
    """A move-effect action: effector at workspace pose (x, y, theta)."""

    effector: str
    x: float
    y: float
    theta: float
    z: float | None = None
    """Height (m) at which to close or open. None: whoever executes the action derives it
    from the heightmap under the gripper's footprint (shared.footprint), as the simulated
    tasks do; the policy server fills it in for the robot client."""


Offset = tuple[float, float, float]
"""(dx, dy, dtheta): where an executed pose lies from the lattice pose of its action index,
in workspace metres and radians."""
ON_LATTICE: Offset = (0.0, 0.0, 0.0)
"""The offset of an action executed at its lattice pose."""


class LatticeIndex(NamedTuple):
    """The three coordinates of one lattice action."""

    effector: int
    orientation: int
    position: int


@dataclass(frozen=True, eq=False)
class Lattice:
    """The finite set of actions a policy scores."""

    positions: NDArray[np.float64]
    """(n_orientations, n_positions, 2) workspace (x, y) in metres."""
    thetas: NDArray[np.float64]
    """(n_orientations,) jaw angles in radians."""
    effectors: tuple[str, ...] = EFFECTORS

    def __post_init__(self) -> None:
        pos = np.asarray(self.positions, dtype=np.float64)
        th = np.asarray(self.thetas, dtype=np.float64).reshape(-1)
        if pos.ndim != 3 or pos.shape[2] != 2 or pos.shape[0] != th.shape[0]:
            raise ValueError(
                "positions must be (n_orientations, n_positions, 2) matching thetas, "
                f"got {pos.shape} for {th.shape[0]} orientations"
            )
        if pos.shape[1] == 0 or not self.effectors:
            raise ValueError("a lattice needs at least one position and one effector")
        unknown = set(self.effectors) - set(EFFECTORS)
        if unknown:
            raise ValueError(f"unknown effectors {sorted(unknown)}; known: {EFFECTORS}")
        object.__setattr__(self, "positions", pos)
        object.__setattr__(self, "thetas", th)

    @property
    def n_orientations(self) -> int:
        return int(self.thetas.shape[0])

    @property
    def n_positions(self) -> int:
        return int(self.positions.shape[1])

    @property
    def n_poses(self) -> int:
        """Positions x orientations: the number of distinct crops."""
        return self.n_orientations * self.n_positions

    @property
    def size(self) -> int:
        """Total number of actions."""
        return len(self.effectors) * self.n_poses

    @property
    def step(self) -> float:
        """Distance between neighbouring positions of one orientation's grid (0 with one
        position): the nearest other position to the first."""
        pos = self.positions[0]
        d = np.linalg.norm(pos[1:] - pos[0], axis=1)
        d = d[d > 1e-12]
        return float(d.min()) if d.size else 0.0

    @property
    def half_cell(self) -> tuple[float, float]:
        """(half a position step, half an orientation step): how far a pose can lie from
        its nearest lattice pose, in metres and radians."""
        return self.step / 2, math.pi / self.n_orientations / 2

    @classmethod
    def grid(
        cls,
        rows: int,
        cols: int,
        step: float,
        n_orientations: int = 1,
        center: tuple[float, float] = (0.0, 0.0),
        angle_range: float = math.pi,
        effectors: tuple[str, ...] = EFFECTORS,
    ) -> Lattice:
        """A rows x cols grid of spacing ``step`` centred on ``center``.

        Positions run row-major from the far edge (+y) to the near edge, left to
        right, matching heightmap rows and columns. Orientations are
        ``k * angle_range / n_orientations``, so the default spans [0, pi).
        """
        if rows < 1 or cols < 1 or n_orientations < 1 or not step > 0:
            raise ValueError("grid lattice needs rows, cols, n_orientations >= 1, step > 0")
        r = np.arange(rows, dtype=np.float64)
        c = np.arange(cols, dtype=np.float64)
        xs = center[0] + (c - (cols - 1) / 2.0) * step
        ys = center[1] - (r - (rows - 1) / 2.0) * step
        xy = np.stack(np.meshgrid(xs, ys, indexing="xy"), axis=-1).reshape(-1, 2)
        thetas = np.arange(n_orientations, dtype=np.float64) * angle_range / n_orientations
        positions = np.broadcast_to(xy, (n_orientations, *xy.shape)).copy()
        return cls(positions=positions, thetas=thetas, effectors=effectors)

    @classmethod
    def rotated_grid(
        cls,
        rows: int,
        cols: int,
        step: float,
        n_orientations: int,
        center: tuple[float, float] = (0.0, 0.0),
        angle_range: float = math.pi,
        effectors: tuple[str, ...] = EFFECTORS,
    ) -> Lattice:
        """A rows x cols grid per orientation, rotated with it about ``center``.

        Orientation theta's positions are center + R(theta) g for the offsets g of
        :meth:`grid`. When the image grid is aligned with each rotated lattice, every
        crop of an orientation is a window of one rotated image, which is what lets
        ``shared.learning.dense`` score all actions with convolutions.
        """
        base = cls.grid(rows, cols, step, 1, (0.0, 0.0), angle_range, effectors)
        thetas = np.arange(n_orientations, dtype=np.float64) * angle_range / n_orientations
        g = base.positions[0]
        c, s = np.cos(thetas)[:, None], np.sin(thetas)[:, None]
        x = center[0] + c * g[None, :, 0] - s * g[None, :, 1]
        y = center[1] + s * g[None, :, 0] + c * g[None, :, 1]
        return cls(positions=np.stack([x, y], axis=-1), thetas=thetas, effectors=effectors)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (checkpoint metadata)."""
        return {
            "positions": self.positions.tolist(),
            "thetas": self.thetas.tolist(),
            "effectors": list(self.effectors),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Lattice:
        return cls(
            positions=np.asarray(d["positions"], dtype=np.float64),
            thetas=np.asarray(d["thetas"], dtype=np.float64),
            effectors=tuple(d["effectors"]),
        )

    def same_as(self, other: Lattice, atol: float = 1e-9) -> bool:
        """True when both lattices hold the same actions in the same order."""
        return (
            self.effectors == other.effectors
            and self.positions.shape == other.positions.shape
            and bool(np.allclose(self.positions, other.positions, atol=atol))
            and bool(np.allclose(self.thetas, other.thetas, atol=atol))
        )


def decompose(lattice: Lattice, index: int) -> LatticeIndex:
    """Split an action index into (effector, orientation, position)."""
    if not 0 <= index < lattice.size:
        raise IndexError(f"action index {index} outside lattice of {lattice.size}")
    e, rest = divmod(int(index), lattice.n_poses)
    o, p = divmod(rest, lattice.n_positions)
    return LatticeIndex(e, o, p)


def compose(lattice: Lattice, li: LatticeIndex) -> int:
    """Inverse of :func:`decompose`."""
    e, o, p = li
    if not (
        0 <= e < len(lattice.effectors)
        and 0 <= o < lattice.n_orientations
        and 0 <= p < lattice.n_positions
    ):
        raise IndexError(f"{li} outside lattice")
    return (e * lattice.n_orientations + o) * lattice.n_positions + p


def index_to_action(lattice: Lattice, index: int) -> Action:
    """The pose and effector of action ``index``."""
    e, o, p = decompose(lattice, index)
    x, y = lattice.positions[o, p]
    return Action(lattice.effectors[e], float(x), float(y), float(lattice.thetas[o]))


def pose_offset(lattice: Lattice, index: int, action: Action) -> Offset:
    """Where ``action`` lies from lattice action ``index``'s pose; the turn is the short
    way modulo pi (the jaws are symmetric), in [-pi / 2, pi / 2)."""
    a = index_to_action(lattice, index)
    turn = wrap_angle(action.theta - a.theta, math.pi)
    return (action.x - a.x, action.y - a.y, turn)


def moved_action(lattice: Lattice, index: int, offset: Offset) -> Action:
    """Lattice action ``index`` moved by ``offset``: the pose it is executed at."""
    a = index_to_action(lattice, index)
    dx, dy, dtheta = offset
    return Action(a.effector, a.x + dx, a.y + dy, a.theta + dtheta)


def relocate(old: Lattice, new: Lattice, index: int, offset: Offset) -> tuple[int, Offset]:
    """Action ``index`` of lattice ``old``, executed at ``offset`` from its pose, as the
    nearest action of lattice ``new`` and the offset from that one's pose: the same
    executed pose, indexed on another lattice (a curriculum stage's)."""
    pose = moved_action(old, index, offset)
    nearest = action_to_index(new, pose, tol=math.inf)
    return nearest, pose_offset(new, nearest, pose)


def _angle_gap(a: float, b: float, period: float) -> float:
    d = (a - b) % period
    return min(d, period - d)


def action_to_index(
    lattice: Lattice, action: Action, tol: float = 1e-6, period: float = math.pi
) -> int:
    """The index of the lattice action nearest ``action``; raises if none within tol.

    Angles compare modulo ``period`` (pi for a symmetric parallel-jaw gripper).
    """
    if action.effector not in lattice.effectors:
        raise ValueError(f"effector {action.effector!r} not in lattice {lattice.effectors}")
    gaps = [_angle_gap(action.theta, float(t), period) for t in lattice.thetas]
    o = int(np.argmin(gaps))
    d = np.hypot(lattice.positions[o, :, 0] - action.x, lattice.positions[o, :, 1] - action.y)
    p = int(np.argmin(d))
    if gaps[o] > tol or d[p] > tol:
        raise ValueError(f"{action} is not on the lattice (tolerance {tol})")
    e = lattice.effectors.index(action.effector)
    return compose(lattice, LatticeIndex(e, o, p))
