"""Render metric depth images of a pybullet scene from shared.camera intrinsics and poses.

Two renderers give the same pixels: ``raster`` casts each pixel's ray at the
scene's own shapes (``shared.sim.raster``, the default) and ``tiny`` is
pybullet's TinyRenderer (:func:`render_depth`), kept for comparison.

pybullet takes OpenGL matrices: the OpenGL camera looks down -z with y up,
while shared.camera uses OpenCV axes (z forward, y down), so the view matrix
flips y and z of the camera frame. Both matrices travel as 16 floats in
column-major order, as OpenGL stores them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet
from numpy.typing import NDArray
from pybullet_utils.bullet_client import BulletClient

from shared.camera import Intrinsics, Pose3
from shared.sim.depth_noise import DepthNoise, apply_depth_noise
from shared.sim.raster import Shape, ShapeReader, pinhole_depth
from shared.stitching import View

DEFAULT_NEAR = 0.01
"""Metres: near clip plane; nearer surfaces are not drawn."""
DEFAULT_FAR = 10.0
"""Metres: far clip plane; farther surfaces read as no hit (depth 0)."""

RENDERERS = ("raster", "tiny")
"""Depth renderers: rays cast at the scene's shapes, or pybullet's TinyRenderer."""

GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])
"""OpenGL camera frame from OpenCV camera frame: flip y and z."""


def view_matrix(pose: Pose3) -> NDArray[np.float64]:
    """The 4x4 OpenGL view matrix (gl_camera_from_world) of world_from_camera ``pose``."""
    return GL_FROM_CV @ pose.inverse().matrix()


def projection_matrix(intrinsics: Intrinsics, near: float, far: float) -> NDArray[np.float64]:
    """The 4x4 OpenGL projection under which TinyRenderer's pixels match ``intrinsics``.

    TinyRenderer samples pixel u at normalised x = 2 u / W - 1 and, as pybullet
    returns row 0 at the top, row v at normalised y = 1 - 2 (v + 1) / H: integer
    window coordinates rather than OpenGL's pixel centres (u + 1/2). Equating
    those with the pinhole model gives the off-centre terms below; without them
    the image is half a pixel off along each axis (measured in the tests).
    """
    if not 0.0 < near < far:
        raise ValueError(f"need 0 < near < far, got near={near}, far={far}")
    w, h = intrinsics.width, intrinsics.height
    m = np.zeros((4, 4))
    m[0, 0] = 2.0 * intrinsics.fx / w
    m[0, 2] = 1.0 - 2.0 * intrinsics.cx / w
    m[1, 1] = 2.0 * intrinsics.fy / h
    m[1, 2] = 2.0 * (intrinsics.cy + 1.0) / h - 1.0
    m[2, 2] = -(far + near) / (far - near)
    m[2, 3] = -2.0 * far * near / (far - near)
    m[3, 2] = -1.0
    return m


def zbuffer_to_depth(zbuf: NDArray[np.floating], near: float, far: float) -> NDArray[np.float32]:
    """Metric z-depth of an OpenGL [0, 1] depth buffer; no hit (zbuf = 1) reads 0."""
    z = np.asarray(zbuf, dtype=np.float64)
    depth = far * near / (far - (far - near) * z)
    return np.where(z < 1.0, depth, 0.0).astype(np.float32)


def render_depth(
    client: BulletClient,
    intrinsics: Intrinsics,
    pose: Pose3,
    near: float = DEFAULT_NEAR,
    far: float = DEFAULT_FAR,
) -> NDArray[np.float32]:
    """(H, W) float32 metric z-depth seen by the camera at world_from_camera ``pose``.

    Uses the CPU TinyRenderer, so it runs in DIRECT mode on machines without a GPU.
    """
    view = view_matrix(pose).flatten(order="F")
    proj = projection_matrix(intrinsics, near, far).flatten(order="F")
    _, _, _, zbuf, _ = client.getCameraImage(
        intrinsics.width,
        intrinsics.height,
        viewMatrix=view.tolist(),
        projectionMatrix=proj.tolist(),
        shadow=0,
        flags=pybullet.ER_NO_SEGMENTATION_MASK,
        renderer=pybullet.ER_TINY_RENDERER,
    )
    zb = np.asarray(zbuf, dtype=np.float64).reshape(intrinsics.height, intrinsics.width)
    return zbuffer_to_depth(zb, near, far)


@dataclass(frozen=True, eq=False)
class CameraRig:
    """Where the (wrist) depth camera takes its views each step, and its intrinsics."""

    intrinsics: Intrinsics
    poses: tuple[Pose3, ...]
    """world_from_camera of each view."""


def quadrant_rig(
    workspace_size: float,
    height: float = 0.45,
    resolution: tuple[int, int] = (320, 240),
    fov_y_deg: float = 45.0,
) -> CameraRig:
    """Four straight-down views, one above each quadrant, as the paper's robot took."""
    w, h = resolution
    q = workspace_size / 4
    poses = tuple(
        Pose3.look_at((sx * q, sy * q, height), (sx * q, sy * q, 0.0), up=(0.0, 1.0, 0.0))
        for sy in (1, -1)
        for sx in (-1, 1)
    )
    return CameraRig(Intrinsics.from_fov(w, h, fov_y_deg), poses)


def capture(
    client: BulletClient,
    rig: CameraRig,
    noise: DepthNoise | None = None,
    rng: np.random.Generator | None = None,
    renderer: str = "raster",
    reader: ShapeReader | None = None,
) -> list[View]:
    """Render every view of the rig, through the sensor noise model if one is given.

    ``renderer`` is one of :data:`RENDERERS`; ``reader`` (the scene's, which
    keeps its shapes' local geometry) serves the raster renderer.
    """
    if renderer not in RENDERERS:
        raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
    shapes = (reader or ShapeReader(client)).shapes() if renderer == "raster" else None
    views = []
    for pose in rig.poses:
        depth = _depth(client, shapes, rig.intrinsics, pose)
        if noise is not None:
            depth = apply_depth_noise(depth, rig.intrinsics, noise, rng or np.random.default_rng())
        views.append(View(depth, rig.intrinsics, pose))
    return views


def render_view(
    client: BulletClient,
    intrinsics: Intrinsics,
    pose: Pose3,
    renderer: str = "raster",
    reader: ShapeReader | None = None,
) -> NDArray[np.float32]:
    """(H, W) float32 metric z-depth of one camera at world_from_camera ``pose``, with
    ``renderer`` (one of :data:`RENDERERS`; ``reader`` as in :func:`capture`)."""
    if renderer not in RENDERERS:
        raise ValueError(f"renderer must be one of {RENDERERS}, got {renderer!r}")
    shapes = (reader or ShapeReader(client)).shapes() if renderer == "raster" else None
    return _depth(client, shapes, intrinsics, pose)


def _depth(
    client: BulletClient, shapes: list[Shape] | None, intrinsics: Intrinsics, pose: Pose3
) -> NDArray[np.float32]:
    """One view cast at ``shapes`` (the raster renderer), or by TinyRenderer when None."""
    if shapes is not None:
        return pinhole_depth(shapes, intrinsics, pose, DEFAULT_NEAR, DEFAULT_FAR)
    return render_depth(client, intrinsics, pose)


def render_rgb(
    client: BulletClient,
    width: int = 320,
    height: int = 320,
    eye: tuple[float, float, float] = (0.0, -0.55, 0.55),
    target: tuple[float, float, float] = (0.0, 0.0, 0.0),
) -> NDArray[np.uint8]:
    """An (H, W, 3) colour picture of the scene for people to look at."""
    view = client.computeViewMatrix(list(eye), list(target), [0, 0, 1])
    proj = client.computeProjectionMatrixFOV(50.0, width / height, 0.05, 5.0)
    _, _, rgba, _, _ = client.getCameraImage(
        width, height, viewMatrix=view, projectionMatrix=proj, renderer=pybullet.ER_TINY_RENDERER
    )
    return np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
