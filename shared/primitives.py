"""Pick and place motion primitives, written once for every :class:`Robot`.

Each is a straight approach: move above the pose, descend in a line to the
grasp or release height, close or open, retreat straight up (paper §5: "a
single collision free motion followed by an opening or closing motion").
The waypoints (:func:`waypoints`) and the jaw angle an action is executed at
(:func:`carry_angle`) are decided here for the simulator and the UR5 client alike.
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.geometry import equivalent_theta
from shared.robot import Robot, ToolPose


@dataclass(frozen=True)
class PrimitiveConfig:
    """Heights of the approach and retreat."""

    approach: float = 0.10
    """Metres above the grasp/release height to start the descent."""
    travel_z: float = 0.25
    """Height of the TCP for moves between poses."""


def approach_pose(pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> ToolPose:
    """The waypoint above ``pose`` where the descent starts and the retreat ends:
    ``approach`` above it, and never below ``travel_z``."""
    return pose._replace(z=max(cfg.travel_z, pose.z + cfg.approach))


def waypoints(pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> tuple[ToolPose, ...]:
    """The TCP poses a pick or place at ``pose`` visits, in order: above, at, above."""
    above = approach_pose(pose, cfg)
    return (above, pose, above)


def carry_angle(theta: float, now: float, grasp: float | None = None) -> float:
    """The jaw angle a commanded ``theta`` is executed at: its equal modulo pi nearest
    ``grasp``, the jaw angle of the grasp, while something is held, else nearest the
    jaw angle ``now``.

    The jaws are symmetric under pi, so turning the short way gives the same grasp;
    what the gripper holds turns by the same amount, which an oracle placing an
    off-centre object must use. The reference while holding is the grasp, not the
    wrist now: the UR5's wrist turns on its way home between a pick and a place.
    """
    return equivalent_theta(theta, now if grasp is None else grasp)


def pick(robot: Robot, pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> bool:
    """Grasp at ``pose``; returns whether the gripper holds something afterwards."""
    above, at, back = waypoints(pose, cfg)
    robot.open()
    robot.move_to(above)
    robot.move_to(at)
    robot.close()
    robot.move_to(back)
    return robot.holding()


def place(robot: Robot, pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> None:
    """Release whatever is held at ``pose`` and retreat."""
    above, at, back = waypoints(pose, cfg)
    robot.move_to(above)
    robot.move_to(at)
    robot.open()
    robot.move_to(back)
