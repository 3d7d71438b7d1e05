"""A pybullet world for tabletop pick and place: table, workspace, objects.

Each :class:`Scene` owns its own ``BulletClient`` in DIRECT mode (no global
client), so many scenes can live in one process. The fast heightmap renders
the workspace once with an orthographic camera looking straight down; the
stitched path (several perspective depth views) lives in
``shared.sim.camera`` and ``shared.stitching``. Both render, by default, by
casting rays at the scene's own shapes (``shared.sim.raster``); pybullet's
TinyRenderer stays available (``WorkspaceConfig.renderer``) for comparison.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pybullet
from numpy.typing import NDArray
from pybullet_utils.bullet_client import BulletClient

from shared.heightmap import Heightmap, centred_origin
from shared.sim.camera import RENDERERS, CameraRig, capture, quadrant_rig
from shared.sim.depth_noise import DepthNoise
from shared.sim.raster import OrthoGrid, ShapeReader, ortho_distance
from shared.stitching import HeightmapGrid, StitchResult, View, stitch

CAMERA_HEIGHT = 1.0
"""Metres above the table of the orthographic camera."""
NEAR, FAR = 0.5, 1.5
"""Clip planes of the orthographic camera's projection matrix."""
PARK_Z = 0.8
"""A gripper parked above this height is outside the camera's view volume."""
TABLE_AT = (0.0, 0.0, -0.01)
"""Centre of the table slab (1 cm half thickness): its top is z = 0."""
HIDDEN_AT = (0.0, 0.0, -50.0)
"""Where the fast path puts the drawn table while it renders: far outside its view."""


MAX_PARTS = 16
"""Children pybullet keeps of a shape array (it drops the rest without a word)."""

Quaternion = tuple[float, float, float, float]
IDENTITY: Quaternion = (0.0, 0.0, 0.0, 1.0)


class Part(NamedTuple):
    """One primitive of a compound body, placed in the body's frame."""

    half_extents: tuple[float, float, float]
    """Box half sizes; for a cylinder (radius, radius, half length)."""
    position: tuple[float, float, float]
    orientation: Quaternion = IDENTITY
    cylinder: bool = False


@dataclass(frozen=True)
class WorkspaceConfig:
    """The square table region the heightmap covers."""

    size: float = 0.5
    """Side of the workspace in metres (the paper's 50 x 50 cm)."""
    pixel_size: float = 0.005
    """Heightmap metres per pixel."""
    supersample: int = 2
    """The fast path renders k x k samples per pixel and keeps their max, so a
    pixel partly covered by an object reads its height, as stitched maps do."""
    renderer: str = "raster"
    """'raster' (rays cast at the scene's shapes, shared.sim.raster) or 'tiny'
    (pybullet's TinyRenderer, as before; agreement: tests/test_render.py)."""

    def __post_init__(self) -> None:
        if self.renderer not in RENDERERS:
            raise ValueError(f"renderer must be one of {RENDERERS}, got {self.renderer!r}")

    @property
    def shape(self) -> tuple[int, int]:
        n = int(round(self.size / self.pixel_size))
        return (n, n)

    @property
    def origin(self) -> tuple[float, float]:
        return centred_origin(self.shape, self.pixel_size)

    def contains(self, x: float, y: float) -> bool:
        half = self.size / 2
        return -half <= x <= half and -half <= y <= half


def _ortho_projection(half_w: float, half_h: float, shift_x: float, shift_y: float) -> list[float]:
    """OpenGL orthographic projection of a window shifted by (shift_x, shift_y), column-major."""
    m = np.array(
        [
            [1 / half_w, 0, 0, 0],
            [0, 1 / half_h, 0, 0],
            [0, 0, -2 / (FAR - NEAR), 0],
            [-shift_x / half_w, -shift_y / half_h, -(FAR + NEAR) / (FAR - NEAR), 1],
        ]
    )
    return [float(v) for v in m.ravel()]


def ortho_depth_to_distance(zbuf: NDArray[np.floating]) -> NDArray[np.float64]:
    """Camera distance from TinyRenderer's z-buffer under our orthographic projection.

    TinyRenderer divides clip z by the eye distance even for an orthographic
    matrix, so the buffer is d = (2/(f-n) - (f+n)/((f-n) dist) + 1) / 2; this
    inverts it (checked against ray casts in the tests).
    """
    z = np.asarray(zbuf, dtype=np.float64)
    return (FAR + NEAR) / (2.0 + (FAR - NEAR) * (1.0 - 2.0 * z))


VIEW_NEAR = float(ortho_depth_to_distance(np.zeros(1))[0])
VIEW_FAR = float(ortho_depth_to_distance(np.ones(1))[0])
"""The distances TinyRenderer's z-buffer keeps under that projection, 2/3 to 2 m
(its depth is not the planes' linear map): the fast path sees heights up to 1/3 m,
and the raster renderer draws the same volume."""


class Scene:
    """One simulated table with its own physics client."""

    def __init__(self, ws: WorkspaceConfig | None = None, time_step: float = 1 / 240) -> None:
        self.ws = ws or WorkspaceConfig()
        self.client = BulletClient(connection_mode=pybullet.DIRECT)
        self.client.setGravity(0, 0, -9.81)
        self.client.setTimeStep(time_step)
        self.client.setPhysicsEngineParameter(numSolverIterations=50)
        half = 1.0
        table_col = self.client.createCollisionShape(
            pybullet.GEOM_BOX, halfExtents=[half, half, 0.01]
        )
        table_vis = self.client.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=[half, half, 0.01], rgbaColor=[0.8, 0.8, 0.8, 1]
        )
        # The table is two bodies: one that collides and is never seen, and one that
        # is seen (by the cameras, the GUI and the pictures) and never collides, so
        # the fast path can take the seen one out of its view without touching physics.
        # A body with no visual shape is drawn from its collision shape, so the
        # colliding one gets a speck of a visual shape far below the table instead.
        speck = self.client.createVisualShape(
            pybullet.GEOM_SPHERE, radius=1e-3, visualFramePosition=HIDDEN_AT
        )
        self.table = self.client.createMultiBody(0, table_col, speck, TABLE_AT)
        self.client.changeDynamics(self.table, -1, lateralFriction=0.8)
        self.table_look = self.client.createMultiBody(0, -1, table_vis, TABLE_AT)
        self._view = self.client.computeViewMatrix([0, 0, CAMERA_HEIGHT], [0, 0, 0], [0, 1, 0])
        h, w = self.ws.shape
        sub = self.ws.pixel_size / self.ws.supersample
        # TinyRenderer samples pixel corners; a half-sample shift puts the samples
        # on the centres of the sub-pixels that tile each heightmap pixel.
        self._proj = _ortho_projection(
            w * self.ws.pixel_size / 2, h * self.ws.pixel_size / 2, sub / 2, sub / 2
        )
        self._grid = OrthoGrid(
            x0=-w * self.ws.pixel_size / 2 + sub / 2,
            y0=h * self.ws.pixel_size / 2 - sub / 2,
            step=sub,
            shape=(h * self.ws.supersample, w * self.ws.supersample),
            top=CAMERA_HEIGHT,
            near=VIEW_NEAR,
            far=VIEW_FAR,
        )
        self.shape_reader = ShapeReader(self.client)
        """The raster renderer's reader of this scene's shapes (keeps their geometry)."""
        self._closed = False
        self._shapes: dict[tuple[object, ...], tuple[int, int]] = {}

    # -- objects ---------------------------------------------------------------------

    def _shape(
        self, key: tuple[object, ...], make: Callable[[], tuple[int, int]]
    ) -> tuple[int, int]:
        """(collision, visual) shape ids, made once per geometry.

        pybullet never frees a shape when its body is removed, so making new
        shapes every episode would grow the client's memory without bound.
        """
        if key not in self._shapes:
            self._shapes[key] = make()
        return self._shapes[key]

    def add_box(
        self,
        half_extents: tuple[float, float, float],
        x: float,
        y: float,
        theta: float = 0.0,
        mass: float = 0.05,
        color: tuple[float, float, float, float] = (0.9, 0.3, 0.2, 1.0),
        friction: float = 1.0,
        z: float | None = None,
    ) -> int:
        """A box resting on the table (or at ``z``) at yaw ``theta``."""
        c = self.client
        he = [round(float(v), 6) for v in half_extents]
        col, vis = self._shape(
            ("box", *he),
            lambda: (
                c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=he),
                c.createVisualShape(pybullet.GEOM_BOX, halfExtents=he),
            ),
        )
        zc = half_extents[2] if z is None else z
        body = c.createMultiBody(
            mass, col, vis, [x, y, zc], c.getQuaternionFromEuler([0, 0, theta])
        )
        c.changeVisualShape(body, -1, rgbaColor=list(color))
        c.changeDynamics(
            body, -1, lateralFriction=friction, spinningFriction=0.001, rollingFriction=0.0
        )
        return int(body)

    def add_cylinder(
        self,
        radius: float,
        height: float,
        x: float,
        y: float,
        mass: float = 0.05,
        color: tuple[float, float, float, float] = (0.2, 0.4, 0.9, 1.0),
        friction: float = 1.0,
    ) -> int:
        """An upright cylinder (a disk) resting on the table."""
        c = self.client
        r, h = round(float(radius), 6), round(float(height), 6)
        col, vis = self._shape(
            ("cylinder", r, h),
            lambda: (
                c.createCollisionShape(pybullet.GEOM_CYLINDER, radius=r, height=h),
                c.createVisualShape(pybullet.GEOM_CYLINDER, radius=r, length=h),
            ),
        )
        body = c.createMultiBody(mass, col, vis, [x, y, height / 2])
        c.changeVisualShape(body, -1, rgbaColor=list(color))
        c.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=0.001)
        return int(body)

    def add_compound(
        self,
        parts: Sequence[Part],
        x: float,
        y: float,
        z: float,
        yaw: float,
        mass: float,
        color: tuple[float, float, float, float],
        friction: float = 0.8,
    ) -> int:
        """A body made of boxes and cylinders, the same parts for collision and rendering.

        The body frame is its centre of mass; ``z`` is that frame's height.
        """
        if len(parts) > MAX_PARTS:
            raise ValueError(f"{len(parts)} parts; pybullet keeps only {MAX_PARTS} in one body")
        c = self.client
        geometry = {
            "shapeTypes": [
                pybullet.GEOM_CYLINDER if p.cylinder else pybullet.GEOM_BOX for p in parts
            ],
            "radii": [p.half_extents[0] for p in parts],
            "halfExtents": [list(p.half_extents) for p in parts],
            "lengths": [2 * p.half_extents[2] for p in parts],
        }
        positions = [list(p.position) for p in parts]
        orientations = [list(p.orientation) for p in parts]
        col, vis = self._shape(
            ("compound", *parts),
            lambda: (
                c.createCollisionShapeArray(
                    **geometry,
                    collisionFramePositions=positions,
                    collisionFrameOrientations=orientations,
                ),
                c.createVisualShapeArray(
                    **geometry, visualFramePositions=positions, visualFrameOrientations=orientations
                ),
            ),
        )
        body = c.createMultiBody(mass, col, vis, [x, y, z], c.getQuaternionFromEuler([0, 0, yaw]))
        c.changeVisualShape(body, -1, rgbaColor=list(color))
        c.changeDynamics(body, -1, lateralFriction=friction, spinningFriction=0.001)
        return int(body)

    def remove(self, body: int) -> None:
        self.client.removeBody(body)

    def pose(self, body: int) -> tuple[NDArray[np.float64], float]:
        """(x, y, z) position and yaw of a body."""
        pos, quat = self.client.getBasePositionAndOrientation(body)
        yaw = self.client.getEulerFromQuaternion(quat)[2]
        return np.asarray(pos, dtype=np.float64), float(yaw)

    def position_in(self, body: int, frame: int) -> tuple[float, float, float]:
        """Where a body's origin lies in another body's frame."""
        c = self.client
        fp, fq = c.getBasePositionAndOrientation(frame)
        bp, _ = c.getBasePositionAndOrientation(body)
        inv_p, inv_q = c.invertTransform(fp, fq)
        u, v, w = c.multiplyTransforms(inv_p, inv_q, bp, IDENTITY)[0]
        return u, v, w

    def tilt(self, body: int) -> float:
        """Angle in radians between a body's z axis and the world's."""
        _, quat = self.client.getBasePositionAndOrientation(body)
        m = np.asarray(self.client.getMatrixFromQuaternion(quat)).reshape(3, 3)
        return float(math.acos(max(-1.0, min(1.0, m[2, 2]))))

    def step(self, n: int = 1) -> None:
        for _ in range(n):
            self.client.stepSimulation()

    def settle(self, bodies: list[int], max_steps: int = 480, tol: float = 1e-3) -> None:
        """Step until every listed body is nearly still (or ``max_steps`` pass)."""
        for i in range(max_steps):
            self.client.stepSimulation()
            if i % 12 == 11 and all(
                np.linalg.norm(self.client.getBaseVelocity(b)[0]) < tol for b in bodies
            ):
                return

    # -- observation ---------------------------------------------------------------

    def heightmap(self, draw_table: bool = False, renderer: str | None = None) -> Heightmap:
        """Fast path: an orthographic top-down depth render of the workspace.

        The table top is height 0, which is also what a pixel that sees nothing
        reads (beyond the far plane, clipped to 0), so the render leaves the table
        out unless ``draw_table``: the heights are the same and the render takes
        about half the time (shading the table's faces was the rest).
        ``renderer`` overrides the workspace config's for this call.
        """
        h, w = self.ws.shape
        k = self.ws.supersample
        if (renderer or self.ws.renderer) == "raster":
            skip = () if draw_table else (self.table_look,)
            samples = ortho_distance(self.shape_reader.shapes(skip), self._grid)
            dist = samples[0::k, 0::k]
            for i in range(k):
                for j in range(k):
                    dist = np.minimum(dist, samples[i::k, j::k])
            height = np.where(np.isfinite(dist), CAMERA_HEIGHT - dist, 0.0)
            height = np.clip(height, 0.0, None).astype(np.float32)
            height[height < 1e-4] = 0.0
            return Heightmap(height, self.ws.pixel_size, self.ws.origin)
        hide = not draw_table
        if hide:
            self.client.resetBasePositionAndOrientation(self.table_look, HIDDEN_AT, IDENTITY)
        try:
            _, _, _, zbuf, _ = self.client.getCameraImage(
                w * k,
                h * k,
                viewMatrix=self._view,
                projectionMatrix=self._proj,
                renderer=pybullet.ER_TINY_RENDERER,
                flags=pybullet.ER_NO_SEGMENTATION_MASK,
            )
        finally:
            if hide:
                self.client.resetBasePositionAndOrientation(self.table_look, TABLE_AT, IDENTITY)
        dist = ortho_depth_to_distance(np.asarray(zbuf).reshape(h, k, w, k).min(axis=(1, 3)))
        height = np.clip(CAMERA_HEIGHT - dist, 0.0, None).astype(np.float32)
        height[height < 1e-4] = 0.0
        return Heightmap(height, self.ws.pixel_size, self.ws.origin)

    def stitched_heightmap(
        self,
        rig: CameraRig | None = None,
        noise: DepthNoise | None = None,
        rng: np.random.Generator | None = None,
        sense: Callable[[list[View]], list[View]] = list,  # the sensor model (shared.sim.sensor)
        renderer: str | None = None,
    ) -> StitchResult:
        """The robot's path: depth views (noisy if asked) stitched into a heightmap.

        ``renderer`` overrides the workspace config's for this call.
        """
        rig = rig or quadrant_rig(self.ws.size)
        grid = HeightmapGrid(self.ws.shape, self.ws.pixel_size, self.ws.origin)
        views = capture(
            self.client, rig, noise, rng, renderer or self.ws.renderer, self.shape_reader
        )
        return stitch(sense(views), grid)

    def raycast_heightmap(self) -> Heightmap:
        """Reference path: one vertical ray per pixel centre (slow, exact)."""
        h, w = self.ws.shape
        ps = self.ws.pixel_size
        ox, oy = self.ws.origin
        xs = ox + np.arange(w) * ps
        ys = oy - np.arange(h) * ps
        gx, gy = np.meshgrid(xs, ys)
        start = np.stack([gx.ravel(), gy.ravel(), np.full(gx.size, CAMERA_HEIGHT - NEAR)], 1)
        end = start.copy()
        end[:, 2] = -0.005
        out = np.zeros(gx.size, np.float32)
        batch = 16_000
        for i in range(0, gx.size, batch):
            hits = self.client.rayTestBatch(
                start[i : i + batch].tolist(), end[i : i + batch].tolist()
            )
            out[i : i + batch] = [max(hit[3][2], 0.0) if hit[0] >= 0 else 0.0 for hit in hits]
        out[out < 1e-4] = 0.0
        return Heightmap(out.reshape(h, w), ps, self.ws.origin)

    def close(self) -> None:
        """Disconnect the physics client (idempotent)."""
        if not self._closed:
            self.client.disconnect()
            self._closed = True

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
