"""A pinhole depth camera: intrinsics, rigid poses, and pixel <-> point maps.

Camera frame (OpenCV): x right, y down, z forward along the optical axis.
Pixel (u, v) is column u, row v, and integer (u, v) is the centre of that pixel,
so an image of width W spans u in [-0.5, W - 0.5] and a centred principal point
is cx = (W - 1) / 2. A pixel at metric z-depth d sees the camera-frame point

    (x, y, z) = ((u - cx) d / fx,  (v - cy) d / fy,  d).

World frame: the workspace frame of docs/contracts.md (origin at the workspace
centre on the table, z up, metres). A ``Pose3`` is world_from_camera.
All functions are pure numpy.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

ORTHONORMAL_TOL = 1e-6
"""Max deviation of R^T R from I (and det R from 1) accepted as a rotation."""


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of a W x H image, in pixels."""

    width: int
    """Image width W in pixels (columns, u)."""
    height: int
    """Image height H in pixels (rows, v)."""
    fx: float
    """Focal length along u in pixels."""
    fy: float
    """Focal length along v in pixels."""
    cx: float
    """Principal point u in pixels (pixel centres at integers)."""
    cy: float
    """Principal point v in pixels (pixel centres at integers)."""

    def __post_init__(self) -> None:
        if self.width < 1 or self.height < 1:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")
        if not (self.fx > 0 and self.fy > 0):
            raise ValueError(f"focal lengths must be positive, got fx={self.fx}, fy={self.fy}")

    @classmethod
    def from_fov(cls, width: int, height: int, fov_y_deg: float) -> Intrinsics:
        """Square pixels, centred principal point, vertical field of view in degrees."""
        if not 0.0 < fov_y_deg < 180.0:
            raise ValueError(f"fov_y_deg must lie in (0, 180), got {fov_y_deg}")
        f = (height / 2.0) / math.tan(math.radians(fov_y_deg) / 2.0)
        return cls(width, height, f, f, (width - 1) / 2.0, (height - 1) / 2.0)

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W), the shape of a depth image from this camera."""
        return self.height, self.width


@dataclass(frozen=True, eq=False)
class Pose3:
    """A rigid transform; for a camera, world_from_camera (p_w = R p_c + t)."""

    rotation: NDArray[np.float64]
    """(3, 3) rotation; its columns are the camera's x, y, z axes in the world."""
    translation: NDArray[np.float64]
    """(3,) the camera centre in the world, metres."""

    def __post_init__(self) -> None:
        r = np.asarray(self.rotation, dtype=np.float64)
        t = np.asarray(self.translation, dtype=np.float64)
        if r.shape != (3, 3) or t.shape != (3,):
            raise ValueError(
                f"need a (3, 3) rotation and (3,) translation, got {r.shape}, {t.shape}"
            )
        if (
            np.abs(r.T @ r - np.eye(3)).max() > ORTHONORMAL_TOL
            or abs(np.linalg.det(r) - 1.0) > ORTHONORMAL_TOL
        ):
            raise ValueError("rotation must be orthonormal with determinant +1")
        # Frozen, so normalise dtypes through object.__setattr__ once, here.
        object.__setattr__(self, "rotation", r)
        object.__setattr__(self, "translation", t)

    @classmethod
    def look_at(cls, eye: ArrayLike, target: ArrayLike, up: ArrayLike = (0.0, 0.0, 1.0)) -> Pose3:
        """The camera at ``eye`` whose optical axis (+z) points at ``target``.

        Image "up" (-y) is as close to ``up`` as the viewing direction allows, so
        the image is not rolled. ``up`` must not be parallel to the view direction;
        a straight-down camera needs e.g. up = (0, 1, 0), which makes its image
        look like the heightmap (columns along +x, rows along -y).
        """
        e = np.asarray(eye, dtype=np.float64)
        forward = np.asarray(target, dtype=np.float64) - e
        norm = np.linalg.norm(forward)
        if norm == 0.0:
            raise ValueError("eye and target coincide")
        z = forward / norm
        x = np.cross(z, np.asarray(up, dtype=np.float64))
        xn = np.linalg.norm(x)
        if xn < 1e-9:
            raise ValueError("up is parallel to the viewing direction")
        x = x / xn
        y = np.cross(z, x)
        return cls(np.stack([x, y, z], axis=1), e)

    def inverse(self) -> Pose3:
        """The inverse transform (camera_from_world for a camera pose)."""
        r_t = self.rotation.T
        return Pose3(r_t, -r_t @ self.translation)

    def matrix(self) -> NDArray[np.float64]:
        """The 4x4 homogeneous matrix [[R, t], [0, 1]]."""
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.translation
        return m


def pixel_grid(intrinsics: Intrinsics) -> tuple[NDArray[np.float32], NDArray[np.float32]]:
    """(H, W) arrays of each pixel's u (column) and v (row) coordinate."""
    u = np.arange(intrinsics.width, dtype=np.float32)
    v = np.arange(intrinsics.height, dtype=np.float32)
    uu, vv = np.meshgrid(u, v)
    return uu, vv


def deproject(depth: NDArray[np.floating], intrinsics: Intrinsics) -> NDArray[np.float32]:
    """(H, W, 3) camera-frame points of a metric z-depth image; invalid pixels are NaN.

    A pixel is invalid where its depth is 0, negative or not finite.
    """
    d = np.asarray(depth, dtype=np.float32)
    if d.shape != intrinsics.shape:
        raise ValueError(f"depth shape {d.shape} does not match intrinsics {intrinsics.shape}")
    d = np.where(np.isfinite(d) & (d > 0), d, np.float32(np.nan))
    uu, vv = pixel_grid(intrinsics)
    x = (uu - np.float32(intrinsics.cx)) * (d / np.float32(intrinsics.fx))
    y = (vv - np.float32(intrinsics.cy)) * (d / np.float32(intrinsics.fy))
    return np.stack([x, y, d], axis=-1)


def project(points: NDArray[np.floating], intrinsics: Intrinsics) -> NDArray[np.float64]:
    """(..., 2) fractional pixel (u, v) of camera-frame points (..., 3) with z > 0."""
    p = np.asarray(points, dtype=np.float64)
    z = p[..., 2]
    u = intrinsics.fx * p[..., 0] / z + intrinsics.cx
    v = intrinsics.fy * p[..., 1] / z + intrinsics.cy
    return np.stack([u, v], axis=-1)


def to_world(points: NDArray[np.floating], pose: Pose3) -> NDArray[np.floating]:
    """Map camera-frame points (..., 3) to the world through world_from_camera ``pose``.

    float32 points stay float32 (depth images are float32); NaN (invalid)
    points stay NaN.
    """
    p = np.asarray(points)
    dtype = np.result_type(p.dtype, np.float32)
    r = pose.rotation.astype(dtype)
    t = pose.translation.astype(dtype)
    return np.asarray(p.astype(dtype, copy=False) @ r.T + t)
