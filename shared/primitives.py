"""Pick and place motion primitives, written once for every :class:`Robot`.

Each is a straight approach: move above the pose, descend in a line to the
grasp or release height, close or open, retreat straight up (paper §5: "a
single collision free motion followed by an opening or closing motion").
"""

from __future__ import annotations

from dataclasses import dataclass

from shared.robot import Robot, ToolPose


@dataclass(frozen=True)
class PrimitiveConfig:
    """Heights of the approach and retreat."""

    approach: float = 0.10
    """Metres above the grasp/release height to start the descent."""
    travel_z: float = 0.25
    """Height of the TCP for moves between poses."""


def _above(z: float, cfg: PrimitiveConfig) -> float:
    return max(cfg.travel_z, z + cfg.approach)


def pick(robot: Robot, pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> bool:
    """Grasp at ``pose``; returns whether the gripper holds something afterwards."""
    robot.open()
    robot.move_to(pose._replace(z=_above(pose.z, cfg)))
    robot.move_to(pose)
    robot.close()
    robot.move_to(pose._replace(z=_above(pose.z, cfg)))
    return robot.holding()


def place(robot: Robot, pose: ToolPose, cfg: PrimitiveConfig = PrimitiveConfig()) -> None:
    """Release whatever is held at ``pose`` and retreat."""
    robot.move_to(pose._replace(z=_above(pose.z, cfg)))
    robot.move_to(pose)
    robot.open()
    robot.move_to(pose._replace(z=_above(pose.z, cfg)))
