"""The robot cell's calibration file: TOML, read with tomllib, validated by pydantic.

Sections (see ``calibration.example.toml`` and docs/robot_client.md):

- ``[camera]``: pinhole intrinsics of the depth stream and its usable depth range;
- ``[hand_eye]``: the camera's pose in the tool-flange frame (eye-in-hand);
- ``[workspace]``: where the workspace frame sits in the robot base frame, and
  its size and heightmap pixel size (docs/contracts.md);
- ``[tool]``: the TCP in the flange frame, as UR's ``setTcp`` takes it;
- ``[[viewpoints]]``: TCP poses (workspace frame) to take the depth views from;
  when absent, four: the camera straight above each quadrant's centre at
  ``camera.view_height``, as the paper's robot took them;
- ``[motion]`` and ``[safety]``: speeds, approach heights and their limits.

Poses are UR pose vectors ``[x, y, z, rx, ry, rz]`` (metres, rotation vector in
radians). A missing or inconsistent value is reported as one
:class:`CalibrationError` naming the file and every bad field.
"""

from __future__ import annotations

import tomllib
from pathlib import Path
from typing import Self

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from robot_client.frames import (
    Mat,
    pose_vector_to_matrix,
    top_down_matrix,
    yaw_transform,
)
from robot_client.safety import Safety, SafetyConfig
from shared.camera import Intrinsics, Pose3
from shared.heightmap import centred_origin
from shared.primitives import PrimitiveConfig
from shared.robot import ToolPose
from shared.stitching import HeightmapGrid

Vec3 = tuple[float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


class CalibrationError(ValueError):
    """A calibration file that is missing, unreadable or inconsistent."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


class CameraSection(_Section):
    """Intrinsics of the depth stream, in pixels (OpenCV convention, shared.camera)."""

    width: int = Field(gt=0)
    height: int = Field(gt=0)
    fx: float = Field(gt=0)
    fy: float = Field(gt=0)
    cx: float
    cy: float
    depth_min: float = Field(default=0.2, ge=0.0)
    """Nearer depths (m) are dropped: the gripper's own fingers and whatever it holds."""
    depth_max: float = Field(default=1.5, gt=0.0)
    """Farther depths (m) are dropped."""
    view_height: float = Field(default=0.45, gt=0.0)
    """Camera height above the table (m) of the default viewpoints."""

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        if not -0.5 <= self.cx <= self.width - 0.5:
            raise ValueError(f"cx {self.cx} lies outside the image width {self.width}")
        if not -0.5 <= self.cy <= self.height - 0.5:
            raise ValueError(f"cy {self.cy} lies outside the image height {self.height}")
        if self.depth_min >= self.depth_max:
            raise ValueError(f"depth_min {self.depth_min} must be below depth_max {self.depth_max}")
        return self

    def intrinsics(self) -> Intrinsics:
        return Intrinsics(self.width, self.height, self.fx, self.fy, self.cx, self.cy)


class HandEyeSection(_Section):
    """flange_from_camera: the camera's optical frame (x right, y down, z forward) in the
    tool-flange frame, as an eye-in-hand calibration gives it."""

    pose: Vec6


class WorkspaceSection(_Section):
    """The workspace frame in the robot base frame, and the heightmap grid over it."""

    origin: Vec3
    """Base-frame position (m) of the workspace centre on the table surface."""
    yaw: float = 0.0
    """Rotation (rad) of the workspace x axis from the base x axis, about base z."""
    size: float = Field(gt=0.0)
    """Side of the square workspace in metres."""
    pixel_size: float = Field(gt=0.0)
    """Heightmap metres per pixel; must divide ``size``."""

    @model_validator(mode="after")
    def _whole_pixels(self) -> Self:
        n = self.size / self.pixel_size
        if abs(n - round(n)) > 1e-6 or round(n) < 1:
            raise ValueError(
                f"size {self.size} m is not a whole number of pixels of {self.pixel_size} m"
            )
        return self

    @property
    def shape(self) -> tuple[int, int]:
        n = round(self.size / self.pixel_size)
        return (n, n)


class ToolSection(_Section):
    """The TCP (midway between the fingertips) in the flange frame; its x axis must be
    the jaws' closing axis and its z axis must point out of the gripper."""

    offset: Vec6


class Viewpoint(_Section):
    """A top-down TCP pose in the workspace frame to take one depth view from."""

    x: float
    y: float
    z: float
    theta: float = 0.0

    def pose(self) -> ToolPose:
        return ToolPose(self.x, self.y, self.z, self.theta)


class MotionSection(_Section):
    """How moves are commanded."""

    speed: float = Field(default=0.25, gt=0.0)
    """TCP speed of every linear move (m/s)."""
    acceleration: float = Field(default=0.5, gt=0.0)
    """TCP acceleration of every linear move (m/s^2)."""
    carry_speed: float | None = Field(default=None, gt=0.0)
    """TCP speed of a move while the gripper holds an object (m/s); unset means ``speed``.
    A slower carry keeps an object grasped off its centre from swinging in the jaws."""
    carry_acceleration: float | None = Field(default=None, gt=0.0)
    """TCP acceleration of a move while the gripper holds an object (m/s^2); unset means
    ``acceleration``."""
    approach: float = Field(default=0.10, gt=0.0)
    """Metres above the grasp or release height at which the straight descent starts."""
    travel_z: float = Field(default=0.25, gt=0.0)
    """TCP height of moves between poses."""

    def primitive(self) -> PrimitiveConfig:
        return PrimitiveConfig(approach=self.approach, travel_z=self.travel_z)

    def carry(self) -> tuple[float, float]:
        """(speed, acceleration) of a move with an object in the gripper."""
        speed = self.speed if self.carry_speed is None else self.carry_speed
        acc = self.acceleration if self.carry_acceleration is None else self.carry_acceleration
        return speed, acc


class Calibration(_Section):
    """One robot cell: camera, hand-eye, workspace, tool, viewpoints, motion and safety."""

    camera: CameraSection
    hand_eye: HandEyeSection
    workspace: WorkspaceSection
    tool: ToolSection
    viewpoints: tuple[Viewpoint, ...] = ()
    """Empty means the four default quadrant views (see module docstring)."""
    motion: MotionSection = MotionSection()
    safety: SafetyConfig = SafetyConfig()

    @model_validator(mode="after")
    def _consistent(self) -> Self:
        for name, limit in (
            ("speed", "max_speed"),
            ("acceleration", "max_acceleration"),
            ("carry_speed", "max_speed"),
            ("carry_acceleration", "max_acceleration"),
        ):
            value, most = getattr(self.motion, name), getattr(self.safety, limit)
            if value is not None and value > most:  # an unset carry value is the free one
                raise ValueError(f"motion.{name} {value} exceeds safety.{limit} {most}")
        if self.motion.travel_z > self.safety.z_ceiling:
            raise ValueError(
                f"motion.travel_z {self.motion.travel_z} is above safety.z_ceiling "
                f"{self.safety.z_ceiling}"
            )
        safety = self.make_safety()
        for i, vp in enumerate(self.view_poses()):
            try:
                safety.check_pose(vp)
            except RuntimeError as err:
                raise ValueError(f"viewpoint {i}: {err}") from None
        return self

    # -- derived transforms ---------------------------------------------------------

    def base_from_workspace(self) -> Mat:
        """4x4: workspace-frame coordinates to robot-base coordinates."""
        return yaw_transform(self.workspace.origin, self.workspace.yaw)

    def flange_from_tcp(self) -> Mat:
        return pose_vector_to_matrix(self.tool.offset)

    def tcp_from_camera(self) -> Mat:
        return np.linalg.inv(self.flange_from_tcp()) @ pose_vector_to_matrix(self.hand_eye.pose)

    def camera_pose(self, workspace_from_tcp: Mat) -> Pose3:
        """world_from_camera (workspace frame) of the camera when the TCP is at this pose."""
        m = workspace_from_tcp @ self.tcp_from_camera()
        return Pose3(_orthonormal(m[:3, :3]), m[:3, 3])

    def grid(self) -> HeightmapGrid:
        """The heightmap grid: the workspace square, centred on the workspace origin."""
        shape = self.workspace.shape
        ps = self.workspace.pixel_size
        return HeightmapGrid(shape, ps, centred_origin(shape, ps))

    def make_safety(self) -> Safety:
        return Safety(self.safety, self.workspace.size)

    def view_poses(self) -> tuple[ToolPose, ...]:
        """The TCP poses of the depth views, in the order they are taken."""
        if self.viewpoints:
            return tuple(vp.pose() for vp in self.viewpoints)
        # At theta = 0 the camera sits at a fixed offset from the TCP; put it above each
        # quadrant centre.
        offset = (top_down_matrix(ToolPose(0.0, 0.0, 0.0, 0.0)) @ self.tcp_from_camera())[:3, 3]
        z = self.camera.view_height - float(offset[2])
        return tuple(
            ToolPose(x - float(offset[0]), y - float(offset[1]), z, 0.0)
            for x, y in quadrant_centres(self.workspace.size)
        )


def quadrant_centres(size: float) -> tuple[tuple[float, float], ...]:
    """Workspace (x, y) of the four quadrant centres: far-left, far-right, near-left, near-right."""
    q = size / 4.0
    return tuple((sx * q, sy * q) for sy in (1, -1) for sx in (-1, 1))


def _orthonormal(r: Mat) -> Mat:
    """The nearest rotation to ``r`` (removes float drift from chained transforms)."""
    u, _, vt = np.linalg.svd(r)
    out: Mat = u @ vt
    return out


def _format(err: ValidationError) -> str:
    parts = []
    for e in err.errors():
        where = ".".join(str(p) for p in e["loc"]) or "file"
        msg = str(e["msg"]).removeprefix("Value error, ")
        parts.append(f"{where}: {msg}")
    return "; ".join(parts)


def parse_calibration(data: dict[str, object], source: str = "calibration") -> Calibration:
    """Validate a parsed TOML document; CalibrationError lists every bad field."""
    try:
        return Calibration.model_validate(data)
    except ValidationError as err:
        raise CalibrationError(f"{source}: {_format(err)}") from None


def load_calibration(path: Path | str) -> Calibration:
    """Read and validate a calibration TOML file."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        raise CalibrationError(f"cannot read calibration {p}: {err.strerror}") from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise CalibrationError(f"{p}: not valid TOML: {err}") from None
    return parse_calibration(data, str(p))
