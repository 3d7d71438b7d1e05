"""Rigid transforms between the workspace frame, the robot base frame and the tool.

Pure numpy, no robot. Universal Robots write a pose as six numbers
``[x, y, z, rx, ry, rz]``: a position in metres and a rotation vector (axis
times angle, radians); :func:`pose_vector_to_matrix` and
:func:`matrix_to_pose_vector` convert between that and 4x4 homogeneous
matrices. A top-down tool pose (``shared.robot.ToolPose``) has the tool z axis
pointing at the table and the tool x axis along the jaws' closing direction at
angle theta (docs/contracts.md); :func:`top_down_matrix` builds it, the same
rotation the UR5 twin uses.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from shared.robot import ToolPose
from shared.se3 import matrix_to_rotvec, rotvec_to_matrix, top_down_rotation, transform

Mat = NDArray[np.float64]


def pose_vector_to_matrix(pose: Sequence[float]) -> Mat:
    """4x4 matrix of a UR pose vector [x, y, z, rx, ry, rz]."""
    if len(pose) != 6:
        raise ValueError(f"a pose vector has 6 numbers, got {len(pose)}")
    return transform(rotvec_to_matrix(pose[3:]), pose[:3])


def matrix_to_pose_vector(m: ArrayLike) -> list[float]:
    """UR pose vector [x, y, z, rx, ry, rz] of a 4x4 matrix."""
    a = np.asarray(m, dtype=np.float64)
    return [float(v) for v in (*a[:3, 3], *matrix_to_rotvec(a[:3, :3]))]


def yaw_transform(origin: ArrayLike, yaw: float) -> Mat:
    """A frame at ``origin`` turned by ``yaw`` about z (how the workspace sits in the base)."""
    c, s = math.cos(yaw), math.sin(yaw)
    return transform(np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]), origin)


def top_down_matrix(pose: ToolPose) -> Mat:
    """4x4 TCP pose of a top-down ``ToolPose`` in the frame ``pose`` is written in."""
    return transform(top_down_rotation(pose.theta), (pose.x, pose.y, pose.z))


def tilt(m: ArrayLike) -> float:
    """Angle in radians between the tool z axis of ``m`` and straight down."""
    z = np.asarray(m, dtype=np.float64)[:3, 2]
    return math.acos(min(1.0, max(-1.0, -float(z[2]) / float(np.linalg.norm(z)))))


def tool_pose_of(m: ArrayLike) -> ToolPose:
    """The top-down ``ToolPose`` nearest the 4x4 TCP pose ``m`` (its position and jaw yaw)."""
    a = np.asarray(m, dtype=np.float64)
    theta = math.atan2(float(a[1, 0]), float(a[0, 0]))
    return ToolPose(float(a[0, 3]), float(a[1, 3]), float(a[2, 3]), theta)
