"""stack-rect (paper §5.2, Figure 5c-d): stack rectangular blocks two at a time.

Eight rectangular blocks of varied sizes (two each of a 3 cm cube and 5, 7.5
and 10 cm long blocks, by default) lie at lattice poses, 16 orientations over
[0, pi), clear of each other and of each other's grasp: the open jaws, closing
across a block's short side at its centre, touch nothing else. The lattice at
the default, last curriculum stage is the paper's: 40 x 40 positions x 16
orientations x 2 effectors = 51.2k actions; the paper's seven-stage
curriculum is given only by its length, so its table is ours
(``curricula/stack_rect.json``, docs/tasks.md): every stage keeps the whole
workspace and alternately refines orientations and positions, as Table 1
does, from 5 x 5 positions x 2 orientations (100 actions). Under
``off_lattice`` each block lies within half a step and half an orientation
step of a lattice pose, with the same clearances.

Reward: after each step, every block that is not held and rests on another
block gives +1 and is then removed from the table by the task, as the
experimenter did on the robot. A block rests on another when it is level
(tilt < 0.15 rad), its underside is within 6 mm of the other's top and their
footprints overlap; balancing a long block on a small one counts. The
episode ends (terminated) when fewer than two blocks are left, and is cut at
10 steps, so an episode holds at most five stacks. ``info["success"]`` is set
on every step that makes a stack: the paper scores two-block stacking
attempts, not episodes.

The oracle keeps the largest block as the base (it is never the one removed)
and brings the other blocks, smallest first, onto its centre, turned to its
yaw, so it makes a stack with every pick/place pair. Every scene is feasible.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from shared.geometry import Rect, wrap_angle
from shared.lattice import Action
from shared.tasks.base import StepResult
from shared.tasks.curriculum import Stage, load_stages
from shared.tasks.families import Box, jitter_box, object_stream, unseen_rect_block, widest_grasp
from shared.tasks.sim_task import SimTask, SimTaskConfig

STAGES: tuple[Stage, ...] = load_stages("stack_rect")

BLOCKS: tuple[tuple[float, float, float], ...] = (
    *((0.03, 0.03, 0.03),) * 2,
    *((0.025, 0.05, 0.025),) * 2,
    *((0.025, 0.075, 0.025),) * 2,
    *((0.025, 0.10, 0.025),) * 2,
)
"""(short side, long side, height) in metres of the default blocks."""
LEVEL_TILT = 0.15
"""Radians of tilt beyond which a block does not count as stacked."""
ON_TOP = 0.006
"""Metres between a block's underside and the top of the one it rests on."""


@dataclass(frozen=True)
class StackRectConfig(SimTaskConfig):
    """stack-rect: the blocks and how far apart they spawn."""

    blocks: tuple[tuple[float, float, float], ...] = BLOCKS
    """(short side, long side, height) of each block in metres; the short side must fit the
    jaws."""
    spacing: float = 0.01
    """Least gap in metres between spawned blocks."""
    edge: float = 0.005
    """Least gap in metres between a spawned block and the workspace edge."""
    positions: int = 40
    """Lattice positions per side (paper: 51.2k actions; the stage sets it)."""
    orientations: int = 16
    """Lattice orientations over [0, pi) (paper §5.2)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.blocks) < 2:
            raise ValueError("stack-rect needs at least two blocks")
        stroke = self.gripper.jaws.stroke
        if any(not 0 < w <= length or w >= stroke for w, length, _ in self.blocks):
            raise ValueError("each block needs 0 < short side <= long side, short side < stroke")


class StackRect(SimTask):
    """Rectangular blocks to be stacked in pairs, the top one taken away each time."""

    name = "stack-rect"
    attempt_effector = "place"
    """Scored per stacking attempt, as the paper scores it (shared.episode.attempt_effector):
    validation, early stop and curriculum count stacks per place, not episodes."""
    stages = STAGES

    def __init__(self, cfg: StackRectConfig | None = None) -> None:
        cfg = cfg or StackRectConfig()
        self.rcfg = self.staged(cfg, cfg.stage)
        self.sizes: dict[int, tuple[float, float, float]] = {}
        """Body id -> (short side, long side, height)."""

    # -- geometry -------------------------------------------------------------------

    def footprint_of(
        self, size: tuple[float, float, float], x: float, y: float, yaw: float, grow: float = 0.0
    ) -> Rect:
        w, length, _ = size
        return Rect(x, y, yaw, w / 2 + grow, length / 2 + grow)

    def jaw_zone(self, x: float, y: float, yaw: float) -> Rect:
        """What the open jaws sweep when grasping a block at its centre, across its short side."""
        jaws = self.cfg.gripper.jaws
        return Rect(x, y, yaw, jaws.span / 2, jaws.pad_width / 2)

    def rect(self, body: int) -> Rect:
        p, yaw = self.scene.pose(body)
        return self.footprint_of(self.sizes[body], float(p[0]), float(p[1]), yaw)

    # -- scene ----------------------------------------------------------------------

    def draw_blocks(self, rng: np.random.Generator) -> list[Box]:
        """This episode's blocks (``objects`` and ``size_jitter``: shared.tasks.families):
        the config's, or as many of the unseen family, each times its own jitter."""
        c = self.rcfg
        widest = widest_grasp(c.gripper.jaws.stroke)
        own = object_stream(rng, c.objects, c.size_jitter)
        blocks = [unseen_rect_block(own) if c.objects == "unseen" else b for b in c.blocks]
        return [jitter_box(own, b, c.size_jitter, widest, b[0]) for b in blocks]

    def spawn(self, rng: np.random.Generator) -> None:
        blocks = self.draw_blocks(rng)
        poses = self._sample(rng, blocks)
        self.sizes = {}
        for size, (x, y, yaw) in zip(blocks, poses, strict=True):
            w, length, h = size
            body = self.scene.add_box((w / 2, length / 2, h / 2), x, y, yaw)
            self.objects.append(body)
            self.sizes[body] = size
            self.initial_poses.append((x, y, yaw))

    def _sample(
        self, rng: np.random.Generator, blocks: list[Box]
    ) -> list[tuple[float, float, float]]:
        """Lattice poses for ``blocks``, largest first, each clear of those before it."""
        c = self.rcfg
        lat = self.lattice
        half = c.workspace.size / 2 - c.edge
        order = sorted(range(len(blocks)), key=lambda i: -blocks[i][0] * blocks[i][1])
        for _ in range(200):
            placed: dict[int, tuple[float, float, float]] = {}
            shapes: list[tuple[Rect, Rect]] = []  # (footprint grown by spacing/2, jaw zone)
            for i in order:
                for _ in range(500):
                    o = int(rng.integers(lat.n_orientations))
                    x, y = (float(v) for v in lat.positions[o, rng.integers(lat.n_positions)])
                    x, y, yaw = self.spawn_pose(rng, x, y, float(lat.thetas[o]))
                    if not self.accepts_pose(x, y, yaw):
                        continue
                    body = self.footprint_of(blocks[i], x, y, yaw, c.spacing / 2)
                    if np.abs(body.corners).max() > half - c.spacing / 2:
                        continue
                    zone = self.jaw_zone(x, y, yaw)
                    if any(
                        body.overlaps(b) or zone.overlaps(b) or z.overlaps(body) for b, z in shapes
                    ):
                        continue
                    placed[i] = (x, y, yaw)
                    shapes.append((body, zone))
                    break
                else:
                    break
            if len(placed) == len(blocks):
                return [placed[i] for i in range(len(blocks))]
        raise RuntimeError("could not sample a stack-rect scene for this split")

    # -- reward ---------------------------------------------------------------------

    def resting_on(self, top: int, below: int) -> bool:
        """Whether block ``top`` lies level on block ``below`` (module docstring)."""
        if self.scene.tilt(top) >= LEVEL_TILT:
            return False
        zt = self.scene.pose(top)[0][2] - self.sizes[top][2] / 2
        zb = self.scene.pose(below)[0][2] + self.sizes[below][2] / 2
        return abs(zt - zb) < ON_TOP and self.rect(top).overlaps(self.rect(below))

    def reward(self) -> tuple[float, bool]:
        """+1 per stacked block, which is then removed (the experimenter's part)."""
        free = [b for b in self.objects if b != self.held]
        tops = [t for t in free if any(self.resting_on(t, b) for b in free if b != t)]
        for t in tops:
            self.scene.remove(t)
            self.objects.remove(t)
            del self.sizes[t]
        return float(len(tops)), len(self.objects) < 2

    def step(self, action: Action) -> StepResult:
        """The base step, with every step that makes a stack marked a success."""
        result = super().step(action)
        result.info["success"] = result.reward > 0
        return result

    # -- oracle ---------------------------------------------------------------------

    def on_table(self, body: int) -> bool:
        z = self.scene.pose(body)[0][2]
        return abs(z - self.sizes[body][2] / 2) < 0.005 and self.scene.tilt(body) < LEVEL_TILT

    def graspable(self, body: int) -> bool:
        """Its jaw zone at the centre touches no other block."""
        p, yaw = self.scene.pose(body)
        zone = self.jaw_zone(float(p[0]), float(p[1]), yaw)
        return not any(
            zone.overlaps(self.rect(b)) for b in self.objects if b not in (body, self.held)
        )

    def _area(self, body: int) -> float:
        w, length, _ = self.sizes[body]
        return w * length

    def oracle(self) -> Action:
        if self.held in self.distractors:
            return self.put_down()
        table = [b for b in self.objects if b != self.held and self.on_table(b)]
        if not table:
            return Action("place" if self.held is not None else "pick", 0.0, 0.0, 0.0)
        base = max(table, key=self._area)
        p, yaw = self.scene.pose(base)
        if self.held is not None:
            # Turn the held block to the base's yaw (blocks are symmetric under pi,
            # squares under pi/2); the jaws themselves turn the short way (carry_angle).
            w, length, _ = self.sizes[self.held]
            period = math.pi / 2 if math.isclose(w, length) else math.pi
            turn = wrap_angle(yaw - self.scene.pose(self.held)[1], period)
            theta = (self.gripper.tcp_pose().theta + turn) % math.pi
            return Action("place", float(p[0]), float(p[1]), theta)
        others = [b for b in self.objects if b != base] or [base]
        mover = min(others, key=lambda b: (not self.graspable(b), self._area(b)))
        q, myaw = self.scene.pose(mover)
        return Action("pick", float(q[0]), float(q[1]), myaw % math.pi)


def make(**options: object) -> StackRect:
    """stack-rect with :class:`StackRectConfig` overrides (e.g. ``split="pose-train"``)."""
    return StackRect(StackRectConfig(**options))  # type: ignore[arg-type]
