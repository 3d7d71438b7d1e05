"""The robot interface that motion primitives drive: the sim twins and the real UR5.

Poses are tool-centre-point (TCP) poses in the workspace frame with the tool
pointing straight down at the table (the paper's top-down SE(2) actions plus
a height): (x, y, z) in metres, theta the jaw axis in radians. An
implementation on a real arm converts them to its base frame itself.
"""

from __future__ import annotations

from typing import NamedTuple, Protocol


class ToolPose(NamedTuple):
    """A top-down TCP pose in the workspace frame."""

    x: float
    y: float
    z: float
    theta: float


class Robot(Protocol):
    """What a pick or place primitive needs from an arm with a parallel-jaw gripper."""

    def move_to(self, pose: ToolPose) -> None:
        """Move the TCP to ``pose`` along a straight line (blocking)."""
        ...

    def open(self) -> None:
        """Open the gripper fully (blocking)."""
        ...

    def close(self) -> None:
        """Close the gripper under its force limit until it stops (blocking)."""
        ...

    def tcp_pose(self) -> ToolPose:
        """The current TCP pose."""
        ...

    def holding(self) -> bool:
        """True when the closed gripper has something between its fingers."""
        ...
