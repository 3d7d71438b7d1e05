"""Pure rigid-body helpers (numpy only): rotation vectors, 4x4 transforms, top-down tools.

Used by the UR5 twin (``shared.sim.ur5``) and the robot client
(``robot_client.frames``), which must agree on them: Universal Robots write a
rotation as a rotation vector (axis times angle, radians), and a top-down tool
has its z axis pointing at the table and its x axis, the jaws' closing
direction, at angle theta in the table plane (docs/contracts.md).
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

Mat = NDArray[np.float64]


def _skew(w: Mat) -> Mat:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def rotvec_to_matrix(rotvec: ArrayLike) -> Mat:
    """3x3 rotation of a rotation vector (Rodrigues' formula)."""
    v = np.asarray(rotvec, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(v))
    if angle < 1e-12:
        return np.eye(3) + _skew(v)
    k = _skew(v / angle)
    return np.eye(3) + math.sin(angle) * k + (1.0 - math.cos(angle)) * (k @ k)


def matrix_to_rotvec(rotation: ArrayLike) -> Mat:
    """Rotation vector of a 3x3 rotation, angle in [0, pi] (inverse of rotvec_to_matrix)."""
    m = np.asarray(rotation, dtype=np.float64)
    cos = min(1.0, max(-1.0, (float(np.trace(m)) - 1.0) / 2.0))
    angle = math.acos(cos)
    vee = np.array([m[2, 1] - m[1, 2], m[0, 2] - m[2, 0], m[1, 0] - m[0, 1]])
    if angle < 1e-6:
        return vee / 2.0
    if angle > math.pi - 1e-4:
        # sin(angle) ~ 0: the axis comes from the symmetric part, R + I = 2 k k^T.
        b = (m + np.eye(3)) / 2.0
        i = int(np.argmax(np.diag(b)))
        axis = b[:, i] / math.sqrt(max(float(b[i, i]), 1e-12))
        if float(axis @ vee) < 0:
            axis = -axis
        return axis * angle
    return vee * (angle / (2.0 * math.sin(angle)))


def transform(rotation: ArrayLike, translation: ArrayLike) -> Mat:
    """The 4x4 matrix [[R, t], [0, 1]]."""
    m = np.eye(4)
    m[:3, :3] = np.asarray(rotation, dtype=np.float64)
    m[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return m


def top_down_rotation(theta: float) -> Mat:
    """Tool z straight down, tool x (the jaw axis) at angle ``theta`` in the table plane."""
    c, s = math.cos(theta), math.sin(theta)
    return np.array([[c, s, 0.0], [s, -c, 0.0], [0.0, 0.0, -1.0]])
