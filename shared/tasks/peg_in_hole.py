"""peg-in-hole (paper §1, Figure 1): pick up a square peg and insert it into a square hole.

A square peg (25 mm, 60 mm tall) stands on the table beside a fixture fixed
to the table: four boxes framing a square hole 4 mm wider than the peg (2 mm
clearance a side) and 40 mm deep, through to the table. The fixture sits at
hole pose A (split ``train``) or hole pose B (split ``test``, another position
and orientation), the paper's Hole A / Hole B; the pose splits draw the hole
pose at random from their own region, as the base's ``accepts_pose`` defines
it, and every split draws the peg's pose at random. The sealed split ``final``
(the release figures only, docs/evaluation.md) draws the hole at a fresh pose of
the whole SE(2) lattice every episode (any position, any orientation), never
within :data:`FINAL_AWAY` of pose A or B, so it shares no hole pose with train or
test; off the lattice it is anywhere in SE(2). All poses are snapped to
the task's action lattice, each to a position of its own orientation's grid
(a rotated lattice's grids turn with the orientation), so a lattice policy can
insert exactly. The lattice is the curriculum stage's
(``curricula/peg_in_hole.json``, ours: four nested grids, 5 x 5 x 2 to
29 x 29 x 16, poses A and B snapped to each); the default, last stage is the
task's own. Under ``off_lattice`` the peg and the fixture each lie within half
a step and half an orientation step of their lattice poses.

The episode succeeds (+1, ends) when, after a step, nothing is held and the
peg is inserted: its centre lies over the hole (inside the hole's square in
the fixture's frame), its bottom is within 1 cm of the table (at least 30 mm
of the 40 mm deep), and it stands upright (tilt below 0.1 rad). Otherwise the
reward is 0; the episode is truncated after 10 steps.

The oracle picks the peg across whichever pair of faces keeps the fingers off
the fixture, then places it so that the peg, at its measured offset and yaw
in the grasp, lands centred and square over the hole; ``place_height`` (the
highest point under the jaw span, the fixture's top) releases it 5 mm above
the fixture and it drops in. A scene is infeasible (``self.feasible`` false
after reset) when the fixture leaves the workspace, the peg fell over while
settling, or no grasp keeps the fingers off the fixture; spawning rules these
out and none were seen. Oracle success on seeds 0-99: 100/100 on each of
``train``, ``test``, ``pose-train`` and ``pose-test`` (2 steps each), none
infeasible. The tolerance is real: released 3 mm off centre, the peg catches
the fixture's edge and falls over.

Under ``objects="unseen"`` (shared.tasks.families, docs/robustness.md) the peg is
rectangular or round, with another height and clearance, and its fixture's hole
has the peg's own section (a ring of :data:`RING_SIDES` boxes for a round one);
"over the hole" is then inside that rectangle, or within the hole's radius.
``size_jitter`` scales the peg (the hole keeps the clearance) and the fixture.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from shared.geometry import wrap_angle
from shared.lattice import Action
from shared.sim.scene import Part
from shared.tasks.base import Observation
from shared.tasks.curriculum import Stage, load_stages
from shared.tasks.families import PegSection, object_stream, size_factor, unseen_peg, widest_grasp
from shared.tasks.sim_task import ObjectRole, SimTask, SimTaskConfig

STAGES: tuple[Stage, ...] = load_stages("peg_in_hole")

Pose2 = tuple[float, float, float]
FINAL_AWAY = 0.03
"""Metres a final-split hole stays from hole poses A and B, whatever its yaw."""
RING_SIDES = 12
"""Wall boxes around a round hole: its polygon's sides."""
MIN_WALL = 0.01
"""Thinnest fixture wall beside the hole, in metres, however the sizes are jittered."""


@dataclass(frozen=True)
class FixtureShape:
    """The fixture's geometry in metres: a square block with a square hole through its centre."""

    side: float = 0.1
    """Outer side."""
    height: float = 0.04
    """Height above the table: the depth of the hole."""

    @property
    def reach_radius(self) -> float:
        """Radius of the circle about the hole's axis that holds the whole fixture."""
        return self.side / math.sqrt(2)

    def parts(self, section: PegSection) -> list[Part]:
        """The walls around the hole that takes ``section``'s peg, in a frame at the
        fixture's centre: four boxes framing a rectangle, or for a round peg a ring of
        :data:`RING_SIDES` boxes whose inner faces bound a polygon about the circle."""
        outer = self.side / 2
        hx, hy = section.hole_half
        hz = self.height / 2
        if section.kind == "round":
            half_side = outer * math.tan(math.pi / RING_SIDES) + 0.001
            ring = []
            for k in range(RING_SIDES):
                phi = 2 * math.pi * k / RING_SIDES
                r = (hx + outer) / 2
                q = (0.0, 0.0, math.sin(phi / 2), math.cos(phi / 2))
                centre = (r * math.cos(phi), r * math.sin(phi), 0.0)
                ring.append(Part(((outer - hx) / 2, half_side, hz), centre, q))
            return ring
        wx, wy = (outer - hx) / 2, (outer - hy) / 2
        return [
            Part((outer, wy, hz), (0.0, hy + wy, 0.0)),
            Part((outer, wy, hz), (0.0, -hy - wy, 0.0)),
            Part((wx, hy, hz), (hx + wx, 0.0, 0.0)),
            Part((wx, hy, hz), (-hx - wx, 0.0, 0.0)),
        ]


@dataclass(frozen=True)
class PegInHoleConfig(SimTaskConfig):
    """peg-in-hole: peg and fixture sizes, and the two hole poses of Figure 1."""

    peg_side: float = 0.025
    peg_height: float = 0.06
    clearance: float = 0.004
    """Hole side minus peg side, in metres."""
    fixture_shape: FixtureShape = field(default_factory=FixtureShape)
    """The block the hole goes through."""
    hole_a: Pose2 = (-0.09, 0.075, math.pi / 8)
    """(x, y, yaw) of the hole in split ``train``; snapped to the lattice. Not square
    to the heightmap's pixel grid: with hole A at yaw 0 every successful place was an
    unrotated crop (copied pixels, no interpolation), and Q' learned to prefer
    unrotated crops over the hole's alignment. It scored 1.00 at A and 0.00 at B,
    and 1.00 / 0.00 / 1.00 at an unseen position with the hole at 0 / 45 / 90 degrees
    (docs/notebook/benchmarks.md)."""
    hole_b: Pose2 = (0.105, -0.06, 3 * math.pi / 8)
    """(x, y, yaw) of the hole in split ``test``; snapped to the lattice."""
    inserted_depth: float = 0.01
    """Highest the peg's bottom may stand above the table and count as inserted."""

    @property
    def hole_half(self) -> float:
        """Half the side of the square hole."""
        return (self.peg_side + self.clearance) / 2

    @property
    def section(self) -> PegSection:
        """The nominal peg's cross-section: square, with the config's clearance."""
        return PegSection("square", self.peg_side, self.peg_side, self.peg_height, self.clearance)


class PegInHole(SimTask):
    """Insert the peg into the hole at pose A (train) or pose B (test)."""

    name = "peg-in-hole"
    stages = STAGES
    peg = ObjectRole(0)
    fixture = ObjectRole(1)

    def __init__(self, cfg: PegInHoleConfig | None = None) -> None:
        cfg = cfg or PegInHoleConfig()
        self.pcfg = self.staged(cfg, cfg.stage)
        self.hole_a = self._snap(self.pcfg.hole_a)
        self.hole_b = self._snap(self.pcfg.hole_b)
        self.hole: Pose2 = self.hole_a
        self.section = self.pcfg.section
        """This episode's peg and hole: the config's square, or the unseen family's
        section, times the size jitter."""
        self.fixture_shape = self.pcfg.fixture_shape
        """This episode's fixture: the config's, times its own size jitter."""
        self.feasible = True

    def _snap(self, pose: Pose2) -> Pose2:
        """The lattice pose nearest ``pose``: its orientation, then a position of that grid."""
        thetas = self.lattice.thetas
        o = int(np.argmin([abs(wrap_angle(pose[2] - t, math.pi)) for t in thetas]))
        positions = self.lattice.positions[o]
        i = int(np.argmin(np.hypot(positions[:, 0] - pose[0], positions[:, 1] - pose[1])))
        return (float(positions[i, 0]), float(positions[i, 1]), float(thetas[o]))

    def _lattice_pose(self, position: int, theta: float) -> Pose2:
        """Position ``position`` of the grid of orientation ``theta``, at that yaw."""
        o = int(np.argmin(np.abs(self.lattice.thetas - theta)))
        x, y = self.lattice.positions[o, position]
        return (float(x), float(y), theta)

    # -- scene --------------------------------------------------------------------

    def draw_objects(self, rng: np.random.Generator) -> tuple[PegSection, FixtureShape]:
        """This episode's peg section and fixture (``objects`` and ``size_jitter``:
        shared.tasks.families): under ``objects="unseen"`` a peg of the unseen family,
        whatever the split (the hole poses stay the split's); under jitter the peg (its
        hole keeps the clearance) and the fixture each times their own factor, the peg
        within the jaws' reach and the hole inside the fixture."""
        c = self.pcfg
        own = object_stream(rng, c.objects, c.size_jitter)
        section = unseen_peg(own) if c.objects == "unseen" else c.section
        fixture = c.fixture_shape
        if c.size_jitter > 0:
            widest = widest_grasp(c.gripper.jaws.stroke)
            f = min(size_factor(own, c.size_jitter), widest / max(section.x, section.y))
            section = section.scaled(f)
            g = size_factor(own, c.size_jitter)
            g = max(g, 2 * (max(section.hole_half) + MIN_WALL) / fixture.side)
            fixture = replace(fixture, side=fixture.side * g, height=fixture.height * g)
        return section, fixture

    def spawn(self, rng: np.random.Generator) -> None:
        self.section, self.fixture_shape = self.draw_objects(rng)
        peg_size = self.section
        n = self.lattice.n_positions
        thetas = self.lattice.thetas
        reach = self.fixture_shape.reach_radius
        inside = self.cfg.workspace.size / 2 - reach - 0.005
        # Far enough that the jaws' span (52.5 mm half-length) never reaches the fixture.
        apart = reach + 0.06 + max(peg_size.x, peg_size.y) / math.sqrt(2)
        for _ in range(10_000):
            if self.cfg.split in ("train", "test"):
                hole = self.hole_a if self.cfg.split == "train" else self.hole_b
            elif self.cfg.split == "final":
                hole = self._lattice_pose(int(rng.integers(n)), float(rng.choice(thetas)))
                if min(math.dist(hole[:2], h[:2]) for h in (self.hole_a, self.hole_b)) < FINAL_AWAY:
                    continue
            else:
                i = int(rng.integers(n))
                hole = self._lattice_pose(i, float(rng.choice(thetas)))
            j = int(rng.integers(n))
            peg = self._lattice_pose(j, float(rng.choice(thetas)))
            if not self.in_lattice_region(peg[0], peg[1]):
                continue
            peg = self.spawn_pose(rng, *peg)
            hole = self.spawn_pose(rng, *hole)
            if not self.in_lattice_region(peg[0], peg[1]):
                continue  # moved off the lattice's square
            if max(abs(hole[0]), abs(hole[1])) > inside:
                continue
            if math.hypot(peg[0] - hole[0], peg[1] - hole[1]) < apart:
                continue
            if self.accepts_pose(*peg) and self.accepts_pose(*hole):
                break
        else:
            raise RuntimeError("could not sample a peg-in-hole scene for this split")
        self.hole = hole
        if peg_size.kind == "round":
            peg_id = self.scene.add_cylinder(peg_size.x / 2, peg_size.height, peg[0], peg[1])
        else:
            half = (peg_size.x / 2, peg_size.y / 2, peg_size.height / 2)
            peg_id = self.scene.add_box(half, peg[0], peg[1], peg[2])
        fixture = self.scene.add_compound(
            self.fixture_shape.parts(peg_size),
            hole[0],
            hole[1],
            self.fixture_shape.height / 2,
            hole[2],
            mass=0.0,
            color=(0.5, 0.35, 0.2, 1.0),
        )
        self.objects += [peg_id, fixture]
        self.initial_poses += [peg, hole]

    def reset(self, seed: int | None = None) -> Observation:
        obs = super().reset(seed)
        reach = self.fixture_shape.reach_radius
        inside = max(abs(self.hole[0]), abs(self.hole[1])) + reach
        self.feasible = (
            inside <= self.cfg.workspace.size / 2
            and self.scene.tilt(self.peg) < 0.1
            and self.grasp_clear(self.peg, self.section.height) is not None
        )
        return obs

    # -- success ------------------------------------------------------------------

    def inserted(self) -> bool:
        """Whether the peg stands in the hole (module docstring)."""
        if self.scene.tilt(self.peg) > 0.1:
            return False
        u, v, _ = self.scene.position_in(self.peg, self.fixture)
        hx, hy = self.section.hole_half
        bottom = self.scene.pose(self.peg)[0][2] - self.section.height / 2
        if self.section.kind == "round":
            return math.hypot(u, v) < hx and bottom < self.pcfg.inserted_depth
        return abs(u) < hx and abs(v) < hy and bottom < self.pcfg.inserted_depth

    def reward(self) -> tuple[float, bool]:
        if self.held is None and self.inserted():
            return 1.0, True
        return 0.0, False

    # -- oracle ---------------------------------------------------------------------

    def oracle(self) -> Action:
        if self.held is None:
            return self.pick_clear(self.peg, self.section.height)
        tcp = self.gripper.tcp_pose()
        if self.held != self.peg:
            return Action("place", tcp.x, tcp.y, tcp.theta % math.pi)
        # The jaws turn the short way (carry_angle); the square peg may land any quarter
        # turn, a rectangular one either half turn, a round one at any angle.
        hx, hy, hyaw = self.hole
        _, yaw = self.scene.pose(self.peg)
        period = {"square": math.pi / 2, "rect": math.pi}.get(self.section.kind)
        theta = tcp.theta % math.pi if period is None else (hyaw - (yaw - tcp.theta)) % period
        return self.place_held_at((hx, hy), theta)


def make(**options: object) -> PegInHole:
    """peg-in-hole with :class:`PegInHoleConfig` overrides (e.g. ``split="test"``)."""
    return PegInHole(PegInHoleConfig(**options))  # type: ignore[arg-type]
