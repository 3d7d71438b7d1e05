"""Distractors: clutter on the table that belongs to no task (issue 27, docs/robustness.md).

A real table holds other things besides the task's objects. A distractor here is
a real pybullet body, not a picture: the gripper can grasp it, carry it, push it
and knock it over, and every heightmap (the fast path, the stitched path, the
raster and the TinyRenderer renderers) sees it as it sees a task object, because
it is made of the same primitives (``Scene.add_box``, ``add_cylinder``,
``add_compound``).

The family (:class:`DistractorFamily`) has four kinds, each drawn per episode:

- ``block``: a box, short side 20-45 mm, long side 1-2.2 times that, 20-50 mm tall;
- ``cylinder``: upright, radius 12-28 mm, 20-60 mm tall (tall thin ones tip over);
- ``plate``: a low flat box, short side 30-60 mm, 1-1.6 times as long, 15-20 mm tall;
- ``ell``: an L of two boxes, arms 20-30 mm wide and 45-80 mm long, 20-40 mm tall.

Every kind fits the 85 mm jaws across some pair of faces (its short side, its
diameter or an arm) and weighs 20-120 g, so a grasp lifts it. Every kind stands
at least 15 mm tall, so whatever rests on a distractor stands well above the
table: a cube on one is neither on the table nor a level in a tower. Sizes lie on
a 2.5 mm grid, so the scene's cache of shapes (pybullet never frees one) stays
bounded however many episodes run.

:func:`place_distractors` draws them from the episode's generator after the
task has spawned, at uniformly drawn free spots: inside the workspace, clear of
every task object's footprint by ``gap`` and of each other by ``spacing``, not
on the lattice. A distractor with no free spot after ``tries`` draws is left out,
so a crowded table gets fewer and the call never hangs.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from shared.sim.scene import Part, Scene

KINDS = ("block", "cylinder", "plate", "ell")
"""The distractor shapes."""

Range = tuple[float, float]


@dataclass(frozen=True)
class DistractorFamily:
    """The shapes and sizes distractors are drawn from, and where they may go (metres, kg)."""

    kinds: tuple[str, ...] = KINDS
    """Kinds drawn from, uniformly."""
    block_short: Range = (0.02, 0.045)
    """Short side of a block (fits the 85 mm jaws)."""
    block_aspect: Range = (1.0, 2.2)
    """Long side over short side of a block."""
    block_height: Range = (0.02, 0.05)
    cylinder_radius: Range = (0.012, 0.028)
    cylinder_height: Range = (0.02, 0.06)
    plate_short: Range = (0.03, 0.06)
    """Short side of a plate."""
    plate_aspect: Range = (1.0, 1.6)
    plate_height: Range = (0.015, 0.02)
    """Low, but never under 15 mm: what rests on a plate is not on the table."""
    ell_width: Range = (0.02, 0.03)
    """Width of each arm of an ell (the jaws close across an arm)."""
    ell_length: Range = (0.045, 0.08)
    """Outer length of each arm of an ell."""
    ell_height: Range = (0.02, 0.04)
    mass: Range = (0.02, 0.12)
    friction: Range = (0.6, 1.0)
    grid: float = 0.0025
    """Sizes are rounded to this step (a bounded set of shapes per scene)."""
    gap: float = 0.02
    """Least gap between a distractor and any task object's footprint (its AABB)."""
    spacing: float = 0.01
    """Least gap between two distractors."""
    edge: float = 0.01
    """Least gap between a distractor and the workspace edge."""
    tries: int = 200
    """Spots drawn for one distractor before it is left out."""

    def __post_init__(self) -> None:
        unknown = set(self.kinds) - set(KINDS)
        if not self.kinds or unknown:
            raise ValueError(f"distractor kinds must be some of {KINDS}, got {self.kinds}")


DISTRACTORS = DistractorFamily()
"""The family every simulated task draws from (``SimTaskConfig.distractors``)."""


class DistractorShape(NamedTuple):
    """One drawn distractor: its kind and size."""

    kind: str
    size: tuple[float, float, float]
    """(x extent, y extent, height) of its footprint's box; a cylinder's x is its diameter."""
    arm: float
    """Width of an ell's arms (0 for the other kinds)."""
    mass: float
    friction: float
    color: tuple[float, float, float, float]

    def parts(self) -> list[Part]:
        """An ell's two boxes, in a frame at its centroid (the body's origin)."""
        sx, sy, h = self.size
        w = self.arm
        a1, c1 = sx * w, np.array([sx / 2, w / 2])
        a2, c2 = (sy - w) * w, np.array([w / 2, (w + sy) / 2])
        centroid = (a1 * c1 + a2 * c2) / (a1 + a2)
        p1, p2 = c1 - centroid, c2 - centroid
        return [
            Part((sx / 2, w / 2, h / 2), (float(p1[0]), float(p1[1]), 0.0)),
            Part((w / 2, (sy - w) / 2, h / 2), (float(p2[0]), float(p2[1]), 0.0)),
        ]

    @property
    def radius(self) -> float:
        """Radius of the circle about the body's origin that holds its footprint."""
        if self.kind == "cylinder":
            return self.size[0] / 2
        if self.kind == "ell":  # the origin is the ell's centroid, not its box's centre
            return max(
                math.hypot(
                    abs(p.position[0]) + p.half_extents[0], abs(p.position[1]) + p.half_extents[1]
                )
                for p in self.parts()
            )
        return math.hypot(self.size[0], self.size[1]) / 2


def draw_shape(rng: np.random.Generator, family: DistractorFamily = DISTRACTORS) -> DistractorShape:
    """A distractor's kind, size, mass, friction and colour, drawn from ``family``."""
    f = family

    def size(r: Range, scale: float = 1.0) -> float:
        v = float(rng.uniform(*r)) * scale
        return max(f.grid, round(v / f.grid) * f.grid)

    kind = f.kinds[int(rng.integers(len(f.kinds)))]
    arm = 0.0
    if kind == "block":
        short = size(f.block_short)
        dims = (short, size(f.block_aspect, short), size(f.block_height))
    elif kind == "cylinder":
        d = 2 * size(f.cylinder_radius)
        dims = (d, d, size(f.cylinder_height))
    elif kind == "plate":
        short = size(f.plate_short)
        dims = (short, size(f.plate_aspect, short), size(f.plate_height))
    else:
        dims = (size(f.ell_length), size(f.ell_length), size(f.ell_height))
        arm = size(f.ell_width)
    r, g, b = (float(c) for c in rng.uniform(0.2, 0.9, 3))
    return DistractorShape(
        kind,
        dims,
        arm,
        float(rng.uniform(*f.mass)),
        float(rng.uniform(*f.friction)),
        (r, g, b, 1.0),
    )


def add_distractor(
    scene: Scene,
    shape: DistractorShape,
    x: float,
    y: float,
    yaw: float,
) -> int:
    """The distractor's body, resting on the table at (x, y) and ``yaw``."""
    sx, sy, h = shape.size
    if shape.kind == "cylinder":
        body = scene.add_cylinder(sx / 2, h, x, y, shape.mass, shape.color, friction=shape.friction)
    elif shape.kind == "ell":
        body = scene.add_compound(
            shape.parts(),
            x,
            y,
            h / 2,
            yaw,
            shape.mass,
            shape.color,
            friction=shape.friction,
        )
    else:
        body = scene.add_box(
            (sx / 2, sy / 2, h / 2), x, y, yaw, shape.mass, shape.color, friction=shape.friction
        )
    return body


def _footprints(scene: Scene, bodies: Sequence[int]) -> list[tuple[float, float, float, float]]:
    """(x min, y min, x max, y max) of each body's AABB."""
    out = []
    for b in bodies:
        lo, hi = scene.client.getAABB(b)
        out.append((lo[0], lo[1], hi[0], hi[1]))
    return out


def _rect_distance(x: float, y: float, rect: tuple[float, float, float, float]) -> float:
    """Distance from (x, y) to an axis-aligned rectangle (0 inside it)."""
    dx = max(rect[0] - x, 0.0, x - rect[2])
    dy = max(rect[1] - y, 0.0, y - rect[3])
    return math.hypot(dx, dy)


def place_distractors(
    scene: Scene,
    rng: np.random.Generator,
    n: int,
    occupied: Sequence[int],
    family: DistractorFamily = DISTRACTORS,
) -> list[int]:
    """Up to ``n`` distractors at free spots of the scene's workspace (module docstring).

    Each is drawn (:func:`draw_shape`), then given up to ``family.tries`` uniformly drawn
    spots clear of the ``occupied`` bodies' footprints and of the distractors before it;
    one that finds none is left out. Returns the bodies made, in order.
    """
    f = family
    taken = _footprints(scene, occupied)
    placed: list[tuple[float, float, float]] = []  # (x, y, radius)
    bodies: list[int] = []
    half = scene.ws.size / 2
    for _ in range(n):
        shape = draw_shape(rng, f)
        r = shape.radius
        room = half - f.edge - r
        spot = None
        for _ in range(f.tries):
            x, y = (float(v) for v in rng.uniform(-room, room, 2))
            yaw = float(rng.uniform(0.0, math.pi))
            if any(_rect_distance(x, y, t) < r + f.gap for t in taken):
                continue
            if any(math.hypot(x - px, y - py) < r + pr + f.spacing for px, py, pr in placed):
                continue
            spot = (x, y, yaw)
            break
        if spot is None:
            continue
        bodies.append(add_distractor(scene, shape, *spot))
        placed.append((spot[0], spot[1], r))
    return bodies
