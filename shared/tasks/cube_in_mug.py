"""cube-in-mug (paper §5.2, Figure 7e-f): pick up a cube and drop it into a mug.

A cube and an upright mug lie on the table at lattice poses (positions and
yaws of the task's own action lattice, the mug's yaw over the full turn, so
its handle points anywhere; both positions on the grid of the cube's
orientation, so that on a rotated lattice the pick across the cube and the
place over the mug, at the same jaw angle, are lattice actions). The lattice
is the curriculum stage's (``curricula/cube_in_mug.json``, ours: four nested
grids, 5 x 5 x 2 to 29 x 29 x 16); the default, last stage is the task's own.
Under ``off_lattice`` each lies within half a step and half an orientation
step of a lattice pose, with the same clearances. Rewards, after each step:

- +1 and the episode ends when nothing is held and the cube's centre is inside
  the mug: within the wall's inner radius of the mug's axis, between its floor
  and its rim, with the mug upright (tilted less than 0.35 rad);
- -0.1 (added to the above) whenever the step moved the mug: its centre went
  more than 1 cm or it turned by more than 0.1 rad since the step began;
- 0 otherwise; the episode is truncated after 10 steps.

Mugs. pybullet_data's ``objects/mug.urdf`` (r 41 mm, 100 mm tall, handle to
80 mm) cannot be used: its collision mesh loads as one convex hull, so the
mug is solid and a cube comes to rest on its top. The mugs here are therefore
compounds of primitives built at runtime by :func:`mug_parts` (no files): a
12-sided polygon of wall boxes (tilted for a conical mug), a floor cylinder and
handle boxes, the same parts for collision and for the rendered heightmap.
pybullet keeps at most 16 children of a shape array and silently drops the
rest, hence the polygon's 12 sides and solid lugs on the two-handled mug.
The ``base`` mug copies the pybullet_data mug's dimensions. Split ``train``
(and the pose splits) draws a fresh rescaling of the base every episode, x-y
scale 0.7-1.4 and height 0.6-1.4 (``CubeInMugConfig.train_scales``; radius
29-57 mm, 60-140 mm tall, so a policy meets mugs of every size a cup comes
in); with ``train_scales=None`` it draws one of the paper's six fixed
rescalings, :data:`TRAIN_MUGS` (x-y 0.85-1.15, height 0.8-1.2, one fixed
seed). Split ``test`` draws one of :data:`TEST_MUGS`, eight other shapes (tumbler, espresso
cup, two-handled soup mug, conical, thick-walled, octagonal, travel mug, big
handle) whose scale-free signature (:meth:`MugShape.signature`) differs from
every training mug's, as the paper's novel test mugs do. The sealed split
``final`` (the release figures only, docs/evaluation.md) draws a fresh mug every
episode from its own procedure, :func:`final_mug`, which shares no parameter
with train or test: walls of 6, 7, 9 or 10 sides (every training and test mug
has 12 or 8, so no final mug is a rescaling of any of them), and its own ranges
of size, wall, floor, flare, handles and their span.

The oracle picks the cube (jaws across whichever pair of faces keeps the
fingers clear of the mug) and places it over the mug's axis. The base's
``place_height`` takes the highest point under the whole jaw span, which over a
mug is the rim, so the cube is released 5 mm above the rim and drops in; no
special release height is needed. A scene is infeasible (``self.feasible``
false after reset) when the mug did not stand upright after settling, the
cube does not fit through the opening, or neither grasp of the cube keeps the
fingers off the mug. Spawning keeps the cube at least the mug's reach plus the
jaw's half-span from the mug's axis, so none were seen. Oracle success on
seeds 0-99: 100/100 on each of ``train``, ``test``, ``pose-train`` and
``pose-test`` (2 steps each), none infeasible; also 300/300 more test seeds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np
import pybullet

from shared.lattice import Action
from shared.sim.scene import IDENTITY, Part, Quaternion
from shared.tasks.base import Observation, StepResult
from shared.tasks.curriculum import Stage, load_stages
from shared.tasks.families import UNSEEN_CUBE, draw, object_stream, size_factor, unseen_container
from shared.tasks.sim_task import ObjectRole, SimTask, SimTaskConfig

STAGES: tuple[Stage, ...] = load_stages("cube_in_mug")
JITTER_PLAY = 0.004
"""Metres a jittered cube keeps clear of the opening's inner apothem, on its diagonal."""


@dataclass(frozen=True)
class MugShape:
    """A mug's geometry in metres: a polygonal wall on a round floor, with handles."""

    name: str
    radius: float
    """Outer radius (apothem of the wall polygon) at the foot."""
    height: float
    """Rim height above the table."""
    wall: float
    """Wall thickness."""
    floor: float
    """Floor thickness."""
    flare: float = 0.0
    """How much wider the rim's radius is than the foot's (a conical mug)."""
    sides: int = 12
    """Sides of the wall polygon."""
    handles: int = 1
    """0, 1, or 2 handles on opposite sides (along the mug's +x and -x)."""
    loop: bool = True
    """Handles are loops (two arms and a bar) rather than solid lugs."""
    reach: float = 0.035
    """How far a handle stands out from the wall."""
    handle_span: tuple[float, float] = (0.2, 0.8)
    """Heights of a handle's lower and upper arm, as fractions of the mug's height."""
    handle_thickness: float = 0.011

    def scaled(self, name: str, xy: float, z: float) -> MugShape:
        """The mug stretched by ``xy`` across and ``z`` along its axis."""
        return replace(
            self,
            name=name,
            radius=self.radius * xy,
            height=self.height * z,
            wall=self.wall * xy,
            floor=self.floor * z,
            flare=self.flare * xy,
            reach=self.reach * xy,
            handle_thickness=self.handle_thickness * xy,
        )

    def signature(self) -> tuple[float, ...]:
        """Shape up to separate x-y and z scalings (equal for rescalings of one mug)."""
        return tuple(
            round(v, 4)
            for v in (
                self.sides,
                self.handles,
                self.loop,
                self.wall / self.radius,
                self.flare / self.radius,
                self.reach / self.radius,
                self.handle_thickness / self.radius,
                self.floor / self.height,
                *self.handle_span,
            )
        )

    @property
    def inner_radius(self) -> float:
        """Inner apothem of the wall at the floor: the narrowest opening."""
        return self.radius - self.wall + self.flare * self.floor / self.height

    @property
    def reach_radius(self) -> float:
        """Radius of the circle about the axis that holds the whole mug."""
        outer = (self.radius + self.flare) / math.cos(math.pi / self.sides)
        return outer + (self.reach if self.handles else 0.0)

    @property
    def centre_height(self) -> float:
        """Height of the body frame (its centre of mass) above the mug's foot."""
        return 0.4 * self.height


def mug_parts(m: MugShape) -> list[Part]:
    """The primitives of a mug, in a frame on its axis ``centre_height`` above the foot."""
    dz = -m.centre_height
    tilt = math.atan2(m.flare, m.height)
    rim_outer = (m.radius + m.flare) / math.cos(math.pi / m.sides)
    half_side = rim_outer * math.tan(math.pi / m.sides) + 0.001  # segments overlap at corners
    half_len = math.hypot(m.height - m.floor, m.flare * (1 - m.floor / m.height)) / 2
    z_mid = (m.height + m.floor) / 2

    def wall_radius(z: float) -> float:
        """Apothem of the wall's mid-surface at height z."""
        return m.radius - m.wall / 2 + m.flare * z / m.height

    parts = [Part((m.radius, m.radius, m.floor / 2), (0.0, 0.0, m.floor / 2 + dz), cylinder=True)]
    for k in range(m.sides):
        phi = 2 * math.pi * k / m.sides
        r = wall_radius(z_mid)
        q = pybullet.getQuaternionFromEuler([0.0, tilt, phi])
        parts.append(
            Part(
                (m.wall / 2, half_side, half_len),
                (r * math.cos(phi), r * math.sin(phi), z_mid + dz),
                (q[0], q[1], q[2], q[3]),
            )
        )
    t = m.handle_thickness
    lo, hi = (f * m.height for f in m.handle_span)
    for h in range(m.handles):
        sign = 1.0 if h == 0 else -1.0
        if not m.loop:
            inner, outer = wall_radius(lo), wall_radius(hi) + m.wall / 2 + m.reach
            mid = ((outer - inner) / 2, t / 2, (hi - lo) / 2)
            parts.append(Part(mid, (sign * (outer + inner) / 2, 0.0, (lo + hi) / 2 + dz)))
            continue
        bar = wall_radius(hi) + m.wall / 2 + m.reach - t / 2
        parts.append(Part((t / 2, t / 2, (hi - lo + t) / 2), (sign * bar, 0.0, (lo + hi) / 2 + dz)))
        for z in (lo, hi):
            inner = wall_radius(z)
            parts.append(
                Part(((bar - inner) / 2, t / 2, t / 2), (sign * (bar + inner) / 2, 0.0, z + dz))
            )
    return parts


BASE_MUG = MugShape("base", radius=0.041, height=0.1, wall=0.006, floor=0.009)
"""The pybullet_data mug's dimensions (its mesh is unusable: see the module docstring)."""


def train_mugs(seed: int = 2019, n: int = 6) -> tuple[MugShape, ...]:
    """The fixed, seeded rescalings of the base mug used for training (paper §5.2)."""
    rng = np.random.default_rng(seed)
    return tuple(
        BASE_MUG.scaled(f"train-{i}", float(rng.uniform(0.85, 1.15)), float(rng.uniform(0.8, 1.2)))
        for i in range(n)
    )


TRAIN_MUGS = train_mugs()
TEST_MUGS = (
    MugShape("tumbler", 0.038, 0.11, 0.004, 0.01, flare=0.006, handles=0),
    MugShape(
        "espresso",
        0.036,
        0.06,
        0.005,
        0.007,
        reach=0.022,
        handle_span=(0.3, 0.75),
        handle_thickness=0.008,
    ),
    MugShape(
        "soup",
        0.055,
        0.075,
        0.007,
        0.01,
        handles=2,
        loop=False,
        reach=0.02,
        handle_span=(0.65, 0.9),
        handle_thickness=0.012,
    ),
    MugShape("conical", 0.032, 0.095, 0.005, 0.008, flare=0.018, reach=0.03),
    MugShape(
        "stoneware",
        0.047,
        0.09,
        0.012,
        0.014,
        reach=0.03,
        handle_span=(0.3, 0.7),
        handle_thickness=0.016,
    ),
    MugShape("octagonal", 0.042, 0.1, 0.006, 0.009, sides=8, reach=0.04),
    MugShape("travel", 0.037, 0.14, 0.005, 0.01, reach=0.03, handle_span=(0.1, 0.9)),
    MugShape("big-handle", 0.04, 0.085, 0.006, 0.009, reach=0.055, handle_span=(0.1, 0.85)),
)
"""Novel shapes for the test split: none is a rescaling of the base mug."""

FINAL_SIDES = (6, 7, 9, 10)
"""Wall polygons of the final split's mugs: none of the training (12) or test (12, 8)."""


def final_mug(rng: np.random.Generator) -> MugShape:
    """A mug of the sealed final split, drawn from ``rng`` (module docstring).

    Every draw fits the 3 cm cube through its opening (inner apothem >= 27 mm), stays
    within pybullet's 16 children (two handles are solid lugs), and has a scale-free
    signature unlike every training and test mug's (its side count)."""
    sides = int(rng.choice(FINAL_SIDES))
    radius = float(rng.uniform(0.033, 0.052))
    wall = float(rng.uniform(0.004, min(0.009, radius - 0.027)))
    handles = int(rng.integers(3))
    return MugShape(
        f"final-{sides}",
        radius=radius,
        height=float(rng.uniform(0.065, 0.125)),
        wall=wall,
        floor=float(rng.uniform(0.006, 0.012)),
        flare=float(rng.choice([0.0, float(rng.uniform(0.004, 0.012))])),
        sides=sides,
        handles=handles,
        loop=handles == 1 and bool(rng.integers(2)),
        reach=float(rng.uniform(0.02, 0.045)),
        handle_span=(float(rng.uniform(0.15, 0.4)), float(rng.uniform(0.6, 0.9))),
        handle_thickness=float(rng.uniform(0.008, 0.014)),
    )


class MugPose(NamedTuple):
    """The mug's centre and orientation, to tell whether a step moved it."""

    position: tuple[float, float, float]
    orientation: Quaternion


@dataclass(frozen=True)
class MovePenalty:
    """The penalty for a step that moved the mug (paper §5.2), and what counts as moved."""

    amount: float = 0.1
    """Reward subtracted for a step that moved the mug."""
    shift: float = 0.01
    """Metres the mug's centre may shift in a step before it counts as moved."""
    turn: float = 0.1
    """Radians the mug may turn in a step before it counts as moved."""

    def moved(self, start: MugPose, now: MugPose) -> bool:
        """Whether the mug shifted or turned past the tolerances between two poses."""
        shift = math.dist(now.position, start.position)
        dot = abs(float(np.dot(now.orientation, start.orientation)))
        turn = 2 * math.acos(min(1.0, dot))
        return shift > self.shift or turn > self.turn


@dataclass(frozen=True)
class CubeInMugConfig(SimTaskConfig):
    """cube-in-mug: object sizes, the mug-moved penalty and its thresholds."""

    cube_size: float = 0.03
    """Cube side in metres."""
    mug_mass: float = 0.3
    """Kilograms (a ceramic mug)."""
    move_penalty: MovePenalty = field(default_factory=MovePenalty)
    """What a step that moves the mug costs."""
    upright: float = 0.35
    """Largest tilt in radians of a mug the cube can be inside."""
    train_scales: tuple[tuple[float, float], tuple[float, float]] | None = (
        (0.7, 1.4),
        (0.6, 1.4),
    )
    """Ranges of the x-y and height scalings of the base mug from which every episode
    of a training split (``train`` and the pose splits) draws a fresh mug; ``None``
    draws one of the paper's six fixed rescalings, :data:`TRAIN_MUGS`, instead."""


class CubeInMug(SimTask):
    """Drop the cube into the mug; train mugs are rescalings, test mugs novel shapes."""

    cube = ObjectRole(0)
    mug = ObjectRole(1)

    name = "cube-in-mug"
    stages = STAGES

    def __init__(self, cfg: CubeInMugConfig | None = None) -> None:
        cfg = cfg or CubeInMugConfig()
        self.ccfg = self.staged(cfg, cfg.stage)
        self.mugs = TEST_MUGS if self.cfg.split == "test" else TRAIN_MUGS
        """The split's fixed mugs; unused by a training split with ``train_scales``."""
        self.mug_shape = self.mugs[0]
        self.cube_size = cfg.cube_size
        """This episode's cube side: the config's, or the unseen family's, times the jitter."""
        self.feasible = True
        self._mug_start = MugPose((0.0, 0.0, 0.0), IDENTITY)

    # -- scene --------------------------------------------------------------------

    def draw_objects(self, rng: np.random.Generator) -> tuple[MugShape, float]:
        """This episode's mug (:meth:`draw_mug`) and cube side; under ``objects="unseen"``
        a container and a cube of the unseen families instead, whatever the split (the
        poses stay the split's); each then times its own ``size_jitter``
        factor, the mug grown (or else the cube shrunk) so that the cube passes through the
        opening (shared.tasks.families)."""
        c = self.ccfg
        own = object_stream(rng, c.objects, c.size_jitter)
        # The split's mug is drawn even when set aside, so the poses drawn after pair.
        shape, cube = self.draw_mug(rng), c.cube_size
        if c.objects == "unseen":
            shape, cube = unseen_container(own, MugShape), draw(own, UNSEEN_CUBE)
        if c.size_jitter > 0:
            f = size_factor(own, c.size_jitter)
            cube *= size_factor(own, c.size_jitter)
            # The opening scales with the mug: one too small for the cube grows to take it
            # (within 1 + size_jitter), and only then is the cube made smaller.
            takes = (cube / math.sqrt(2) + JITTER_PLAY) / shape.inner_radius
            f = min(max(f, takes), 1 + c.size_jitter)
            shape = shape.scaled(shape.name, f, f)
            cube = min(cube, (shape.inner_radius - JITTER_PLAY) * math.sqrt(2))
        return shape, cube

    def draw_mug(self, rng: np.random.Generator) -> MugShape:
        """This episode's mug: one of the test shapes, one of the six fixed training
        rescalings, a fresh rescaling within ``train_scales``, or (split ``final``) a
        fresh :func:`final_mug`."""
        if self.cfg.split == "final":
            return final_mug(rng)
        scales = self.ccfg.train_scales
        if self.cfg.split == "test" or scales is None:
            return self.mugs[int(rng.integers(len(self.mugs)))]
        xy, z = (float(rng.uniform(lo, hi)) for lo, hi in scales)
        return BASE_MUG.scaled(f"drawn-{xy:.3f}x{z:.3f}", xy, z)

    def spawn(self, rng: np.random.Generator) -> None:
        shape, self.cube_size = self.draw_objects(rng)
        lat = self.lattice
        thetas = lat.thetas
        # The mug lies wholly inside the workspace; the cube far enough that the
        # jaws' span (52.5 mm half-length) around it never reaches the mug.
        inside = self.cfg.workspace.size / 2 - shape.reach_radius - 0.005
        apart = shape.reach_radius + 0.06 + self.cube_size / math.sqrt(2)
        for _ in range(10_000):
            i, j = rng.choice(lat.n_positions, size=2, replace=False)
            yaw_c = float(rng.choice(thetas))
            yaw_m = float(rng.choice(thetas)) + math.pi * float(rng.integers(2))
            # The cube's grid holds both: a quarter turn maps a grid onto itself, so either
            # grasp of the cube and the place over the mug at its angle lie on the lattice.
            grid = lat.positions[int(np.argmin(np.abs(thetas - yaw_c)))]
            if not self.in_lattice_region(float(grid[i, 0]), float(grid[i, 1])):
                continue
            xc, yc, yaw_c = self.spawn_pose(rng, float(grid[i, 0]), float(grid[i, 1]), yaw_c)
            xm, ym, yaw_m = self.spawn_pose(rng, float(grid[j, 0]), float(grid[j, 1]), yaw_m)
            if max(abs(xm), abs(ym)) > inside or math.hypot(xc - xm, yc - ym) < apart:
                continue
            if not self.in_lattice_region(xc, yc):
                continue  # moved off the lattice's square
            if self.accepts_pose(xc, yc, yaw_c) and self.accepts_pose(xm, ym, yaw_m):
                break
        else:
            raise RuntimeError("could not sample a cube-in-mug scene for this split")
        self.mug_shape = shape
        h = self.cube_size / 2
        cube = self.scene.add_box((h, h, h), float(xc), float(yc), yaw_c)
        mug = self.scene.add_compound(
            mug_parts(shape),
            float(xm),
            float(ym),
            shape.centre_height + 0.001,
            yaw_m,
            self.ccfg.mug_mass,
            (0.95, 0.95, 0.85, 1.0),
        )
        self.objects += [cube, mug]
        self.initial_poses += [(float(xc), float(yc), yaw_c), (float(xm), float(ym), yaw_m)]

    def reset(self, seed: int | None = None) -> Observation:
        obs = super().reset(seed)
        self._mug_start = self._mug_pose()
        self.feasible = self._feasible()
        return obs

    def step(self, action: Action) -> StepResult:
        self._mug_start = self._mug_pose()
        return super().step(action)

    def _mug_pose(self) -> MugPose:
        p, q = self.scene.client.getBasePositionAndOrientation(self.mug)
        return MugPose((p[0], p[1], p[2]), (q[0], q[1], q[2], q[3]))

    def _feasible(self) -> bool:
        upright = self.scene.tilt(self.mug) < 0.1
        fits = self.mug_shape.inner_radius > self.cube_size / math.sqrt(2) + 0.003
        return upright and fits and self.grasp_clear(self.cube, self.cube_size) is not None

    # -- success ------------------------------------------------------------------

    def mug_moved(self) -> bool:
        """Whether the mug shifted or turned past the tolerances since the step began."""
        return self.ccfg.move_penalty.moved(self._mug_start, self._mug_pose())

    def cube_in_mug(self) -> bool:
        """Whether the cube's centre lies inside the upright mug (module docstring)."""
        if self.scene.tilt(self.mug) > self.ccfg.upright:
            return False
        u, v, w = self.scene.position_in(self.cube, self.mug)
        m = self.mug_shape
        z = w + m.centre_height  # height above the mug's foot, along its axis
        radius = m.radius - m.wall + m.flare * max(z, 0.0) / m.height
        return math.hypot(u, v) < radius and m.floor < z < m.height

    def reward(self) -> tuple[float, bool]:
        r = -self.ccfg.move_penalty.amount if self.mug_moved() else 0.0
        if self.held is None and self.cube_in_mug():
            return r + 1.0, True
        return r, False

    # -- oracle ---------------------------------------------------------------------

    def oracle(self) -> Action:
        if self.held in self.distractors:
            return self.put_down()
        if self.held is None:
            return self.pick_clear(self.cube, self.cube_size)
        theta = self.gripper.tcp_pose().theta % math.pi
        if self.held == self.mug:  # put it back where it stood
            target = self.initial_poses[1][:2]
        else:
            mug, _ = self.scene.pose(self.mug)
            target = (float(mug[0]), float(mug[1]))
        return self.place_held_at(target, theta)


def make(**options: object) -> CubeInMug:
    """cube-in-mug with :class:`CubeInMugConfig` overrides (e.g. ``split="test"``)."""
    return CubeInMug(CubeInMugConfig(**options))  # type: ignore[arg-type]
