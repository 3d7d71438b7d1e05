"""Depth images cast from the scene's own shapes and poses, without TinyRenderer.

A heightmap is a depth image from above of known shapes at known poses, so
instead of rasterising every pixel through pybullet's TinyRenderer (whose cost
is fixed per pixel, an empty scene included) this module reads each visual
shape (``getVisualShapeData``) and its link's pose, and casts the camera's rays
at the shapes in pure numpy:

- a box, and a cylinder as TinyRenderer draws it (a faceted hull,
  :func:`tiny_cylinder_solid`), are convex polytopes ``n_i . p <= d_i``. From
  above, the first surface is the lowest of the upward faces' planes, where that
  lies above the highest downward one; in a pinhole view, a ray inside the
  silhouette (the hull of the projected corners) enters through the last of the
  faces the camera is outside of; a solid that the near plane cuts falls back
  to the slab test (largest entering ``t`` against smallest leaving ``t``);
- a sphere is solved in closed form.

Only the rays inside a shape's projected bounds are cast at it, so the cost is
per shape and per covered pixel, not per image pixel. The two cameras are the
fast path's orthographic one (:class:`OrthoGrid`, rays straight down through
sample centres) and the stitched path's pinhole views (``shared.camera``
intrinsics, OpenCV axes); both give the same samples as the TinyRenderer calls
they replace (``Scene.heightmap``, ``shared.sim.camera.render_depth``):
tests/test_render.py measures the agreement on every task, both paths.
"""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass, field

import numpy as np
import pybullet
from numpy.typing import NDArray
from pybullet_utils.bullet_client import BulletClient

from shared.camera import Intrinsics, Pose3

CYLINDER_SIDES = 32
"""Points on each end circle of the hull pybullet makes of a cylinder to draw it
(TinyRendererVisualShapeConverter)."""
TINY_MARGIN = 0.001
"""Metres: the collision margin that hull's tessellation adds (measured: a drawn
cylinder reads 1 mm taller and wider than its shape; a box reads exact)."""

MAX_CACHED = 256
"""Local solids a reader keeps before it starts afresh (randomised sizes are new geometry)."""

Mat = NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Solid:
    """A convex polytope in the world frame: the points with ``normals @ p <= offsets``."""

    normals: Mat
    """(F, 3) outward unit normals."""
    offsets: Mat
    """(F,) plane offsets."""
    vertices: Mat
    """(V, 3) corners, for the projected bounds."""
    faces: tuple[tuple[int, ...], ...]
    """Each face's corners (indices into ``vertices``) in order around it, one per normal."""
    edges: NDArray[np.intp] = field(default_factory=lambda: np.zeros((0, 2), np.intp))
    """(E, 2) vertex pairs joined by an edge (derived from ``faces`` when left empty)."""

    def __post_init__(self) -> None:
        if len(self.edges) == 0:
            pairs = {
                (min(a, b), max(a, b))
                for face in self.faces
                for a, b in zip(face, face[1:] + face[:1], strict=True)
            }
            object.__setattr__(self, "edges", np.array(sorted(pairs), np.intp).reshape(-1, 2))


@dataclass(frozen=True, eq=False)
class Ball:
    """A sphere in the world frame."""

    centre: Mat
    radius: float


Shape = Solid | Ball


@dataclass(frozen=True)
class OrthoGrid:
    """Vertical rays down from height ``top`` through a grid of sample centres."""

    x0: float
    """x of column 0's samples."""
    y0: float
    """y of row 0's samples (rows run along -y)."""
    step: float
    """Metres between samples."""
    shape: tuple[int, int]
    """(rows, cols) of samples."""
    top: float
    """Height the rays start from (the camera)."""
    near: float
    """Nearest distance drawn, below ``top``."""
    far: float
    """Farthest distance drawn."""


def box_solid(half: tuple[float, float, float]) -> Solid:
    """An axis-aligned box about the origin."""
    h = np.asarray(half, dtype=np.float64)
    eye = np.eye(3)
    normals = np.concatenate([eye, -eye])
    offsets = np.concatenate([h, h])
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)])
    # Corner 4 bx + 2 by + bz has coordinates (-1)^(b + 1); faces in the normals' order.
    faces = ((4, 5, 7, 6), (2, 3, 7, 6), (1, 3, 7, 5), (0, 1, 3, 2), (0, 1, 5, 4), (0, 2, 6, 4))
    return Solid(normals, offsets, corners * h, faces)


def _unit_sphere_42() -> Mat:
    """Bullet's 42 hull sample directions (btShapeHull): an icosahedron's 12 corners,
    one at each pole, and its 30 edge midpoints pushed out to the unit sphere."""
    el = math.atan(0.5)
    corners = [(0.0, 0.0, -1.0), (0.0, 0.0, 1.0)]
    for k in range(5):
        for az, z in (
            (math.radians(72 * k - 36), -math.sin(el)),
            (math.radians(72 * k), math.sin(el)),
        ):
            corners.append((math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), z))
    v = np.array(corners)
    d = np.linalg.norm(v[:, None] - v[None], axis=-1)
    edge = d[d > 1e-9].min()
    i, j = np.nonzero(np.triu(np.abs(d - edge) < 1e-6))
    mids = v[i] + v[j]
    return np.concatenate([v, mids / np.linalg.norm(mids, axis=1, keepdims=True)])


def hull_solid(points: Mat, eps: float = 1e-10) -> Solid:
    """The convex hull of a few points (tens), by testing the plane of every triple."""
    p = np.asarray(
        np.unique(np.round(np.asarray(points, dtype=np.float64), 12), axis=0), np.float64
    )
    i, j, k = (a.ravel() for a in np.meshgrid(*[np.arange(len(p))] * 3, indexing="ij"))
    keep = (i < j) & (j < k)
    i, j, k = i[keep], j[keep], k[keep]
    n = np.cross(p[j] - p[i], p[k] - p[i])
    norm = np.linalg.norm(n, axis=1)
    ok = norm > eps
    n = n[ok] / norm[ok, None]
    d = np.sum(n * p[i[ok]], 1)
    side = p @ n.T - d
    below, above = (side <= eps).all(0), (side >= -eps).all(0)
    n = np.concatenate([n[below], -n[above]])
    d = np.concatenate([d[below], -d[above]])
    _, first = np.unique(np.round(np.c_[n, d], 8), axis=0, return_index=True)
    n, d = n[np.sort(first)], d[np.sort(first)]
    faces = []
    for nf, df in zip(n, d, strict=True):
        on = np.flatnonzero(np.abs(p @ nf - df) < 1e-8)
        centre = p[on].mean(0)
        e1 = p[on[0]] - centre
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(nf, e1)
        rel = p[on] - centre
        faces.append(tuple(int(x) for x in on[np.argsort(np.arctan2(rel @ e2, rel @ e1))]))
    return Solid(n, d, p, tuple(faces))


def tiny_cylinder_solid(
    radius: float, half_length: float, sides: int = CYLINDER_SIDES, margin: float = TINY_MARGIN
) -> Solid:
    """The solid TinyRenderer draws for a cylinder.

    pybullet makes a convex hull shape of ``sides`` points on each end circle
    (vertex i at angle 2 pi i / sides from +y towards +x, top then bottom),
    and Bullet's btShapeHull tessellates it as the hull of its support points,
    margin included, in 42 directions: a faceted, slightly larger cylinder.
    """
    a = 2 * math.pi * np.arange(sides) / sides
    ring = np.stack([radius * np.sin(a), radius * np.cos(a)], 1)
    verts = np.stack(
        [np.c_[ring, np.full(sides, half_length)], np.c_[ring, np.full(sides, -half_length)]], 1
    ).reshape(-1, 3)
    dirs = _unit_sphere_42()
    support = verts[np.argmax(dirs @ verts.T, axis=1)] + margin * dirs
    return hull_solid(support)


def _rotation(q: tuple[float, float, float, float] | NDArray[np.float64]) -> Mat:
    x, y, z, w = (float(v) for v in q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


class ShapeReader:
    """Reads a client's visual shapes and poses into world-frame :data:`Shape` s.

    Local solids are built once per geometry and kept by this reader (one per
    scene), so each render costs one pose query per link.
    """

    def __init__(self, client: BulletClient, cylinder_sides: int = CYLINDER_SIDES) -> None:
        self.client = client
        self.cylinder_sides = cylinder_sides
        self._local: dict[tuple[int, tuple[float, ...]], Solid | float] = {}

    def _local_shape(self, geom: int, dims: tuple[float, ...]) -> Solid | float | None:
        key = (geom, tuple(dims))
        if key not in self._local:
            if len(self._local) >= MAX_CACHED:  # tasks that resize objects every episode
                self._local.clear()
            if geom == pybullet.GEOM_BOX:
                self._local[key] = box_solid((dims[0] / 2, dims[1] / 2, dims[2] / 2))
            elif geom == pybullet.GEOM_CYLINDER:
                self._local[key] = tiny_cylinder_solid(dims[1], dims[0] / 2, self.cylinder_sides)
            elif geom == pybullet.GEOM_SPHERE:
                self._local[key] = float(dims[0])
            else:
                return None
        return self._local[key]

    def shapes(self, skip: Collection[int] = ()) -> list[Shape]:
        """Every drawable visual shape of every body not in ``skip``, in the world frame.

        Raises for a geometry this module cannot draw (meshes, planes, capsules),
        so a scene that grows one fails loudly rather than rendering without it.
        """
        c = self.client
        out: list[Shape] = []
        for i in range(c.getNumBodies()):
            body = c.getBodyUniqueId(i)
            if body in skip:
                continue
            frames: dict[int, tuple[Mat, Mat]] = {}
            for entry in c.getVisualShapeData(body):
                link, geom, dims, lpos, lorn = entry[1], entry[2], entry[3], entry[5], entry[6]
                local = self._local_shape(geom, dims)
                if local is None:
                    raise NotImplementedError(
                        f"body {body} link {link}: geometry type {geom} is not drawn"
                    )
                if link not in frames:
                    if link < 0:
                        p, q = c.getBasePositionAndOrientation(body)
                    else:
                        state = c.getLinkState(body, link, computeForwardKinematics=True)
                        p, q = state[4], state[5]
                    frames[link] = (np.asarray(p, dtype=np.float64), _rotation(q))
                lp, lr = frames[link]
                rot = lr @ _rotation(lorn)
                pos = lp + lr @ np.asarray(lpos, dtype=np.float64)
                if isinstance(local, float):
                    out.append(Ball(pos, local))
                else:
                    n = local.normals @ rot.T
                    out.append(
                        Solid(
                            n,
                            local.offsets + n @ pos,
                            local.vertices @ rot.T + pos,
                            local.faces,
                            local.edges,
                        )
                    )
        return out


def _slab(no: Mat, nd: Mat, offsets: Mat) -> Mat:
    """Entry distance of rays (last axis: faces) into a convex polytope; inf on a miss.

    ``no`` = n . origin and ``nd`` = n . direction per face. A ray parallel to a
    face (nd = 0) is inside or outside that face for every t.
    """
    nd = np.where(nd == 0.0, -1e-300, nd)
    with np.errstate(divide="ignore", over="ignore", invalid="ignore"):
        t = (offsets - no) / nd
    t_in = np.where(nd < 0, t, -np.inf).max(axis=-1)
    t_out = np.where(nd > 0, t, np.inf).min(axis=-1)
    return np.where(t_in <= t_out, t_in, np.inf)


def _ball(origin: Mat, direction: Mat, ball: Ball) -> Mat:
    """Entry distance of rays (…, 3) into a sphere; inf on a miss."""
    oc = origin - ball.centre
    a = np.sum(direction * direction, -1)
    b = np.sum(oc * direction, -1)
    cc = np.sum(oc * oc, -1) - ball.radius**2
    disc = b * b - a * cc
    with np.errstate(invalid="ignore"):
        t = (-b - np.sqrt(disc)) / a
    return np.where(disc >= 0, t, np.inf)


def _span(lo: float, hi: float, n: int) -> tuple[int, int]:
    """Sample indices i in [0, n) with lo <= i <= hi, as a half-open range."""
    a = max(0, math.ceil(lo - 1e-9))
    b = min(n, math.floor(hi + 1e-9) + 1)
    return a, b


VERTICAL = 1e-6
"""|n_z| below which a face counts as vertical seen from above (its plane then
leans by under a micrometre over any shape's height)."""


def _top_surface(s: Solid, xs: Mat, ys: Mat) -> Mat:
    """Height of the first surface of ``s`` met going down at each (y, x); -inf if none.

    Seen from above, a convex solid's top is the lowest of its upward faces'
    planes, its bottom the highest of its downward ones, and a vertical ray
    crosses it where the top lies above the bottom, inside every vertical face.
    Each plane is z = a x + b y + c, summed over an (x, face) and a (y, face) table.
    """
    n, d = s.normals, s.offsets
    nz = n[:, 2]
    up, down = nz > VERTICAL, nz < -VERTICAL
    side = ~(up | down)

    def planes(sel: NDArray[np.bool_]) -> Mat:
        inv = 1.0 / nz[sel]
        return (ys[:, None] * (-n[sel, 1] * inv))[:, None, :] + (
            xs[:, None] * (-n[sel, 0] * inv) + d[sel] * inv
        )[None, :, :]

    top = planes(up).min(-1)
    hit = top >= planes(down).max(-1)
    if side.any():
        reach = (ys[:, None] * n[side, 1])[:, None, :] + (xs[:, None] * n[side, 0] - d[side])[None]
        hit &= reach.max(-1) <= 0
    return np.where(hit, top, -np.inf)


def ortho_distance(shapes: list[Shape], grid: OrthoGrid) -> Mat:
    """(rows, cols) distance down from ``grid.top`` to the first surface; inf where none."""
    rows, cols = grid.shape
    dist = np.full(grid.shape, np.inf)
    z_hi, z_lo = grid.top - grid.near, grid.top - grid.far
    for s in shapes:
        if isinstance(s, Ball):
            lo = s.centre - s.radius
            hi = s.centre + s.radius
        else:
            lo, hi = s.vertices.min(0), s.vertices.max(0)
        if lo[2] > z_hi or hi[2] < z_lo:
            continue
        c0, c1 = _span((lo[0] - grid.x0) / grid.step, (hi[0] - grid.x0) / grid.step, cols)
        r0, r1 = _span((grid.y0 - hi[1]) / grid.step, (grid.y0 - lo[1]) / grid.step, rows)
        if c0 >= c1 or r0 >= r1:
            continue
        xs = grid.x0 + np.arange(c0, c1) * grid.step
        ys = grid.y0 - np.arange(r0, r1) * grid.step
        if isinstance(s, Ball):
            gx, gy = np.meshgrid(xs, ys)
            origin = np.stack([gx, gy, np.full_like(gx, grid.top)], -1)
            t = _ball(origin, np.array([0.0, 0.0, -1.0]), s)
        else:
            t = grid.top - _top_surface(s, xs, ys)
        t = np.where((t >= grid.near) & (t <= grid.far), t, np.inf)
        block = dist[r0:r1, c0:c1]
        np.minimum(block, t, out=block)
    return dist


def _front(
    s: Solid,
    u: Mat,
    v: Mat,
    rot: Mat,
    centre: Mat,
    intrinsics: Intrinsics,
    cols: NDArray[np.int_],
    rows: NDArray[np.int_],
) -> Mat:
    """Entry z-depth into ``s``, wholly in front of the camera, at pixels (rows x cols);
    ``u``, ``v``: its corners' pixel coordinates.

    A convex solid's silhouette is the hull of its projected corners, so each row
    crosses it between the extreme crossings of its projected edges; a ray inside
    enters last through one of the faces the camera lies outside of (those with
    n . c > d), so its entry is the largest of their plane distances.
    """
    i, j = s.edges[:, 0], s.edges[:, 1]
    dv = v[j] - v[i]
    with np.errstate(divide="ignore", invalid="ignore"):
        k = (rows[:, None] - v[i]) / dv
    crossing = (k >= 0) & (k <= 1) & (dv != 0)
    ux = u[i] + k * (u[j] - u[i])
    lo = np.where(crossing, ux, np.inf).min(1)
    hi = np.where(crossing, ux, -np.inf).max(1)
    inside = (cols >= lo[:, None] - 1e-9) & (cols <= hi[:, None] + 1e-9)
    gap = s.offsets - s.normals @ centre
    facing = gap < 0
    nr = s.normals[facing] @ rot
    a = (cols - intrinsics.cx) / intrinsics.fx
    b = (rows - intrinsics.cy) / intrinsics.fy
    nd = (b[:, None] * nr[:, 1])[:, None, :] + (a[:, None] * nr[:, 0] + nr[:, 2])[None, :, :]
    with np.errstate(divide="ignore"):
        t = (gap[facing] / nd).max(-1)
    return np.where(inside, t, np.inf)


def pinhole_depth(
    shapes: list[Shape], intrinsics: Intrinsics, pose: Pose3, near: float, far: float
) -> NDArray[np.float32]:
    """(H, W) metric z-depth seen from world_from_camera ``pose``; 0 where nothing is hit.

    Pixel (u, v) looks along ((u - cx) / fx, (v - cy) / fy, 1) in the camera's
    OpenCV frame, so the ray parameter of that direction is the z-depth itself.
    A solid wholly in front of the camera is drawn within its silhouette
    (:func:`_front`); one the near plane cuts, by the slab test over the view.
    """
    w, h = intrinsics.width, intrinsics.height
    m = pose.matrix()
    rot, centre = m[:3, :3], m[:3, 3]
    depth = np.full((h, w), np.inf, dtype=np.float32)
    for s in shapes:
        if isinstance(s, Ball):
            verts = s.centre + s.radius * np.array(
                [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], float
            )
        else:
            verts = s.vertices
        cam = (verts - centre) @ rot
        if cam[:, 2].max() < near or cam[:, 2].min() > far:
            continue
        ahead = bool(cam[:, 2].min() > near)
        if ahead:
            us = intrinsics.fx * cam[:, 0] / cam[:, 2] + intrinsics.cx
            vs = intrinsics.fy * cam[:, 1] / cam[:, 2] + intrinsics.cy
            c0, c1 = _span(us.min(), us.max(), w)
            r0, r1 = _span(vs.min(), vs.max(), h)
        else:
            c0, c1, r0, r1 = 0, w, 0, h
        if c0 >= c1 or r0 >= r1:
            continue
        a = (np.arange(c0, c1) - intrinsics.cx) / intrinsics.fx
        b = (np.arange(r0, r1) - intrinsics.cy) / intrinsics.fy
        if isinstance(s, Ball):
            ga, gb = np.meshgrid(a, b)
            dirs = np.stack([ga, gb, np.ones_like(ga)], -1) @ rot.T
            t = _ball(centre, dirs, s)
        elif ahead:
            t = _front(s, us, vs, rot, centre, intrinsics, np.arange(c0, c1), np.arange(r0, r1))
        else:
            nr = s.normals @ rot
            nd = b[:, None, None] * nr[:, 1] + a[None, :, None] * nr[:, 0] + nr[:, 2]
            t = _slab(s.normals @ centre, nd, s.offsets)
        if not ahead or cam[:, 2].max() > far:
            t = np.where((t >= near) & (t <= far), t, np.inf)
        block = depth[r0:r1, c0:c1]
        np.minimum(block, t, out=block)
    depth[np.isinf(depth)] = 0.0
    return depth
