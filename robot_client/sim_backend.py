"""The simulated cell: the UR5 twin and a wrist depth camera behind the client's protocols.

A simulated task (``shared.tasks``, built with ``robot="ur5"``) supplies the
scene, the objects and the success test; the client drives it exactly as it
drives the real arm. :class:`SimArm` takes base-frame UR pose vectors, as
``URArm`` does, and turns them into the twin's workspace-frame moves through
the twin's own base placement; :class:`SimWristCamera` renders depth from the
camera's true mount on the flange (the hand-eye pose of the sim calibration,
``calibration.sim.toml``). The loop in between works out the camera pose from
the arm's measured TCP and the calibration, as on the real robot, so a frame
mistake there shows up in the stitched heightmap.

pybullet is imported only by :func:`make_sim_cell`'s modules, never by the UR path.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from robot_client.calibration import Calibration, CalibrationError
from robot_client.cell import CellRobot
from robot_client.frames import (
    Mat,
    matrix_to_pose_vector,
    pose_vector_to_matrix,
    tilt,
    tool_pose_of,
    yaw_transform,
)
from robot_client.loop import StepOutcome
from robot_client.safety import MotionAborted
from shared.camera import Intrinsics, Pose3

if TYPE_CHECKING:
    from shared.heightmap import Heightmap
    from shared.sim.gaps import Gap
    from shared.sim.sensor import SensorEpisode
    from shared.sim.ur5 import UR5Twin
    from shared.tasks.sim_task import SimTask

FRAME_TOL = 1e-6
"""Metres (and radians) by which the sim calibration may differ from the twin's placement."""
MAX_TILT = 1e-3
"""Radians a commanded TCP may lean from straight down: the twin plans top-down moves only."""


RATED_TCP_SPEED = 1.0
"""m/s: the UR5's largest TCP speed. A move asked for at a fraction of it turns the tool
and the joints at that fraction of the twin's rotation and joint-speed limits too, as a
slowed moveL does; at the sim calibration's full speed the limits are the twin's own."""


PATH_RESOLUTION = 0.01
"""Metres between the IK waypoints of the twin's straight lines. IK dominates a simulated
step; between waypoints the joints interpolate, so a straight line bows by well under a
millimetre at this spacing (the twin's default, 2 mm, is for its own physics tests)."""


class SimArm:
    """The UR5 twin as an ``Arm``: base-frame pose vectors in, straight TCP lines out."""

    def __init__(self, twin: UR5Twin, path_resolution: float = PATH_RESOLUTION) -> None:
        self.twin = twin
        twin.cfg = replace(twin.cfg, path_resolution=path_resolution)
        cfg = twin.cfg
        self._rated = cfg
        """The twin's own limits, which a slower move scales down from."""
        self._ws_from_base = yaw_transform(cfg.base_position, cfg.base_yaw)
        self._base_from_ws: Mat = np.linalg.inv(self._ws_from_base).astype(np.float64)

    @property
    def base_from_workspace(self) -> Mat:
        """Where the twin's base puts the workspace frame."""
        return self._base_from_ws

    def set_tcp(self, offset: Sequence[float]) -> None:
        want = [0.0, 0.0, self.twin.tool_length, 0.0, 0.0, 0.0]
        if max(abs(a - b) for a, b in zip(offset, want, strict=True)) > FRAME_TOL:
            raise CalibrationError(
                f"tool.offset {list(offset)} does not match the twin's gripper {want}"
            )

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        m = self._ws_from_base @ pose_vector_to_matrix(pose)
        if tilt(m) > MAX_TILT:
            raise MotionAborted(f"the twin moves top-down only; pose {list(pose)} is tilted")
        rated = self._rated
        scale = min(1.0, speed / RATED_TCP_SPEED)
        self.twin.cfg = replace(
            self.twin.cfg,
            tcp_speed=speed,
            tcp_accel=acceleration,
            rot_speed=rated.rot_speed * scale,
            joint_speed=tuple(w * scale for w in rated.joint_speed),  # type: ignore[arg-type]
        )
        try:
            self.twin.move_to(tool_pose_of(m))
        except ValueError as err:  # out of reach or past a joint limit, before moving
            raise MotionAborted(str(err)) from None

    def tcp_pose(self) -> list[float]:
        return matrix_to_pose_vector(self._base_from_ws @ self.twin.tcp_matrix(self.twin.joints()))

    def can_reach(self, poses: Sequence[Sequence[float]]) -> bool:
        """The twin plans the straight lines through its joint limits (``UR5Twin.reachable``)."""
        targets = [self._ws_from_base @ pose_vector_to_matrix(p) for p in poses]
        if any(tilt(m) > MAX_TILT for m in targets):
            return False
        return self.twin.reachable([tool_pose_of(m) for m in targets])


WRIST_RENDERER = "tiny"
"""The twin's wrist views render with TinyRenderer: the arm's own links cut the
camera's near plane, which sends the raster renderer to its whole-view slab test
(measured on stack-3 and cube-in-mug at 320 x 240: 95-136 ms a view against 13 ms,
the two agreeing on every pixel within 1 mm)."""


class SimWristCamera:
    """A depth camera fixed to the twin's flange at ``flange_from_camera``.

    With ``task`` given, its sensor model (``SimTaskConfig.sensor``) reads each view,
    and the episode's calibration error moves the true camera off the calibrated one
    (``shared.sim.sensor.true_camera``): the loop still places the views where the
    calibration says, as a miscalibrated cell would. ``mount_error`` (a ``--gap``'s,
    ``shared.sim.gaps``) moves the camera's mount itself off ``flange_from_camera``, the
    same way in every episode: a persistent hand-eye calibration error.
    """

    def __init__(
        self,
        twin: UR5Twin,
        intrinsics: Intrinsics,
        flange_from_camera: Mat,
        task: SimTask | None = None,
        mount_error: SensorEpisode | None = None,
    ) -> None:
        self.twin = twin
        self.intrinsics = intrinsics
        self.flange_from_camera = flange_from_camera
        """The mount the calibration gives; the camera is there unless ``mount_error``."""
        self.task = task
        self.mount_error = mount_error

    def pose(self) -> Pose3:
        """world_from_camera where the camera truly is now."""
        m = self.twin.flange_matrix(self.twin.joints()) @ self.flange_from_camera
        u, _, vt = np.linalg.svd(m[:3, :3])
        pose = Pose3(u @ vt, m[:3, 3])
        if self.mount_error is None:
            return pose
        from shared.sim.sensor import true_camera

        return true_camera(pose, self.intrinsics, self.mount_error)[0]

    def capture(self) -> NDArray[np.float32]:
        from shared.sim.camera import render_view

        task = self.task
        renderer = WRIST_RENDERER
        reader = None if task is None else task.scene.shape_reader
        if task is None or task.sensor is None:
            return render_view(self.twin.c, self.intrinsics, self.pose(), renderer, reader)
        from shared.sim.sensor import read_depth, true_camera
        from shared.stitching import View

        pose, intr = true_camera(self.pose(), self.intrinsics, task.sensor_episode)
        depth = render_view(self.twin.c, intr, pose, renderer, reader)
        return read_depth(View(depth, intr, pose), task.sensor, task.sensor_episode, task.noise_rng)


class SimEpisodes:
    """Scene resets and success judgement from the simulated task's ground truth; a
    ``gap`` (``shared.sim.gaps``) gives every movable body its mass and friction at
    each reset."""

    def __init__(self, task: SimTask, gap: Gap | None = None) -> None:
        self.task = task
        self.gap = gap

    def reset(self, seed: int | None) -> None:
        task = self.task
        task.reset(seed=seed)
        if self.gap is not None:
            self.gap.apply_dynamics(task.scene.client, task.bodies)

    def started(self, hm: Heightmap) -> None:
        pass

    def after_step(
        self, executed: bool, holding: bool = False, look: Callable[[], Heightmap] | None = None
    ) -> StepOutcome:
        """Settles the scene, then the task's own test (the fingers' contacts say what
        they hold; ``holding`` and ``look`` are not needed)."""
        task = self.task
        if executed:
            task.scene.settle(task.bodies, max_steps=240)
        # The task's success test reads which body the fingers hold: a distractor too,
        # which the arm then carries as it would on a real table.
        touching = [b for b in task.bodies if task.gripper.contacts(b)]
        task.hold(touching[0] if touching and task.gripper.holding() else None)
        reward, done = task.reward()
        held = (
            "" if task.held is None else "distractor" if task.held in task.distractors else "object"
        )
        return StepOutcome(reward, done, done and reward > 0, held)

    def close(self) -> None:
        self.task.close()


@dataclass
class SimCell:
    """Everything the loop needs from a simulated cell."""

    robot: CellRobot
    camera: SimWristCamera
    episodes: SimEpisodes
    gap: str = "none"
    """The ``shared.sim.gaps`` condition the twin plays."""

    def close(self) -> None:
        self.episodes.close()


def make_sim_cell(
    task: str, calibration: Calibration, gap: str = "none", **task_options: Any
) -> SimCell:
    """The UR5 twin in ``task``'s scene, checked against ``calibration``, playing ``gap``
    (``shared.sim.gaps``: its pads when the twin is built, its hand-eye error on the
    camera's mount, its dynamics at each reset; TaskConfigError for an unknown one)."""
    from shared.sim.gaps import gap_named
    from shared.tasks import TASKS, TaskConfigError, make_task
    from shared.tasks.sim_task import SimTask, SimTaskConfig

    spec = TASKS.get(task)
    if spec is not None and not spec.simulated:
        raise TaskConfigError(f"{task} is not a simulated task; the sim backend needs one")
    try:
        played = gap_named(gap)
    except ValueError as err:
        raise TaskConfigError(str(err)) from None
    if played.changes_gripper:
        base = task_options.get("gripper", SimTaskConfig().gripper)
        task_options = {**task_options, "gripper": played.gripper(base)}
    sim = make_task(task, robot="ur5", **task_options)
    assert isinstance(sim, SimTask) and sim.arm is not None
    try:
        _check_matches(calibration, sim)
        arm = SimArm(sim.arm)
        if np.abs(arm.base_from_workspace - calibration.base_from_workspace()).max() > FRAME_TOL:
            raise CalibrationError(
                "workspace.origin/yaw must place the workspace where the twin's base sees it: "
                f"origin {arm.base_from_workspace[:3, 3].round(6).tolist()}, yaw "
                f"{math.atan2(arm.base_from_workspace[1, 0], arm.base_from_workspace[0, 0]):.6f}"
            )
        camera = SimWristCamera(
            sim.arm,
            calibration.camera.intrinsics(),
            pose_vector_to_matrix(calibration.hand_eye.pose),
            sim,
            played.camera_error() if played.changes_camera else None,
        )
        # The twin's 2F-85-sized gripper is a ``Gripper`` as it is.
        robot = CellRobot(arm, sim.gripper, calibration)
    except Exception:
        sim.close()
        raise
    return SimCell(robot, camera, SimEpisodes(sim, played), gap)


def _check_matches(cal: Calibration, sim: SimTask) -> None:
    ws = sim.cfg.workspace
    if (
        abs(cal.workspace.size - ws.size) > FRAME_TOL
        or abs(cal.workspace.pixel_size - ws.pixel_size) > FRAME_TOL
    ):
        raise CalibrationError(
            f"workspace size {cal.workspace.size} m / pixel {cal.workspace.pixel_size} m must "
            f"match the simulated task's {ws.size} m / {ws.pixel_size} m"
        )
