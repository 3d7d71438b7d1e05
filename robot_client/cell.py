"""The robot cell as a ``shared.robot.Robot``: arm and gripper behind small protocols.

:class:`CellRobot` takes top-down TCP poses in the workspace frame (what the
policy server returns and what ``shared.primitives`` command), checks them
against the cell's :class:`~robot_client.safety.Safety` limits, converts them
to the robot base frame through the calibration and hands them to an
:class:`Arm`. The UR5 over ur_rtde and the simulated twin are both an ``Arm``
and a :class:`Gripper`, so everything above this line is the same code for
both.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Protocol

import numpy as np

from robot_client.calibration import Calibration
from robot_client.frames import (
    Mat,
    matrix_to_pose_vector,
    pose_vector_to_matrix,
    tool_pose_of,
    top_down_matrix,
)
from robot_client.safety import SafetyError
from shared.robot import ToolPose


class Arm(Protocol):
    """A six-axis arm commanded in its base frame with UR pose vectors."""

    def set_tcp(self, offset: Sequence[float]) -> None:
        """Declare the TCP as ``offset`` [x, y, z, rx, ry, rz] in the flange frame."""
        ...

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        """Move the TCP to ``pose`` (base frame) in a straight line; blocks until there."""
        ...

    def tcp_pose(self) -> list[float]:
        """The measured TCP pose [x, y, z, rx, ry, rz] in the base frame."""
        ...

    def can_reach(self, poses: Sequence[Sequence[float]]) -> bool:
        """Whether straight moves through ``poses`` (base frame) in turn, from where the
        arm is, lie within its reach and its controller's limits; nothing moves."""
        ...


class Gripper(Protocol):
    """A parallel-jaw gripper that reports whether it holds something."""

    def open(self) -> None:
        """Open fully (blocking)."""
        ...

    def close(self) -> None:
        """Close under the force limit until the fingers stop (blocking)."""
        ...

    def holding(self) -> bool:
        """True when the last close stopped on an object."""
        ...


class CellRobot:
    """A calibrated arm and gripper; a ``shared.robot.Robot`` in the workspace frame."""

    def __init__(self, arm: Arm, gripper: Gripper, calibration: Calibration) -> None:
        self.arm = arm
        self.gripper = gripper
        self.cal = calibration
        self.safety = calibration.make_safety()
        self.speed = calibration.motion.speed
        """TCP speed of every move (m/s); checked against the limits at each move."""
        self.acceleration = calibration.motion.acceleration
        self.carry_speed, self.carry_acceleration = calibration.motion.carry()
        """TCP speed and acceleration of a move while the gripper holds an object."""
        self.carrying = False
        """Whether the last gripper command left an object in the jaws (set by close and open)."""
        self._base_from_ws = calibration.base_from_workspace()
        self._ws_from_base = np.linalg.inv(self._base_from_ws)
        arm.set_tcp(list(calibration.tool.offset))

    def base_pose(self, pose: ToolPose) -> list[float]:
        """The UR pose vector in the base frame of a top-down workspace pose."""
        return matrix_to_pose_vector(self._base_from_ws @ top_down_matrix(pose))

    def motion(self) -> tuple[float, float]:
        """(speed, acceleration) of the next move: the carry pair while holding an object."""
        if self.carrying:
            return self.carry_speed, self.carry_acceleration
        return self.speed, self.acceleration

    def check_motion(self) -> None:
        """Raise SafetyError unless both the free and the carry motion are within the limits."""
        self.safety.check_motion(self.speed, self.acceleration)
        self.safety.check_motion(self.carry_speed, self.carry_acceleration)

    def move_to(self, pose: ToolPose) -> None:
        """Check, convert and execute a straight TCP move to ``pose`` (workspace frame)."""
        self.safety.check_pose(pose)
        speed, acceleration = self.motion()
        self.safety.check_motion(speed, acceleration)
        self.arm.move_linear(self.base_pose(pose), speed, acceleration)

    def can_reach(self, poses: Sequence[ToolPose]) -> bool:
        """Whether moves through ``poses`` (workspace frame) in turn pass the safety limits
        and lie within the arm's reach; plans only, nothing moves."""
        try:
            for pose in poses:
                self.safety.check_pose(pose)
            self.check_motion()
        except SafetyError:
            return False
        return self.arm.can_reach([self.base_pose(p) for p in poses])

    def tcp_matrix(self) -> Mat:
        """The measured 4x4 TCP pose in the workspace frame."""
        out: Mat = self._ws_from_base @ pose_vector_to_matrix(self.arm.tcp_pose())
        return out

    def tcp_pose(self) -> ToolPose:
        return tool_pose_of(self.tcp_matrix())

    def open(self) -> None:
        self.gripper.open()
        self.carrying = False

    def close(self) -> None:
        self.gripper.close()
        self.carrying = self.gripper.holding()

    def holding(self) -> bool:
        return self.gripper.holding()
