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

    def spawn(self, rng: np.random.Generator) -> None:
        c = self.ccfg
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
                d[np.triu_indices(c.n_cubes, 1)].min() >= c.min_separation
                and all(self.accepts_pose(*p) and self.in_lattice_region(p[0], p[1]) for p in poses)
                and not self.solved_at(xy)
            ):
                break
        else:
            raise RuntimeError(f"could not sample a {self.name} scene for this split")
        half = c.cube / 2
        for x, y, yaw in poses:
            self.objects.append(self.scene.add_box((half, half, half), x, y, yaw))
            self.initial_poses.append((x, y, yaw))
        self.feasible = self.check_feasible()

    def check_feasible(self) -> bool:
        """Whether the oracle has a plan for the freshly spawned scene."""
        return True

    def solved_at(self, centres: NDArray[np.float64]) -> bool:
        """Whether cubes standing level at (n, 2) ``centres`` would already be solved."""
        return False

    # -- ground truth ---------------------------------------------------------------

    def xy(self, body: int) -> NDArray[np.float64]:
        return self.scene.pose(body)[0][:2]

    def on_table(self, body: int) -> bool:
        """Standing level on the table (not stacked, not tipped)."""
        z = self.scene.pose(body)[0][2]
        return abs(z - self.ccfg.cube / 2) < 0.005 and self.scene.tilt(body) < LEVEL_TILT

    def place_clear(self, target: NDArray[np.float64], others: list[NDArray[np.float64]]) -> bool:
        """No cube centred at ``others`` overlaps one at ``target`` or lies under the open jaws."""
        s = self.ccfg.cube
        jaws = self.cfg.gripper.jaws
        jaw = jaws.span / 2 + s / 2  # along x, the jaw axis
        across = jaws.pad_width / 2 + s / 2
        for p in others:
            dx, dy = np.abs(p - target)
            if (dx < s + 0.005 and dy < s + 0.005) or (dx < jaw and dy < across):
                return False
        return True

    def pick_action(self, body: int) -> Action:
        x, y = self.xy(body)
        return Action("pick", float(x), float(y), 0.0)


def in_row(centres: NDArray[np.float64], side: float, far: float | None = None) -> bool:
    """Whether (n, 2) cube centres form one row along x or y, neighbours ``far`` apart at
    most (default: side + 20 mm; module docstring)."""
    far = side + SLACK_OUT if far is None else far
    for axis in (0, 1):
        steps = np.diff(np.sort(centres[:, axis]))
        spread = np.ptp(centres[:, 1 - axis])
        if spread < LATERAL and np.all(steps >= side - SLACK_IN) and np.all(steps <= far):
            return True
    return False


Move = tuple[int, NDArray[np.float64]]
"""A cube and the slot it goes to."""


class CubesInRow(CubeTask):
    """Three (``n_cubes``) cubes to be lined up."""

    name = "cubes-in-row"

    @property
    def row_far(self) -> float:
        """The farthest a row's neighbours may be apart: s + 20 mm, or a step + 10 mm."""
        return max(self.ccfg.cube + SLACK_OUT, self.lattice_step + STEP_SLACK)

    def solved_at(self, centres: NDArray[np.float64]) -> bool:
        return in_row(centres, self.ccfg.cube, self.row_far)

    def reward(self) -> tuple[float, bool]:
        solved = (
            self.held is None
            and all(self.on_table(b) for b in self.objects)
            and self.solved_at(np.array([self.xy(b) for b in self.objects]))
        )
        return (1.0, True) if solved else (0.0, False)

    # -- oracle ---------------------------------------------------------------------

    def _order(self, moves: list[Move]) -> list[Move] | None:
        """The moves in an order where each slot is free when its turn comes, or None."""
        where = {b: self.xy(b) for b in self.objects if b != self.held}
        done: list[Move] = []
        todo = list(moves)
        while todo:
            for m in todo:
                body, slot = m
                if self.place_clear(slot, [p for b, p in where.items() if b != body]):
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
        pitch = max(c.cube + GAP, self.lattice_step)
        reach = c.workspace.size / 2 - c.lattice_margin
        found: list[tuple[tuple[int, float], list[Move]]] = []
        for anchor in self.objects:
            if anchor == self.held or not self.on_table(anchor):
                continue
            base = self.xy(anchor)
            others = [b for b in self.objects if b != anchor]
            for j in range(c.n_cubes):
                slots = [base + (k - j) * pitch * np.array([0.0, 1.0]) for k in range(c.n_cubes)]
                del slots[j]
                if any(abs(s[1]) > reach + 1e-9 for s in slots):
                    continue
                for perm in itertools.permutations(others):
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

    def check_feasible(self) -> bool:
        return bool(self.plans())

    def oracle(self) -> Action:
        plans = self.plans()
        if plans:
            body, slot = plans[0][0]
            if self.held is None:
                return self.pick_action(body)
            return Action("place", float(slot[0]), float(slot[1]), 0.0)
        return self.make_room()

    def make_room(self) -> Action:
        """No plan: carry the outermost cube to the free lattice position nearest the centre."""
        if self.held is None:
            body = max(self.objects, key=lambda b: float(np.abs(self.xy(b)).max()))
            return self.pick_action(body)
        others = [self.xy(b) for b in self.objects if b != self.held]
        for p in sorted(self.lattice.positions[0], key=lambda p: float(np.abs(p).max())):
            if self.place_clear(p, others):
                return Action("place", float(p[0]), float(p[1]), 0.0)
        return Action("place", 0.0, 0.0, 0.0)


def make(**options: object) -> CubesInRow:
    """cubes-in-row with :class:`CubeTaskConfig` overrides (e.g. ``split="pose-test"``)."""
    return CubesInRow(CubeTaskConfig(**options))  # type: ignore[arg-type]
