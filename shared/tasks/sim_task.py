"""The common machinery of the pybullet tasks: scene, gripper, primitives, splits.

A task subclass says what to spawn (:meth:`SimTask.spawn`), when it is solved
(:meth:`SimTask.reward`) and how to solve it from ground truth
(:meth:`SimTask.oracle`); this base runs the pick/place primitives with the
floating gripper, heights taken from the heightmap under the footprint as on
the robot. An action that carries its height (``Action.z``: the policy server's,
through the twin) is executed at that height, as the arm does; one without it
gets the height from the heightmap the policy saw (docs/contracts.md).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from typing import Any, TypeVar

import numpy as np

from shared.code_hash import check_release_key
from shared.footprint import Footprint, held_below, pick_height, place_height
from shared.geometry import held_tcp_xy
from shared.heightmap import Heightmap
from shared.lattice import Action, Lattice, action_to_index, index_to_action
from shared.primitives import PrimitiveConfig, approach_pose, carry_angle, pick, place
from shared.profiling import OFF, Sections
from shared.robot import Robot, ToolPose
from shared.seeding import in_stream
from shared.sim.distractors import place_distractors
from shared.sim.gripper import FloatingGripper, GripperConfig
from shared.sim.scene import PARK_Z, Scene, WorkspaceConfig
from shared.sim.sensor import (
    SENSORS,
    Sensor,
    SensorEpisode,
    draw_episode,
    sense,
    sensor_preset,
)
from shared.sim.ur5 import UR5Twin
from shared.tasks.base import SPLITS, Observation, StepResult, check_finite_action
from shared.tasks.curriculum import Stage
from shared.tasks.families import OBJECT_SETS, SIZE_JITTER_LIMIT, VARIED_TASKS

OBSERVATIONS = ("fast", "stitched")
ON_TABLE = 0.005
"""Metres above the table within which a body's lowest point counts as standing on it."""
ROBOTS = ("floating", "ur5")


@dataclass(frozen=True)
class SimTaskConfig:
    """What every pybullet task shares."""

    split: str = "train"
    """One of SPLITS."""
    release_key: str = ""
    """Unseals split ``final``: this tree's code hash (``shared.code_hash``), which only
    benchmarks/release.py hands over (docs/evaluation.md); ignored by the other splits."""
    max_steps: int = 10
    """Episode step limit."""
    workspace: WorkspaceConfig = field(default_factory=WorkspaceConfig)
    """The table region the heightmap covers."""
    crop_size: int = 24
    """Deictic patch side in pixels (12 cm at 5 mm/px)."""
    pixel_size: float = 0.0
    """Metres per heightmap pixel, replacing the workspace's; 0 keeps it (5 mm). The
    patch side is ``crop_size`` pixels whatever the pixel (training scales it:
    ``deictic train --pixel-size``)."""
    lattice_margin: float = 0.04
    """Distance from the workspace edge to the outermost lattice positions."""
    positions: int = 29
    """Lattice positions per side."""
    orientations: int = 16
    """Lattice orientations over [0, pi)."""
    rotated_lattice: bool = False
    """Positions rotate with each orientation, a whole number of pixels apart: the action
    set that dense evaluation of every action needs (shared.learning.dense). Corner
    positions of turned orientations can fall outside the workspace (no-op steps)."""
    robot: str = "floating"
    """'floating' (training: the gripper alone, free-space moves are jumps) or 'ur5'
    (evaluation as on the robot: the UR5 twin moves every path through IK)."""
    observation: str = "fast"
    """'fast' (orthographic render) or 'stitched' (four perspective depth views)."""
    sensor: str = "none"
    """Depth sensor model of the stitched path's views, a ``shared.sim.sensor`` preset:
    'none' (true depth), 'legacy' (the structured-light ``DepthNoise``), 'd415' or
    'd435' (holes, flying pixels, range noise, quantisation, per-episode calibration
    error: docs/sensor.md), 'calibration' (true depth, 3 mm and 1 degree of hand-eye
    error) or 'd435-miscalibrated' (both)."""
    clean: bool | None = None
    """Run ``shared.cleaning.clean_heightmap`` on the stitched heightmap with its mask;
    None: with every sensor preset but 'none' and 'legacy' (which stay as they were)."""
    off_lattice: bool = False
    """Off-lattice test condition: objects spawn at continuous poses, as on a real table,
    each drawn lattice pose moved by up to half a lattice step in x and y and half an
    orientation step in yaw (uniformly); the lattice and the success test are unchanged."""
    distractors: int = 0
    """Distractor objects on the table besides the task's own: real bodies from a family
    of shapes and sizes that the gripper can grasp, carry, push and knock over
    (robustness axis, docs/robustness.md)."""
    objects: str = "nominal"
    """'nominal' (the split's own objects), 'varied' (a training family around them, for
    domain randomisation; the tasks of ``families.VARIED_TASKS``) or 'unseen': each
    episode's objects drawn from generated families with held-out parameters that no split
    trains on (robustness axis, docs/robustness.md)."""
    size_jitter: float = 0.0
    """Every object's size multiplied per episode by a factor drawn uniformly from
    [1 - size_jitter, 1 + size_jitter], within the gripper's reach (robustness axis;
    0.15 is the ±15 % axis)."""
    stage: int = 0
    """Curriculum stage (1-based) of a task with a stage table (``shared/tasks/curricula``);
    0, the default, is the last stage: the full task."""
    physics: bool = True
    """False builds the task's layout only (lattice, patch, stages, heightmap grid) and
    no simulator: what ``shared.tasks.task_layout`` reads; such a task cannot reset."""
    randomize: bool = False
    """Domain randomisation: friction and mass of every object drawn per episode."""
    friction_range: tuple[float, float] = (0.6, 1.2)
    mass_range: tuple[float, float] = (0.5, 2.0)
    """Multipliers of each object's mass under ``randomize``."""
    size_range: tuple[float, float] = (0.9, 1.1)
    """Multipliers of object sizes under ``randomize`` (tasks apply them via size_factor)."""
    gripper: GripperConfig = field(default_factory=GripperConfig)
    floating_drive: tuple[float, float] | None = (0.5, 1.5)
    """Finger and palm speeds in m/s of the floating gripper (``robot='floating'``),
    which train faster than the 2F-85's 0.15 m/s fingers, as its free-space jumps do
    (every task's oracle still solves 100 of 100 episodes: docs/notebook/benchmarks.md);
    None keeps the gripper config's. The UR5 twin always drives at the config's."""
    primitive: PrimitiveConfig = field(
        default_factory=lambda: PrimitiveConfig(approach=0.06, travel_z=0.0)
    )
    """Free-space moves are jumps in simulation, so only the last 6 cm are driven."""

    def __post_init__(self) -> None:
        if self.split not in SPLITS:
            raise ValueError(f"unknown split {self.split!r}; choose from {', '.join(SPLITS)}")
        if self.split == "final":
            check_release_key(self.release_key)
        if self.robot not in ROBOTS:
            raise ValueError(f"robot must be one of {ROBOTS}, got {self.robot!r}")
        if self.observation not in OBSERVATIONS:
            raise ValueError(f"observation must be one of {OBSERVATIONS}, got {self.observation!r}")
        if self.sensor not in SENSORS:
            raise ValueError(f"unknown sensor {self.sensor!r}; choose from {', '.join(SENSORS)}")
        if self.distractors < 0:
            raise ValueError(f"distractors must be >= 0, got {self.distractors}")
        if self.objects not in OBJECT_SETS:
            raise ValueError(
                f"unknown objects {self.objects!r}; choose from {', '.join(OBJECT_SETS)}"
            )
        if not 0.0 <= self.size_jitter < SIZE_JITTER_LIMIT:
            raise ValueError(
                f"size_jitter must be in [0, {SIZE_JITTER_LIMIT}), got {self.size_jitter}"
            )
        if self.sensor != "none" and self.observation != "stitched":
            raise ValueError(f"sensor {self.sensor!r} needs observation='stitched'")

    @property
    def cleans(self) -> bool:
        """Whether the stitched path runs the cleaning step (``clean``)."""
        return self.clean if self.clean is not None else self.sensor not in ("none", "legacy")


C = TypeVar("C", bound=SimTaskConfig)


def stage_config(cfg: C, stages: tuple[Stage, ...], stage: int, task: str) -> tuple[Stage, C]:
    """Curriculum stage ``stage`` (1-based) of ``stages`` and ``cfg`` with its lattice.

    The lattice has the stage's side x side positions and orientations, ``step`` apart
    about the centre when the stage gives a step, else over the task's whole lattice
    region. A stage whose lattice is the task's own leaves ``cfg`` as it was.
    """
    stage = stage or len(stages)
    if not 1 <= stage <= len(stages):
        raise ValueError(f"{task} has stages 1-{len(stages)}, got {stage}")
    s = stages[stage - 1]
    full = cfg.workspace.size - 2 * cfg.lattice_margin
    margin = cfg.lattice_margin
    if s.step is not None:
        span = (s.side - 1) * s.step
        if span > full + 1e-9:
            raise ValueError(f"{task} stage {stage}: {s.side} positions {s.step} m apart overflow")
        if span < full - 1e-9:
            margin = (cfg.workspace.size - span) / 2
    return s, replace(cfg, positions=s.side, orientations=s.orientations, lattice_margin=margin)


def pose_train_region(x: float, y: float, theta: float) -> bool:
    """The pose-train split: left half of the workspace, yaw in [0, 45) degrees (mod 180)."""
    return x < 0 and (theta % math.pi) < math.pi / 4


class ObjectRole:
    """A task's object by its role, e.g. ``cube = ObjectRole(0)``: the body id of
    ``task.objects[index]`` in this episode's scene."""

    def __init__(self, index: int) -> None:
        self.index = index

    def __get__(self, task: SimTask, owner: type | None = None) -> int:
        return task.objects[self.index]


class SimTask:
    """Base of the pybullet pick-and-place tasks (see module docstring)."""

    name = "sim"
    stages: tuple[Stage, ...] | None = None
    """The task's curriculum stage table, for tasks that have one (the trainer advances
    through it, ``stage`` in the task's config picks one)."""
    sections: Sections = OFF
    """Times the observation of each step when a profile sets a live one."""

    def staged(self, cfg: C, stage: int) -> C:
        """Build the task at curriculum ``stage``: sets :attr:`stage`, initialises the
        base with ``cfg`` on that stage's lattice, and returns that config."""
        assert self.stages is not None, f"{self.name} has no curriculum"
        self.stage, staged = stage_config(cfg, self.stages, stage, self.name)
        SimTask.__init__(self, staged)
        return staged

    def __init__(self, cfg: SimTaskConfig) -> None:
        if cfg.objects == "varied" and self.name not in VARIED_TASKS:
            with_one = ", ".join(VARIED_TASKS)
            raise ValueError(f"{self.name} has no varied object family; tasks with one: {with_one}")
        if cfg.pixel_size:
            cfg = replace(cfg, workspace=replace(cfg.workspace, pixel_size=cfg.pixel_size))
        self.cfg = cfg
        self.max_steps = cfg.max_steps
        self.crop_size = cfg.crop_size
        span = cfg.workspace.size - 2 * cfg.lattice_margin
        n = cfg.positions
        step = span / max(n - 1, 1)
        if cfg.rotated_lattice:
            ps = cfg.workspace.pixel_size
            step = max(1, round(step / ps)) * ps
            self.lattice = Lattice.rotated_grid(n, n, step, n_orientations=cfg.orientations)
        else:
            self.lattice = Lattice.grid(n, n, step, n_orientations=cfg.orientations)
        self.lattice_step = self.lattice.step
        """Distance between neighbouring lattice positions."""
        self.footprint = Footprint(jaws=cfg.gripper.jaws)
        self.objects: list[int] = []
        self.distractors: list[int] = []
        """This episode's distractor bodies (``cfg.distractors`` of them, or fewer where the
        table had no free spot: ``shared.sim.distractors``)."""
        if not cfg.physics:
            return  # the layout only: no pybullet client
        self.scene = Scene(cfg.workspace)
        self.gripper = FloatingGripper(self.scene.client, self._gripper_config())
        self.arm = UR5Twin(self.scene.client, gripper=self.gripper) if cfg.robot == "ur5" else None
        self.robot: Robot = self.arm if self.arm is not None else self.gripper
        # On the arm every move is driven, so the primitives start from travel height.
        self.primitive = cfg.primitive if self.arm is None else PrimitiveConfig()
        self.initial_poses: list[tuple[float, float, float]] = []
        """(x, y, yaw) each object was spawned at, this episode."""
        self.held: int | None = None
        self.held_from: tuple[float, float] | None = None
        """(x, y) the held object was lifted from: where it lay, wherever the hand has
        taken it since (:meth:`hold`)."""
        self._held_below = 0.0
        self._grasp_theta: float | None = None
        """The jaw angle (rad) of the last pick or place of what is held: the grasp."""
        self._rng = np.random.default_rng()
        self._noise_rng = np.random.default_rng()
        self._sensor = sensor_preset(cfg.sensor)
        self._sensor_episode = SensorEpisode.exact()
        """This episode's calibration error and dark surfaces (drawn at reset)."""
        self._steps = 0
        self.scene_hash = ""
        self._park()
        self._last = self._observe()

    def _gripper_config(self) -> GripperConfig:
        cfg = self.cfg
        if cfg.robot != "floating" or cfg.floating_drive is None:
            return cfg.gripper
        finger, palm = cfg.floating_drive
        return replace(cfg.gripper, finger_speed=finger, palm=replace(cfg.gripper.palm, speed=palm))

    # -- what subclasses provide ----------------------------------------------------

    def spawn(self, rng: np.random.Generator) -> None:
        """Create the episode's objects (append their ids to ``self.objects``)."""
        raise NotImplementedError

    def reward(self) -> tuple[float, bool]:
        """(reward, terminated) for the current scene after a step."""
        raise NotImplementedError

    def oracle(self) -> Action:
        """An action that makes progress, computed from the true object poses."""
        raise NotImplementedError

    # -- lattice ------------------------------------------------------------------

    def spawn_pose(
        self,
        rng: np.random.Generator,
        x: float,
        y: float,
        yaw: float,
        max_turn: float | None = None,
    ) -> tuple[float, float, float]:
        """The pose an object drawn at lattice pose (x, y, yaw) spawns at.

        On the lattice that pose itself; under ``off_lattice`` it is moved uniformly by up
        to half a lattice step in x and y and by up to ``max_turn`` in yaw (default: half
        an orientation step). Spawn loops test their constraints on the result, so
        spacing and workspace limits hold off the lattice too; draws come from the
        episode's stream, so a seed gives the same scene.
        """
        if not self.cfg.off_lattice:
            return x, y, yaw
        half, half_turn = self.lattice.half_cell
        turn = half_turn if max_turn is None else max_turn
        dx, dy = rng.uniform(-half, half, 2)
        return x + float(dx), y + float(dy), yaw + float(rng.uniform(-turn, turn))

    def in_lattice_region(self, x: float, y: float) -> bool:
        """Whether (x, y) lies in the square the lattice's positions span (the corners of a
        rotated lattice's turned grids lie outside it, some off the table)."""
        half = self.cfg.workspace.size / 2 - self.cfg.lattice_margin + 1e-6
        return abs(x) <= half and abs(y) <= half

    def lattice_action(self, action: Action) -> Action:
        """The action of this task's lattice nearest ``action``: the nearest orientation
        (mod pi), then the nearest position of that orientation's grid. An oracle passed
        through it is a policy restricted to the lattice."""
        return index_to_action(self.lattice, action_to_index(self.lattice, action, tol=math.inf))

    # -- episode ------------------------------------------------------------------

    def seed_for(self, seed: int) -> np.random.Generator:
        """The split's own random stream: the test and final splits never share seeds with
        train. The final split resets only from the final seed stream, and no other split
        from it (shared.seeding)."""
        final = self.cfg.split == "final"
        if final != in_stream(seed, "final"):
            raise ValueError(
                f"reset seed {seed}: the final seed stream is the final split's and only its"
            )
        salt = SPLITS.index(self.cfg.split) if self.cfg.split in ("test", "final") else 0
        return np.random.default_rng(np.random.SeedSequence([seed, salt]))

    def accepts_pose(self, x: float, y: float, theta: float) -> bool:
        """Whether an object pose belongs to this task's split."""
        if self.cfg.split == "pose-train":
            return pose_train_region(x, y, theta)
        if self.cfg.split == "pose-test":
            return not pose_train_region(x, y, theta)
        return True

    def reset(self, seed: int | None = None) -> Observation:
        if not self.cfg.physics:
            raise RuntimeError(f"{self.name} was built as a layout only (physics=False)")
        if seed is None and self.cfg.split == "final":
            raise ValueError("the final split resets only with a seed of the final stream")
        if seed is not None:
            self._rng = self.seed_for(seed)
            self._noise_rng = np.random.default_rng(np.random.SeedSequence([seed, 7919]))
            # A stream of its own, so the legacy preset's draws stay as they were.
            calib_rng = np.random.default_rng(np.random.SeedSequence([seed, 7919, 1]))
            self._sensor_episode = draw_episode(self._sensor, calib_rng)
        else:
            self._sensor_episode = draw_episode(self._sensor, self._noise_rng)
        self._clear()
        self.spawn(self._rng)
        self.spawn_distractors(self._rng)
        if self.cfg.randomize:
            self._randomize(self._rng)
        self.scene.settle(self.bodies)
        self._steps = 0
        self.scene_hash = self._hash_scene()
        return self._observe()

    def step(self, action: Action) -> StepResult:
        check_finite_action(action)
        self._steps += 1
        info: dict[str, Any] = {
            "invalid_action": False,
            "noop": False,
            "scene_hash": self.scene_hash,
        }
        hm = self._last.heightmap  # what the agent saw; nothing moved since
        if not self.cfg.workspace.contains(action.x, action.y):
            info["invalid_action"] = True
        elif action.effector == "pick" and self.held is None:
            self._pick(hm, action)
        elif action.effector == "place" and self.held is not None:
            self._place(hm, action)
        else:
            info["noop"] = True
        self._park()
        r, done = self.reward()
        info["success"] = done and r > 0
        truncated = not done and self._steps >= self.max_steps
        with self.sections("observe"):
            obs = self._observe()
        return StepResult(obs, r, done, truncated, info)

    @property
    def sensor(self) -> Sensor | None:
        """The stitched path's depth sensor (``cfg.sensor``'s preset; None: true depth)."""
        return self._sensor

    @property
    def sensor_episode(self) -> SensorEpisode:
        """This episode's calibration error and dark surfaces."""
        return self._sensor_episode

    @property
    def noise_rng(self) -> np.random.Generator:
        """The episode's stream of sensor noise (seeded at reset)."""
        return self._noise_rng

    def close(self) -> None:
        if self.cfg.physics:
            self.scene.close()

    # -- mechanics ------------------------------------------------------------------

    def _pick(self, hm: Heightmap, a: Action) -> None:
        # The action's own z is executed when it has one, as on the arm.
        z = pick_height(hm, a.x, a.y, a.theta, self.footprint) if a.z is None else a.z
        if self.arm is None:
            self.gripper.teleport(approach_pose(ToolPose(a.x, a.y, z, a.theta), self.primitive))
        if pick(self.robot, ToolPose(a.x, a.y, z, a.theta), self.primitive):
            # Task objects first: fingers that close on one and brush a distractor hold it.
            touching = [b for b in self.bodies if self.gripper.contacts(b)]
            if touching:
                self.hold(touching[0])
                self._grasp_theta = self.gripper.tcp_pose().theta
                self._held_below = held_below(hm, a.x, a.y, a.theta, z, self.footprint)
                return
        self.gripper.open()

    def hold(self, body: int | None) -> None:
        """Record what the fingers hold (None: nothing); a newly held object's (x, y) now
        is kept in :attr:`held_from`."""
        if body is not None and body != self.held:
            p, _ = self.scene.pose(body)
            self.held_from = (float(p[0]), float(p[1]))
        self.held = body

    @property
    def bodies(self) -> list[int]:
        """Every body on the table the gripper can move: the task's objects, then the
        distractors."""
        return self.objects + self.distractors

    def spawn_distractors(self, rng: np.random.Generator) -> None:
        """Put ``cfg.distractors`` distractors at free spots clear of the task's objects
        (``shared.sim.distractors``), drawn from ``rng`` after the task's own draws; fewer
        when the table has no room (``len(self.distractors)`` says how many). None
        draws nothing, so scenes without distractors are as they were."""
        if self.cfg.distractors:
            self.distractors = place_distractors(
                self.scene, rng, self.cfg.distractors, occupied=self.objects
            )

    def stands_on_table(self, body: int) -> bool:
        """Whether a body's lowest point (its AABB's floor) is within :data:`ON_TABLE` of the
        table: false for one resting on another body, a distractor included (every
        distractor is at least 15 mm tall)."""
        return float(self.scene.client.getAABB(body)[0][2]) < ON_TABLE

    def put_down(self) -> Action:
        """A place that puts what is held back where it was lifted from: what an oracle
        does with a distractor it picked by mistake."""
        if self.held_from is None:
            raise RuntimeError("put_down: nothing is held")
        return self.place_held_at(self.held_from, self.gripper.tcp_pose().theta % math.pi)

    def _place(self, hm: Heightmap, a: Action) -> None:
        if a.z is None:
            z = place_height(hm, a.x, a.y, a.theta, self._held_below, self.footprint)
        else:
            z = a.z
        theta = self.carry_angle(a.theta)
        if self.arm is None:
            self._carry_to(approach_pose(ToolPose(a.x, a.y, z, theta), self.primitive))
        place(self.robot, ToolPose(a.x, a.y, z, theta), self.primitive)
        if self.held is not None and not self.gripper.contacts(self.held):
            self.held = None
        # else the fingers stalled on it and it is still in the hand, turned with it to
        # theta; _park carries it.
        self._grasp_theta = theta
        self.scene.settle(self.bodies, max_steps=240)

    def grasp_clear(self, body: int, height: float) -> float | None:
        """A jaw angle across two faces of an upright box ``height`` tall that keeps the
        footprint off everything else: there the heightmap's pick height is the box's own."""
        p, yaw = self.scene.pose(body)
        hm = self._last.heightmap
        fp = self.footprint
        expected = max(height - fp.grasp_depth, fp.min_z)
        for theta in (yaw % math.pi, (yaw + math.pi / 2) % math.pi):
            if pick_height(hm, float(p[0]), float(p[1]), theta, fp) < expected + 0.005:
                return theta
        return None

    def pick_clear(self, body: int, height: float) -> Action:
        """Pick a box at a :meth:`grasp_clear` angle (along its yaw when there is none)."""
        p, yaw = self.scene.pose(body)
        theta = self.grasp_clear(body, height)
        return Action("pick", float(p[0]), float(p[1]), yaw % math.pi if theta is None else theta)

    def place_held_at(self, target: tuple[float, float], theta: float) -> Action:
        """A place that puts the held object's centre on ``target`` with the jaws at ``theta``."""
        if self.held is None:
            raise RuntimeError("place_held_at: nothing is held")
        tcp = self.gripper.tcp_pose()
        held, _ = self.scene.pose(self.held)
        x, y = held_tcp_xy(
            (tcp.x, tcp.y),
            tcp.theta,
            (float(held[0]), float(held[1])),
            target,
            self.carry_angle(theta),
        )
        return Action("place", x, y, theta)

    def carry_angle(self, theta: float) -> float:
        """The jaw angle a commanded ``theta`` ends at (``shared.primitives.carry_angle``:
        nearest the grasp while something is held, else nearest the jaws now)."""
        grasp = self._grasp_theta if self.held is not None else None
        return carry_angle(theta, self.gripper.tcp_pose().theta, grasp)

    def _carry_to(self, pose: ToolPose) -> None:
        """Jump the gripper, and what it holds, keeping their relative pose (sim shortcut).

        Turning the short way matters: after a jump of nearly half a turn the
        solver keeps finger contacts pointing the old way and the fingers can
        stall when they open.
        """
        c = self.scene.client
        pose = pose._replace(theta=self.carry_angle(pose.theta))
        if self.held is None:
            self.gripper.teleport(pose)
            return
        gp, gq = c.getBasePositionAndOrientation(self.gripper.body)
        op, oq = c.getBasePositionAndOrientation(self.held)
        inv_p, inv_q = c.invertTransform(gp, gq)
        rel_p, rel_q = c.multiplyTransforms(inv_p, inv_q, op, oq)
        self.gripper.teleport(pose)
        gp2, gq2 = c.getBasePositionAndOrientation(self.gripper.body)
        new_p, new_q = c.multiplyTransforms(gp2, gq2, rel_p, rel_q)
        c.resetBasePositionAndOrientation(self.held, new_p, new_q)
        c.resetBaseVelocity(self.held, [0, 0, 0], [0, 0, 0])
        c.performCollisionDetection()
        self.gripper.step(5)

    def _park(self) -> None:
        """Lift the gripper (and anything held) out of the camera's view volume."""
        if self.arm is not None:
            self.arm.home()
            if self.held is not None and not self.gripper.contacts(self.held):
                self.held = None
            return
        tcp = self.gripper.tcp_pose()
        self._carry_to(ToolPose(tcp.x, tcp.y, PARK_Z, tcp.theta))
        if self.held is not None and not self.gripper.contacts(self.held):
            self.held = None  # it slipped out on the way

    def size_factor(self, rng: np.random.Generator) -> float:
        """A size multiplier for a new object: 1 unless domain randomisation is on."""
        return float(rng.uniform(*self.cfg.size_range)) if self.cfg.randomize else 1.0

    def _randomize(self, rng: np.random.Generator) -> None:
        c = self.scene.client
        for b in self.bodies:
            mass = c.getDynamicsInfo(b, -1)[0]
            c.changeDynamics(
                b,
                -1,
                mass=mass * rng.uniform(*self.cfg.mass_range),
                lateralFriction=rng.uniform(*self.cfg.friction_range),
            )

    def _clear(self) -> None:
        for b in self.bodies:
            self.scene.remove(b)
        self.objects = []
        self.distractors = []
        self.initial_poses = []
        self.held = None
        self.gripper.open()
        self._park()

    def _observe(self) -> Observation:
        if self.cfg.observation == "stitched":
            episode, rng = self._sensor_episode, self._noise_rng
            got = self.scene.stitched_heightmap(
                sense=lambda views: sense(views, self._sensor, episode, rng)
            )
            hm = got.cleaned() if self.cfg.cleans else got.heightmap
        else:
            hm = self.scene.heightmap()
        self._last = Observation(hm, 1.0 if self.held is not None else 0.0)
        return self._last

    def _hash_scene(self) -> str:
        h = hashlib.sha256(f"{self.name}/{self.cfg.split}".encode())
        for b in self.bodies:
            pos, yaw = self.scene.pose(b)
            h.update(np.round([*pos, yaw], 4).tobytes())
        return h.hexdigest()[:16]
