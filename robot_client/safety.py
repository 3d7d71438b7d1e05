"""Safety checks the client enforces itself, before any motion reaches the arm.

Every commanded TCP pose must lie inside a box in the workspace frame (the
workspace square widened by a margin, between a z floor and a ceiling), and
every commanded speed and acceleration within limits. The arm must be
connected and free of protective and emergency stops before a move starts,
and a move is abandoned (stopped, then raised) when either happens during
it. The controller's own safety system stays the last line; these checks make
a bad pose from a policy or a calibration mistake fail in software first.
"""

from __future__ import annotations

import math
from typing import Self

from pydantic import BaseModel, ConfigDict, Field, model_validator

from shared.robot import ToolPose


class SafetyError(RuntimeError):
    """A motion was refused before anything moved."""


class MotionAborted(RuntimeError):
    """A motion was stopped part way (protective stop, lost connection, timeout)."""


class SafetyConfig(BaseModel):
    """Limits on every commanded motion, in the workspace frame."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    max_speed: float = Field(default=0.5, gt=0, le=1.0)
    """Largest TCP speed (m/s) a move may ask for (UR5: 1 m/s at most)."""
    max_acceleration: float = Field(default=1.2, gt=0, le=5.0)
    """Largest TCP acceleration (m/s^2) a move may ask for."""
    z_floor: float = Field(default=0.003, ge=0.0)
    """Lowest TCP height above the table in metres."""
    z_ceiling: float = Field(default=0.7, gt=0.0)
    """Highest TCP height above the table in metres."""
    margin: float = Field(default=0.12, ge=0.0)
    """How far outside the workspace square (metres) the TCP may go; viewpoints put the
    wrist camera, not the TCP, above the workspace."""

    @model_validator(mode="after")
    def _ordered(self) -> Self:
        if self.z_floor >= self.z_ceiling:
            raise ValueError(f"z_floor {self.z_floor} must be below z_ceiling {self.z_ceiling}")
        return self


class Safety:
    """The checks of one robot cell: its workspace size and its ``SafetyConfig``."""

    def __init__(self, cfg: SafetyConfig, workspace_size: float) -> None:
        self.cfg = cfg
        self.half = workspace_size / 2.0 + cfg.margin
        """Largest |x| and |y| of the TCP in the workspace frame."""

    def check_pose(self, pose: ToolPose) -> None:
        """Raise SafetyError unless ``pose`` (workspace frame) is finite and inside the box."""
        if not all(math.isfinite(v) for v in pose):
            raise SafetyError(f"refused: pose {tuple(pose)} is not finite")
        if abs(pose.x) > self.half or abs(pose.y) > self.half:
            raise SafetyError(
                f"refused: pose ({pose.x:.3f}, {pose.y:.3f}) m is outside the workspace "
                f"bounds |x|, |y| <= {self.half:.3f} m"
            )
        if pose.z < self.cfg.z_floor:
            raise SafetyError(
                f"refused: z {pose.z:.4f} m is below the floor {self.cfg.z_floor:.4f} m"
            )
        if pose.z > self.cfg.z_ceiling:
            raise SafetyError(
                f"refused: z {pose.z:.4f} m is above the ceiling {self.cfg.z_ceiling:.4f} m"
            )

    def check_motion(self, speed: float, acceleration: float) -> None:
        """Raise SafetyError unless 0 < speed and acceleration <= their limits."""
        if not (math.isfinite(speed) and 0.0 < speed <= self.cfg.max_speed):
            raise SafetyError(f"refused: speed {speed} m/s outside (0, {self.cfg.max_speed}] m/s")
        if not (math.isfinite(acceleration) and 0.0 < acceleration <= self.cfg.max_acceleration):
            raise SafetyError(
                f"refused: acceleration {acceleration} m/s^2 outside "
                f"(0, {self.cfg.max_acceleration}] m/s^2"
            )


def check_arm_state(connected: bool, protective_stop: bool, emergency_stop: bool) -> None:
    """Raise SafetyError unless the arm is connected and not stopped."""
    if not connected:
        raise SafetyError("refused: the connection to the robot is lost")
    if emergency_stop:
        raise SafetyError("refused: the robot is emergency stopped")
    if protective_stop:
        raise SafetyError("refused: the robot is protective stopped")
