"""Grasp and release heights from the heightmap under the gripper's footprint.

The robot and the simulation both decide how low to go from what the
heightmap shows between and under the finger pads, so the policy server can
return z and the client never needs object models.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.geometry import apply_taps, bilinear_taps
from shared.heightmap import Heightmap, world_to_pixel


@dataclass(frozen=True)
class JawGeometry:
    """The parallel-jaw gripper's finger pads (Robotiq 2F-85): what decides where it grasps.

    The simulated gripper is built from it and the footprint measures the
    heightmap with it, so the twin and the robot agree on the pads.
    """

    stroke: float = 0.085
    """Maximum opening between the finger pads in metres (2F-85: 85 mm)."""
    pad_thickness: float = 0.01
    """Finger pad size along the jaw axis."""
    pad_width: float = 0.022
    """Finger pad size across the jaw axis."""

    @property
    def span(self) -> float:
        """Outer length of the open jaws along the jaw axis: both pads and the gap between."""
        return self.stroke + 2 * self.pad_thickness


@dataclass(frozen=True)
class Footprint:
    """The parallel-jaw gripper's shadow on the table, and how deep it grasps."""

    jaws: JawGeometry = field(default_factory=JawGeometry)
    """The finger pads whose shadow this is."""
    grasp_depth: float = 0.02
    """How far below the top of what lies between the pads to close."""
    min_z: float = 0.005
    """Lowest TCP height: the fingertips stay this far above the table."""
    clearance: float = 0.005
    """Gap left under a released object."""


def rectangle_heights(
    hm: Heightmap, x: float, y: float, theta: float, along: float, across: float
) -> NDArray[np.float32]:
    """Heights sampled every pixel over a rectangle centred at (x, y), long side at theta."""
    ps = hm.pixel_size
    nu = max(1, int(np.ceil(along / ps)))
    nv = max(1, int(np.ceil(across / ps)))
    u = (np.arange(nu) - (nu - 1) / 2) * (along / nu)
    v = (np.arange(nv) - (nv - 1) / 2) * (across / nv)
    uu, vv = np.meshgrid(u, v)
    c, s = np.cos(theta), np.sin(theta)
    pts = np.stack([x + c * uu - s * vv, y + s * uu + c * vv], axis=-1)
    rc = world_to_pixel(pts, hm.origin, hm.pixel_size)
    return apply_taps(hm.data, bilinear_taps(rc, hm.shape)).ravel()


def pick_height(
    hm: Heightmap, x: float, y: float, theta: float, fp: Footprint = Footprint()
) -> float:
    """TCP height at which to close: ``grasp_depth`` below the top between the pads."""
    top = float(rectangle_heights(hm, x, y, theta, fp.jaws.stroke, fp.jaws.pad_width).max())
    return max(top - fp.grasp_depth, fp.min_z)


def support_height(
    hm: Heightmap, x: float, y: float, theta: float, fp: Footprint = Footprint()
) -> float:
    """Height of what an object grasped here stands on: the lowest point under the jaws."""
    return float(rectangle_heights(hm, x, y, theta, fp.jaws.span, fp.jaws.pad_width).min())


def held_below(
    hm: Heightmap, x: float, y: float, theta: float, z: float, fp: Footprint = Footprint()
) -> float:
    """How far an object grasped at (x, y, theta) with the TCP at ``z`` (its
    :func:`pick_height`) reaches below the TCP: ``z`` minus the :func:`support_height`
    there, never below 0.

    The difference is negative where the pads close less than ``grasp_depth`` above
    what the object stands on (a thin object, or a pick on a wide flat top); the
    object cannot reach above the TCP, so 0 is the least it reaches. The server's
    state token, the simulator and the benchmarks all keep this value for the
    place that follows (:func:`place_height`).
    """
    return max(z - support_height(hm, x, y, theta, fp), 0.0)


def place_height(
    hm: Heightmap, x: float, y: float, theta: float, held_below: float, fp: Footprint = Footprint()
) -> float:
    """TCP height at which to open so the held object just clears what is below.

    ``held_below`` is how far the held object reaches below the TCP
    (:func:`held_below` at pick time).
    """
    under = float(rectangle_heights(hm, x, y, theta, fp.jaws.span, fp.jaws.pad_width).max())
    return max(under + held_below + fp.clearance, fp.min_z)
