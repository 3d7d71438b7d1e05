"""Named gaps between the UR5 twin and the simulator its policies train in (issue 29).

A gap is one physical or sensing change to the twin (``deictic robot --backend sim
--gap NAME``), standing in for a way a real cell differs from the training
simulator. It is not a training option: the policy never sees it, only the twin
plays it. Everything a gap changes follows from its name alone, and is the same
in every episode: a gap is a property of the cell, not a draw.

| name | what it changes in the twin | value (nominal) |
| --- | --- | --- |
| ``none`` | nothing | |
| ``heavy-objects`` | mass and inertia of every movable body, at each reset | x20 (as spawned) |
| ``hand-eye-3mm`` | the wrist camera's true mount, off the calibrated one | 3 mm along camera -x |
| ``narrow-pads`` | finger pad width across the jaw axis; pad friction | 8 mm (22 mm); 0.5 (1.5) |

What each does to a policy trained without it:

- ``heavy-objects``: the movable bodies are the task's objects and the distractors
  (a fixed body stays fixed; friction is unchanged). Held off its centre of mass, a
  block pivots about the jaw axis while the arm carries it, and a heavy peg turns in
  the jaws when the wrist turns it to the hole's yaw: grasps nearer the centre, and
  grasp angles that need less turning, hold.
- ``hand-eye-3mm``: the camera sits 3 mm along the camera's -x (the workspace's -x at
  the views' jaw angle 0) from where the calibration puts it, so every heightmap shows
  the scene 3 mm along +x of where it is; the arm still goes where it is sent, so the
  lattice poses on the objects still succeed, seen 3 mm off.
- ``narrow-pads``: less contact and friction to hold an object against turning. The
  tasks' 50 g objects still hold (pads of friction 0.03 still carry a block), so on
  its own this gap costs the shipped policies next to nothing.

The hand-eye gap uses the sensor model's own error convention
(``shared.sim.sensor.SensorEpisode.camera_from_believed``: the cell believes its
camera at true @ error) and its :func:`shared.sim.sensor.true_camera` to place the
camera; unlike the ``calibration`` sensor preset, whose error is drawn each episode,
a gap's error is fixed. A sensor preset still adds its own per-episode error on top.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import TYPE_CHECKING

import numpy as np

from shared.camera import Pose3
from shared.se3 import rotvec_to_matrix
from shared.sim.sensor import SensorEpisode

if TYPE_CHECKING:
    from collections.abc import Iterable

    from pybullet_utils.bullet_client import BulletClient

    from shared.sim.gripper import GripperConfig


@dataclass(frozen=True)
class Gap:
    """What one named gap changes in the twin (module docstring); the defaults change nothing."""

    mass_factor: float = 1.0
    """Every movable body's mass and inertia times this, applied at each reset."""
    friction: float | None = None
    """Every movable body's lateral friction (None: as spawned, 1.0 for boxes)."""
    pad_width: float | None = None
    """Finger pad size across the jaw axis in metres (None: ``JawGeometry``'s 22 mm)."""
    pad_thickness: float | None = None
    """Finger pad size along the jaw axis in metres (None: ``JawGeometry``'s 10 mm); the
    stroke between the pads stays 85 mm, so a thicker pad reaches further out."""
    pad_friction: float | None = None
    """Lateral friction of the finger pads and palm (None: ``GripperConfig``'s 1.5)."""
    hand_eye_mm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Translation of the calibrated camera from the true one, in the true camera's frame
    (x right, y down in the image, z along the view), millimetres."""
    hand_eye_deg: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Rotation vector of the calibrated camera from the true one, same frame, degrees."""

    def __post_init__(self) -> None:
        if not self.mass_factor > 0:
            raise ValueError(f"mass_factor must be > 0, got {self.mass_factor}")
        for name in ("friction", "pad_width", "pad_thickness", "pad_friction"):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise ValueError(f"{name} must be > 0, got {v}")

    @property
    def changes_dynamics(self) -> bool:
        """Whether it changes the movable bodies (applied at each reset)."""
        return self.mass_factor != 1.0 or self.friction is not None

    @property
    def changes_gripper(self) -> bool:
        """Whether it changes the twin's finger pads (applied when the twin is built)."""
        return any(v is not None for v in (self.pad_width, self.pad_thickness, self.pad_friction))

    @property
    def changes_camera(self) -> bool:
        """Whether it moves the wrist camera off its calibrated mount."""
        return any(self.hand_eye_mm) or any(self.hand_eye_deg)

    def camera_error(self) -> SensorEpisode:
        """The hand-eye error as the sensor model holds one (true depth, no dark surfaces):
        the calibrated camera is the true one times ``camera_from_believed``."""
        error = Pose3(
            rotvec_to_matrix(np.radians(np.asarray(self.hand_eye_deg, dtype=np.float64))),
            np.asarray(self.hand_eye_mm, dtype=np.float64) / 1000.0,
        )
        return replace(SensorEpisode.exact(), camera_from_believed=error)

    def gripper(self, base: GripperConfig) -> GripperConfig:
        """``base`` with this gap's finger pads."""
        jaws = base.jaws
        if self.pad_width is not None:
            jaws = replace(jaws, pad_width=self.pad_width)
        if self.pad_thickness is not None:
            jaws = replace(jaws, pad_thickness=self.pad_thickness)
        friction = base.friction if self.pad_friction is None else self.pad_friction
        return replace(base, jaws=jaws, friction=friction)

    def apply_dynamics(self, client: BulletClient, bodies: Iterable[int]) -> None:
        """Give each of ``bodies`` this gap's mass and friction (after the scene is spawned:
        a body's spawned mass and inertia are scaled, its friction replaced)."""
        if not self.changes_dynamics:
            return
        for body in bodies:
            info = client.getDynamicsInfo(body, -1)
            mass, inertia = float(info[0]), [float(v) for v in info[2]]
            kwargs: dict[str, object] = {}
            if self.mass_factor != 1.0 and mass > 0:  # a fixed body (mass 0) stays fixed
                kwargs.update(
                    mass=mass * self.mass_factor,
                    localInertiaDiagonal=[v * self.mass_factor for v in inertia],
                )
            if self.friction is not None:
                kwargs["lateralFriction"] = self.friction
            client.changeDynamics(body, -1, **kwargs)


GAPS: dict[str, Gap] = {
    "none": Gap(),
    "heavy-objects": Gap(mass_factor=20.0),
    "hand-eye-3mm": Gap(hand_eye_mm=(3.0, 0.0, 0.0)),
    "narrow-pads": Gap(pad_width=0.008, pad_friction=0.5),
}
"""The named gaps (module docstring's table); ``none`` changes nothing."""


def gap_named(name: str) -> Gap:
    """The gap called ``name``; ValueError naming the known ones."""
    if name not in GAPS:
        raise ValueError(f"unknown gap {name!r}; choose from {', '.join(GAPS)}")
    return GAPS[name]
