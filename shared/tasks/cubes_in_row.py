"""cubes-in-row (paper §5.2): arrange three cubes in a row within ten steps.

The paper's cubes were "dumped onto a table and then re-oriented manually so
that each block had a fixed orientation with respect to the robot", so every
cube spawns at yaw 0 on a lattice position, at least ``min_separation`` from
the others (the open jaws then fit around each one). The action lattice has
one orientation (jaws closing along x); its step is the curriculum stage's
(``curricula/cubes.json``: the paper's four stages from 10 cm to 1 cm, shared
by all cube tasks), 1 cm at the default, last stage. Under ``off_lattice``
each cube lies within half a step of a lattice position, turned by up to
``hand_turn`` (set by hand, as in the paper).

The episode succeeds (+1, ends) when, after a step, nothing is held and all
cubes stand level on the table (tilt < 0.2 rad, centre within 5 mm of the
resting height) in a line along x or along y: sorted along that axis, each
neighbour's centre is s - 5 mm .. far further on (s the cube side, far
s + 20 mm, or one lattice step + 10 mm when that is larger: on the 10 cm
stage the nearest lattice place beside a cube is 10 cm away, and a stage must
be solvable on its own lattice), and all centres lie within a 15 mm band
across it. No scene starts solved. Episodes are cut at 10 steps.

The oracle builds the row along y (with the jaws along x, a neighbour along y
is clear of the finger pads; along x it would sit under them): it keeps one
cube as the anchor and fills the slots at multiples of s + 8 mm (or of the
lattice step, when that is larger) from it that lie inside the lattice,
choosing the plan with the fewest moves. A scene with no such plan is
infeasible; reset records it in ``self.feasible`` (none occur at the default
sizes: some anchor always has room on one side).

Under ``objects="unseen"``, ``"varied"`` or ``size_jitter`` (shared.tasks.families,
docs/robustness.md) the cubes are cuboids of differing sizes: s above is then
each neighbouring pair's mean side along the row, and the oracle's slots are
their mean side + 8 mm apart, clear of each other's and any distractor's
footprint.

:class:`CubeTask` is the scene the cube tasks share; ``stack-3`` and
``stack-4`` (``shared.tasks.stack_cubes``) are the same task with another
reward, as in the paper.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.lattice import Action
from shared.tasks.curriculum import Stage, load_stages
from shared.tasks.families import (
    Box,
    jitter_box,
    object_stream,
    unseen_cuboid,
    varied_cuboid,
    widest_grasp,
)
from shared.tasks.sim_task import SimTask, SimTaskConfig

STAGES: tuple[Stage, ...] = load_stages("cubes")

GAP = 0.008
"""Metres the oracle leaves between neighbours in the row."""
SLACK_IN, SLACK_OUT, LATERAL = 0.005, 0.02, 0.015
"""Row tolerances: spacing s - SLACK_IN .. s + SLACK_OUT, lateral band LATERAL."""
LEVEL_TILT = 0.2
"""Radians of tilt beyond which a cube no longer counts as standing level."""
AT_SLOT = 0.006
"""Metres within which the oracle counts a cube as already in its slot."""
STEP_SLACK = 0.01
"""On a coarse stage a row's neighbours are a whole lattice step apart; "next in the
row" then reaches one step plus this, so every stage is solvable on its lattice."""


@dataclass(frozen=True)
class CubeTaskConfig(SimTaskConfig):
    """Cubes at one fixed orientation (paper §5.2)."""

    n_cubes: int = 3
    """Number of cubes."""
    cube: float = 0.04
    """Cube side in metres."""
    min_separation: float = 0.09
    """Least centre distance at spawn: clears the open jaws (85 mm + pads) of neighbours."""
    positions: int = 43
    """Lattice positions per side: a 1 cm step over the 42 cm lattice (the stage sets it)."""
    orientations: int = 1
    """The cubes keep yaw 0, so one jaw orientation (along x) suffices."""
    hand_turn: float = math.radians(10)
    """Under ``off_lattice``, the largest yaw of a cube: set by hand near the fixed one."""


class CubeTask(SimTask):
    """Cubes at yaw 0 on lattice positions; subclasses say what to build."""

    name = "cubes"
    stages = STAGES

    def __init__(self, cfg: CubeTaskConfig) -> None:
        if cfg.n_cubes < 2:
            raise ValueError(f"n_cubes must be at least 2, got {cfg.n_cubes}")
        self.ccfg = self.staged(cfg, cfg.stage)
        self.feasible = True
        self.sizes: dict[int, Box] = {}
        """Body id -> (side along x, side along y, height) of each cube this episode: the
        config's cube, or a cuboid of the varied or the unseen family, times the size
        jitter."""

    def draw_sizes(self, rng: np.random.Generator) -> list[Box]:
        """This episode's cube sizes (``objects`` and ``size_jitter``: shared.tasks.families);
        the nominal cubes without a draw."""
        c = self.ccfg
        widest = widest_grasp(c.gripper.jaws.stroke)
        own = object_stream(rng, c.objects, c.size_jitter)
        sizes: list[Box] = []
        for _ in range(c.n_cubes):
            if c.objects == "unseen":
                box = unseen_cuboid(own)
            elif c.objects == "varied":
                box = varied_cuboid(own)
            else:
                box = (c.cube,) * 3
            sizes.append(jitter_box(own, box, c.size_jitter, widest, box[0]))
        return sizes

    def spawn(self, rng: np.random.Generator) -> None:
        c = self.ccfg
        sizes = self.draw_sizes(rng)
        extents = np.array([s[:2] for s in sizes])
        # Larger objects than the cube need more room for the open jaws beside them.
        separation = c.min_separation + max(0.0, (float(extents.max()) - c.cube) / 2)
        # Off the lattice a pose's split is known only after it is moved.
        free = np.array(
            [
                p
                for p in self.lattice.positions[0]
                if c.off_lattice or self.accepts_pose(float(p[0]), float(p[1]), 0)
            ]
        )
        for _ in range(10_000):
            chosen = free[rng.choice(len(free), size=c.n_cubes, replace=False)]
            poses = [self.spawn_pose(rng, float(x), float(y), 0.0, c.hand_turn) for x, y in chosen]
            xy = np.array([p[:2] for p in poses])
            d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
            if (
                d[np.triu_indices(c.n_cubes, 1)].min() >= separation
                and all(self.accepts_pose(*p) and self.in_lattice_region(p[0], p[1]) for p in poses)
                and not self.solved_at(xy, extents)
            ):
                break
        else:
            raise RuntimeError(f"could not sample a {self.name} scene for this split")
        self.sizes = {}
        for (x, y, yaw), size in zip(poses, sizes, strict=True):
            body = self.scene.add_box((size[0] / 2, size[1] / 2, size[2] / 2), x, y, yaw)
            self.objects.append(body)
            self.sizes[body] = size
            self.initial_poses.append((x, y, yaw))
        self.feasible = self.check_feasible()

    def check_feasible(self) -> bool:
        """Whether the oracle has a plan for the freshly spawned scene."""
        return True

    def solved_at(
        self, centres: NDArray[np.float64], extents: NDArray[np.float64] | None = None
    ) -> bool:
        """Whether cubes standing level at (n, 2) ``centres``, (n, 2) ``extents`` along x and
        y (default: those of the task's cubes, in order), would already be solved."""
        return False

    def extents(self, bodies: list[int] | None = None) -> NDArray[np.float64]:
        """(n, 2) sides along x and y of ``bodies`` (default: the task's cubes, in order)."""
        chosen = self.objects if bodies is None else bodies
        return np.array([self.outline(b)[1] for b in chosen]).reshape(len(chosen), 2)

    def outline(self, body: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """A body's (x, y) centre and (x, y) sides seen from above: a cube's own, any other
        body's (a distractor's) axis-aligned bounding box."""
        if body in self.sizes:
            return self.xy(body), np.array(self.sizes[body][:2])
        lo, hi = (np.array(v[:2], dtype=np.float64) for v in self.scene.client.getAABB(body))
        return (lo + hi) / 2, hi - lo

    @property
    def largest(self) -> float:
        """The largest side along x or y of this episode's cubes."""
        return max(max(s[:2]) for s in self.sizes.values())

    # -- ground truth ---------------------------------------------------------------

    def xy(self, body: int) -> NDArray[np.float64]:
        return self.scene.pose(body)[0][:2]

    def on_table(self, body: int) -> bool:
        """Standing level on the table (not stacked, not tipped)."""
        z = self.scene.pose(body)[0][2]
        return abs(z - self.sizes[body][2] / 2) < 0.005 and self.scene.tilt(body) < LEVEL_TILT

    def place_clear(
        self,
        target: NDArray[np.float64],
        others: list[NDArray[np.float64]],
        size: NDArray[np.float64] | None = None,
        sizes: NDArray[np.float64] | None = None,
    ) -> bool:
        """No cube centred at ``others`` overlaps one at ``target`` or lies under the open jaws.

        ``size`` is the (x, y) sides of the cube placed at ``target`` and ``sizes`` the
        (n, 2) sides of ``others``; without them every cube is taken as large as the
        largest (at the nominal sizes both are the cube side).
        """
        n = len(others)
        big = np.full(2, self.largest)
        a = big if size is None else np.asarray(size)
        sides = np.broadcast_to(big, (n, 2)) if sizes is None else np.asarray(sizes)
        jaws = self.cfg.gripper.jaws
        for p, b in zip(others, sides, strict=True):
            dx, dy = np.abs(p - target)
            touch = (a + b) / 2 + 0.005
            # Along x, the jaw axis: the open fingers reach span / 2 from the target.
            under_jaws = dx < jaws.span / 2 + b[0] / 2 and dy < jaws.pad_width / 2 + b[1] / 2
            if (dx < touch[0] and dy < touch[1]) or under_jaws:
                return False
        return True

    def pick_action(self, body: int) -> Action:
        x, y = self.xy(body)
        return Action("pick", float(x), float(y), 0.0)


def in_row(
    centres: NDArray[np.float64],
    side: float | NDArray[np.float64],
    reach: float = 0.0,
) -> bool:
    """Whether (n, 2) cube centres form one row along x or y (module docstring).

    ``side`` is the cube side, or the (n, 2) sides along x and y of each cube; two
    neighbours of sides a and b along the row are (a + b) / 2 - 5 mm .. far apart, far
    (a + b) / 2 + 20 mm or ``reach`` when that is larger.
    """
    sides = np.broadcast_to(np.asarray(side, dtype=np.float64), centres.shape)
    for axis in (0, 1):
        order = np.argsort(centres[:, axis])
        steps = np.diff(centres[order, axis])
        along = sides[order, axis]
        pair = (along[1:] + along[:-1]) / 2
        far = np.maximum(pair + SLACK_OUT, reach)
        spread = np.ptp(centres[:, 1 - axis])
        if spread < LATERAL and np.all(steps >= pair - SLACK_IN) and np.all(steps <= far):
            return True
    return False


Move = tuple[int, NDArray[np.float64]]
"""A cube and the slot it goes to."""


class CubesInRow(CubeTask):
    """Three (``n_cubes``) cubes to be lined up."""

    name = "cubes-in-row"

    def solved_at(
        self, centres: NDArray[np.float64], extents: NDArray[np.float64] | None = None
    ) -> bool:
        sides = self.extents() if extents is None else extents
        return in_row(centres, sides, self.lattice_step + STEP_SLACK)

    def reward(self) -> tuple[float, bool]:
        solved = (
            self.held is None
            and all(self.on_table(b) for b in self.objects)
            and self.solved_at(np.array([self.xy(b) for b in self.objects]))
        )
        return (1.0, True) if solved else (0.0, False)

    # -- oracle ---------------------------------------------------------------------

    def _order(self, moves: list[Move]) -> list[Move] | None:
        """The moves in an order where each slot is free when its turn comes, or None;
        distractors stay where they are and block the slots they cover."""
        where = {b: self.outline(b)[0] for b in self.bodies if b != self.held}
        done: list[Move] = []
        todo = list(moves)
        while todo:
            for m in todo:
                body, slot = m
                rest = [b for b in where if b != body]
                others = [where[b] for b in rest]
                if self.place_clear(slot, others, self.extents([body])[0], self.extents(rest)):
                    done.append(m)
                    todo.remove(m)
                    where[body] = slot
                    break
            else:
                return None
        return done

    def plans(self) -> list[list[Move]]:
        """Every ordered plan that completes a row along y, fewest moves first."""
        c = self.ccfg
        reach = c.workspace.size / 2 - c.lattice_margin
        found: list[tuple[tuple[int, float], list[Move]]] = []
        for anchor in self.objects:
            if anchor == self.held or not self.on_table(anchor):
                continue
            base = self.xy(anchor)
            others = [b for b in self.objects if b != anchor]
            for j, perm in itertools.product(range(c.n_cubes), itertools.permutations(others)):
                slots = self.row_slots(base, [*perm[:j], anchor, *perm[j:]], j)
                if any(abs(s[1]) > reach + 1e-9 for s in slots):
                    continue
                moves = [
                    (b, s)
                    for b, s in zip(perm, slots, strict=True)
                    if b == self.held
                    or not self.on_table(b)
                    or np.abs(self.xy(b) - s).max() > AT_SLOT
                ]
                order = self._order(moves)
                if not order:
                    continue
                if self.held is not None and order[0][0] != self.held:
                    continue
                travel = sum(
                    float(np.linalg.norm(self.xy(b) - s)) for b, s in order if b != self.held
                )
                found.append(((len(order), travel), order))
        found.sort(key=lambda f: f[0])
        return [plan for _, plan in found]

    def row_slots(
        self, base: NDArray[np.float64], row: list[int], j: int
    ) -> list[NDArray[np.float64]]:
        """Centres along y of the cubes ``row`` (in order) but the ``j``-th, which stays at
        ``base``: neighbours their mean side + GAP apart, or a lattice step when larger."""
        sides = [self.sizes[b][1] for b in row]
        offsets = [0.0]
        for a, b in itertools.pairwise(sides):
            offsets.append(offsets[-1] + max((a + b) / 2 + GAP, self.lattice_step))
        slots = [base + (o - offsets[j]) * np.array([0.0, 1.0]) for o in offsets]
        del slots[j]
        return slots

    def check_feasible(self) -> bool:
        return bool(self.plans())

    def oracle(self) -> Action:
        if self.held in self.distractors:
            return self.put_down()
        plans = self.plans()
        if plans:
            body, slot = plans[0][0]
            if self.held is None:
                return self.pick_action(body)
            return Action("place", float(slot[0]), float(slot[1]), 0.0)
        return self.make_room()

    def make_room(self) -> Action:
        """No plan: carry the outermost cube to the free lattice position nearest the centre
        (clear of the other cubes and of any distractor)."""
        if self.held is None:
            body = max(self.objects, key=lambda b: float(np.abs(self.xy(b)).max()))
            return self.pick_action(body)
        rest = [b for b in self.bodies if b != self.held]
        others, sides = [self.outline(b)[0] for b in rest], self.extents(rest)
        size = self.extents([self.held])[0]
        for p in sorted(self.lattice.positions[0], key=lambda p: float(np.abs(p).max())):
            if self.place_clear(p, others, size, sides):
                return Action("place", float(p[0]), float(p[1]), 0.0)
        return Action("place", 0.0, 0.0, 0.0)


def make(**options: object) -> CubesInRow:
    """cubes-in-row with :class:`CubeTaskConfig` overrides (e.g. ``split="pose-test"``)."""
    return CubesInRow(CubeTaskConfig(**options))  # type: ignore[arg-type]
