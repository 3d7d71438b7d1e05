"""block-align (paper §5.1, Figure 4): pick one block and place it in line with the other.

Two objects (disks in curriculum stages 1-2, blocks after) lie at poses drawn
from the stage's own lattice (Table 1, ``curricula/block_align.json``; under
``off_lattice`` within half a step and half an orientation step of one), and
the action lattice is that stage's. The episode succeeds (+1, ends) when,
after a step, nothing is held and the two objects stand on the table (neither
resting on the other or on a distractor), aligned:

- disks: touching or nearly (centre distance within 2r - 5 mm .. far);
- blocks: parallel within 15 degrees and either side by side (offset along the
  other's short axis of w - 5 mm .. far, lateral < 15 mm) or end to end
  (along its long axis, L - 5 mm .. far, lateral < 15 mm);

where far is the size (2r, w or L) + 20 mm, or one lattice step + 10 mm when
that is larger: on the coarse early stages (10.5 cm between positions) the
nearest place a lattice policy can put an object is a whole step away, as in
grid-disk, and the task must be solvable on its own lattice.

A scene is infeasible when no aligned pose for either object lies inside the
workspace (two blocks diagonal in a corner, as the paper notes); reset records
it in ``self.feasible``.

The sealed split ``final`` (the release figures only, docs/evaluation.md) draws
new blocks every episode, both of one size, from :func:`final_block`: aspect
ratios (long over short side) in 1.3-1.7 or 2.4-3.0, never the training block's
2.0, with short sides of 20-40 mm (well inside the 85 mm stroke) and long sides
of at most 80 mm (inside the 12 cm patch and its jaws' reach); heights 20-35 mm.
Its disk stages (1-2) differ from train only by their seed stream.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from shared.geometry import Rect, wrap_angle
from shared.lattice import Action
from shared.tasks.curriculum import Stage, load_stages
from shared.tasks.families import (
    jitter_box,
    object_stream,
    size_factor,
    unseen_align_block,
    unseen_disk,
    varied_align_block,
    widest_grasp,
)
from shared.tasks.sim_task import SimTask, SimTaskConfig

STAGES: tuple[Stage, ...] = load_stages("block_align")

GAP = 0.008
"""Metres the oracle leaves between objects placed end to end."""
SIDE_GAP = 0.014
"""Side by side the jaws close across the gap, so a finger pad must fit in it."""
SLACK_IN, SLACK_OUT, LATERAL = 0.005, 0.02, 0.015
PARALLEL = math.radians(15)
SPAWN_MARGIN = 0.04
"""Objects spawn at least this far inside the workspace edge."""
DISTRACTOR_CLEARANCE = 0.005
"""Metres the oracle keeps a placed object and its open jaws from any distractor."""
STEP_SLACK = 0.01
FINAL_RATIOS = ((1.3, 1.7), (2.4, 3.0))
"""Long-over-short ranges of the final split's blocks: none is the training block's 2.0."""
"""On a coarse stage the nearest lattice neighbour is a whole step away; "beside"
then reaches one lattice step plus this, so every stage is solvable on its lattice."""


@dataclass(frozen=True)
class BlockAlignConfig(SimTaskConfig):
    """block-align: curriculum stage and object sizes."""

    block: tuple[float, float, float] = (0.025, 0.05, 0.025)
    """Block size (short side, long side, height) in metres."""
    disk_radius: float = 0.02
    disk_height: float = 0.025
    max_step: float = 0.06
    """Largest distance between neighbouring lattice positions. Table 1 fixes only the
    counts; spread over the whole workspace, the 5 x 5 stages would put neighbours 10.5 cm
    apart, outside the 12 cm patch of a place beside an object, which could then never
    tell a good place from an empty one. Coarse stages therefore cover a central region
    of (side - 1) x max_step; stage 5 on is limited by the workspace instead."""


def final_block(rng: np.random.Generator) -> tuple[float, float, float]:
    """A block (short side, long side, height) of the sealed final split (module docstring)."""
    lo, hi = FINAL_RATIOS[int(rng.integers(len(FINAL_RATIOS)))]
    ratio = float(rng.uniform(lo, hi))
    short = float(rng.uniform(0.02, min(0.04, 0.08 / ratio)))
    return (short, short * ratio, float(rng.uniform(0.02, 0.035)))


class BlockAlign(SimTask):
    """The block alignment task at one curriculum stage."""

    name = "block-align"
    stages = STAGES

    def __init__(self, cfg: BlockAlignConfig | None = None) -> None:
        cfg = cfg or BlockAlignConfig()
        cfg = replace(cfg, stage=cfg.stage or len(STAGES))
        if not 1 <= cfg.stage <= len(STAGES):
            raise ValueError(f"block-align has stages 1-{len(STAGES)}, got {cfg.stage}")
        self.stage = STAGES[cfg.stage - 1]
        side = self.stage.side
        span = min(cfg.workspace.size - 2 * cfg.lattice_margin, (side - 1) * cfg.max_step)
        cfg = replace(
            cfg,
            positions=side,
            orientations=self.stage.orientations,
            lattice_margin=(cfg.workspace.size - span) / 2,
        )
        self.bcfg = cfg
        super().__init__(cfg)
        self.feasible = True
        self._rel_yaw = 0.0
        self.block = cfg.block
        """This episode's block size: the config's, or on split ``final`` a drawn one, or
        under ``objects="unseen"`` the unseen family's; times the size jitter."""
        self.disk = (cfg.disk_radius, cfg.disk_height)
        """This episode's disk (radius, height) on the disk stages, as :attr:`block`."""

    @property
    def disks(self) -> bool:
        return self.stage.objects == "disks"

    # -- scene --------------------------------------------------------------------

    def spawn(self, rng: np.random.Generator) -> None:
        # Each object lies at a lattice pose: a position of its own orientation's grid,
        # so a pick across it and a place one step along its axes are lattice actions
        # (on a rotated lattice the grid of a 45-degree orientation is not grid 0);
        # off the lattice (``off_lattice``) near one.
        lat = self.lattice
        self.draw_objects(rng)
        half = self.cfg.workspace.size / 2 - SPAWN_MARGIN
        min_dist = 0.09
        for _ in range(10_000):
            orient = rng.integers(lat.n_orientations, size=2)
            idx = rng.integers(lat.n_positions, size=2)
            poses = [
                (float(lat.positions[o, i, 0]), float(lat.positions[o, i, 1]), float(lat.thetas[o]))
                for o, i in zip(orient, idx, strict=True)
            ]
            poses = [self.spawn_pose(rng, *p) for p in poses]
            a, b = poses
            if math.hypot(a[0] - b[0], a[1] - b[1]) < min_dist:
                continue
            if any(abs(p[0]) > half or abs(p[1]) > half for p in poses):
                continue  # a turned grid's corner off the table
            if self.in_line(a, b) or self.in_line(b, a):
                continue  # already solved before the first step
            if all(self.accepts_pose(*p) for p in poses):
                break
        else:
            raise RuntimeError("could not sample a block-align scene for this split")
        for x, y, yaw in poses:
            self.objects.append(self._add(x, y, yaw, self.size_factor(rng)))
            self.initial_poses.append((x, y, yaw))
        self.feasible = bool(self._targets(0, 1) or self._targets(1, 0))

    def draw_objects(self, rng: np.random.Generator) -> None:
        """Set this episode's :attr:`block` and :attr:`disk` (shared.tasks.families):
        ``objects="unseen"`` draws them from the unseen family whatever the split,
        overriding the final split's :func:`final_block`; ``objects="varied"`` the varied
        training family's blocks (disks stay the config's), except on split final, whose
        blocks are its own; ``size_jitter`` scales both of
        the episode's objects by one factor (the alignment rule measures them as equal),
        the grasped side within the jaws' reach. Nominal draws only what it drew before."""
        c = self.bcfg
        own = object_stream(rng, c.objects, c.size_jitter)
        self.block, self.disk = c.block, (c.disk_radius, c.disk_height)
        if c.objects == "unseen":
            if self.disks:
                self.disk = unseen_disk(own)
            else:
                self.block = unseen_align_block(own)
        elif self.disks:
            pass  # the disk stages: the config's disk, whatever the split
        elif self.cfg.split == "final":
            self.block = final_block(rng)
        elif c.objects == "varied":
            self.block = varied_align_block(own)
        if c.size_jitter > 0:
            widest = widest_grasp(c.gripper.jaws.stroke)
            if self.disks:
                r, h = self.disk
                f = min(size_factor(own, c.size_jitter), widest / (2 * r))
                self.disk = (r * f, h * f)
            else:
                self.block = jitter_box(own, self.block, c.size_jitter, widest, self.block[0])

    def _add(self, x: float, y: float, yaw: float, scale: float) -> int:
        if self.disks:
            r, h = self.disk
            return self.scene.add_cylinder(r * scale, h * scale, x, y)
        w, length, h = (v * scale / 2 for v in self.block)
        return self.scene.add_box((w, length, h), x, y, yaw)

    # -- success ------------------------------------------------------------------

    def aligned(self, a: int, b: int) -> bool:
        """Whether object ``a`` sits in line with object ``b`` (module docstring)."""
        if self.scene.tilt(a) > 0.2 or self.scene.tilt(b) > 0.2:
            return False
        if not (self.stands_on_table(a) and self.stands_on_table(b)):
            return False  # in line from above, but resting on something (a distractor)
        (pa, ya), (pb, yb) = self.scene.pose(a), self.scene.pose(b)
        return self.in_line((float(pa[0]), float(pa[1]), ya), (float(pb[0]), float(pb[1]), yb))

    def in_line(self, a: tuple[float, float, float], b: tuple[float, float, float]) -> bool:
        """The alignment rule on planar poses (x, y, yaw) of ``a`` relative to ``b``."""
        d = np.array([a[0] - b[0], a[1] - b[1]])
        if self.disks:
            r2 = 2 * self.disk[0]
            return r2 - SLACK_IN <= float(np.hypot(*d)) <= self._far(r2)
        if abs(wrap_angle(a[2] - b[2], math.pi)) > PARALLEL:  # blocks: symmetric under pi
            return False
        c, s = math.cos(b[2]), math.sin(b[2])
        u, v = abs(c * d[0] + s * d[1]), abs(-s * d[0] + c * d[1])
        w, length, _ = self.block
        side = w - SLACK_IN <= u <= self._far(w) and v < LATERAL
        end = length - SLACK_IN <= v <= self._far(length) and u < LATERAL
        return side or end

    def _far(self, size: float) -> float:
        """The farthest centre distance that still counts as beside: size + 2 cm, or a step."""
        return max(size + SLACK_OUT, self.lattice_step + STEP_SLACK)

    def reward(self) -> tuple[float, bool]:
        if self.held is None and len(self.objects) == 2:
            a, b = self.objects
            if self.aligned(a, b) or self.aligned(b, a):
                return 1.0, True
        return 0.0, False

    # -- oracle ---------------------------------------------------------------------

    def _targets(self, mover: int, anchor: int) -> list[tuple[float, float, float]]:
        """Aligned poses (x, y, yaw) for ``mover`` beside ``anchor`` inside the workspace."""
        pb, yb = self.scene.pose(self.objects[anchor])
        half = self.cfg.workspace.size / 2 - 0.03
        if self.disks:
            # Beside the other disk, jaws closing across the line between them.
            r2 = 2 * self.disk[0] + GAP
            dirs = [k * math.pi / 2 for k in range(4)]
            cands = [
                (pb[0] + r2 * math.cos(t), pb[1] + r2 * math.sin(t), (t + math.pi / 2) % math.pi)
                for t in dirs
            ]
        else:
            w, length, _ = self.block
            c, s = math.cos(yb), math.sin(yb)
            cands = []
            for dist, (ux, uy) in ((length + GAP, (-s, c)), (w + SIDE_GAP, (c, s))):
                for sign in (1, -1):
                    cands.append((pb[0] + sign * dist * ux, pb[1] + sign * dist * uy, yb))
        if self.held == self.objects[mover] and self.held_from is not None:
            mx, my = self.held_from  # wherever the arm has taken it to look, it lay there
        else:
            p, _ = self.scene.pose(self.objects[mover])
            mx, my = float(p[0]), float(p[1])
        inside = [t for t in cands if abs(t[0]) <= half and abs(t[1]) <= half]
        # Targets where the mover lies (or lay, before the pick) are no good, nor those
        # on a distractor; keep the rest in order.
        return [
            t
            for t in inside
            if math.hypot(t[0] - mx, t[1] - my) > 0.06 and self._clear_of_distractors(t)
        ]

    def _clear_of_distractors(self, target: tuple[float, float, float]) -> bool:
        """Whether the mover placed at ``target`` (x, y, yaw; a disk's yaw is the jaws'),
        and the open jaws around it, keep :data:`DISTRACTOR_CLEARANCE` from every
        distractor's footprint (its axis-aligned bounding box)."""
        x, y, yaw = target
        m = DISTRACTOR_CLEARANCE
        r, _ = self.disk
        w, length, _ = self.block
        body = (
            Rect(x, y, 0.0, r + m, r + m)
            if self.disks
            else Rect(x, y, yaw, w / 2 + m, length / 2 + m)
        )
        jaws = self.cfg.gripper.jaws
        zone = Rect(x, y, yaw, jaws.span / 2 + m, jaws.pad_width / 2 + m)
        for d in self.distractors:
            lo, hi = self.scene.client.getAABB(d)
            box = Rect(
                (lo[0] + hi[0]) / 2,
                (lo[1] + hi[1]) / 2,
                0.0,
                (hi[0] - lo[0]) / 2,
                (hi[1] - lo[1]) / 2,
            )
            if box.overlaps(body) or box.overlaps(zone):
                return False
        return True

    def oracle(self) -> Action:
        if self.held in self.distractors:
            return self.put_down()
        if self.held is None:
            for mover, anchor in ((0, 1), (1, 0)):
                targets = self._targets(mover, anchor)
                if targets:
                    p, yaw = self.scene.pose(self.objects[mover])
                    # Blocks: close across the short side (the block's x axis). Disks
                    # are round, so grasp already turned the way the place needs.
                    theta = targets[0][2] if self.disks else yaw % math.pi
                    self._rel_yaw = 0.0 if self.disks else yaw - theta
                    return Action("pick", float(p[0]), float(p[1]), theta)
            p, yaw = self.scene.pose(self.objects[0])
            return Action("pick", float(p[0]), float(p[1]), yaw % math.pi)
        mover = self.objects.index(self.held)
        anchor = 1 - mover
        targets = self._targets(mover, anchor)
        if not targets:
            p, _ = self.scene.pose(self.objects[anchor])
            return Action("place", float(-p[0] / 2), float(-p[1] / 2), 0.0)
        x, y, yaw = targets[0]
        if self.disks:
            return Action("place", x, y, self.gripper.tcp_pose().theta % math.pi)
        return Action("place", x, y, (yaw - self._rel_yaw) % math.pi)


def make(**options: object) -> BlockAlign:
    """block-align with :class:`BlockAlignConfig` overrides (e.g. ``stage=3``)."""
    return BlockAlign(BlockAlignConfig(**options))  # type: ignore[arg-type]
