"""Fuse depth images from calibrated cameras into one top-down heightmap.

Every valid depth pixel is back-projected to a workspace point (shared.camera),
and each point lands in the heightmap cell whose square contains its (x, y).
A cell keeps the highest z of all points of all views that land in it, so it
reports the top of whatever surface it sees, and the side faces a camera sees
at an angle never lower a cell below that top. Heights are metres above the
table, clipped at 0; cells no point reached are 0 and marked invalid. The grid
follows docs/contracts.md: rows along -y, columns along +x, ``origin`` the
(x, y) of the centre of cell (0, 0).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from shared.camera import Intrinsics, Pose3
from shared.cleaning import clean_heightmap
from shared.heightmap import Heightmap, centred_origin


class View(NamedTuple):
    """One depth image with the camera that took it."""

    depth: NDArray[np.floating]
    """(H, W) metric z-depth along the optical axis; 0 or non-finite is invalid."""
    intrinsics: Intrinsics
    """The camera's pinhole intrinsics."""
    pose: Pose3
    """world_from_camera, OpenCV camera axes (x right, y down, z forward)."""


@dataclass(frozen=True)
class HeightmapGrid:
    """The cells of an output heightmap in the workspace frame."""

    shape: tuple[int, int]
    """(H, W) in cells."""
    pixel_size: float
    """Metres per cell, the same along rows and columns."""
    origin: tuple[float, float]
    """Workspace (x, y) in metres of the centre of cell (0, 0)."""

    def __post_init__(self) -> None:
        if len(self.shape) != 2 or min(self.shape) < 1:
            raise ValueError(f"grid shape must be two positive sizes, got {self.shape}")
        if not self.pixel_size > 0:
            raise ValueError(f"pixel_size must be positive, got {self.pixel_size}")

    @classmethod
    def centred(cls, shape: tuple[int, int], pixel_size: float) -> HeightmapGrid:
        """The grid whose centre is the workspace origin."""
        return cls(shape, pixel_size, centred_origin(shape, pixel_size))


@dataclass(frozen=True, eq=False)
class StitchResult:
    """A stitched heightmap and which of its cells were observed."""

    heightmap: Heightmap
    """float32 heights in metres above the table; unknown cells are 0."""
    valid: NDArray[np.bool_]
    """(H, W) True where at least one point landed (or, with fill_holes, was filled)."""

    def cleaned(self) -> Heightmap:
        """The heightmap cleaned with its mask (``shared.cleaning.clean_heightmap``): what
        the simulator's stitched path and the robot client send a policy."""
        hm = self.heightmap
        return Heightmap(clean_heightmap(hm.data, self.valid).data, hm.pixel_size, hm.origin)


def stitch(
    views: Sequence[View],
    grid: HeightmapGrid,
    fill_holes: bool = False,
    max_jump: float | None = 0.005,
) -> StitchResult:
    """Max-z fusion of ``views`` into ``grid``.

    Pixels whose depth differs from a 4-neighbour by more than ``max_jump``
    metres are dropped first (None keeps all): they lie on surfaces seen edge
    on, such as the sides of objects, or are a sensor's flying pixels, and
    under max fusion they would raise the cells just outside an object to its
    full height.

    With ``fill_holes``, an unobserved cell whose four edge neighbours are all
    observed takes the highest of their heights and becomes valid. Such single
    holes come from the gaps between camera rays where a pixel's footprint on
    the table is wider than a cell; taking the max matches the max fusion, so a
    hole beside an object's top edge reads as the top rather than a ramp.
    """
    h, w = grid.shape
    best = np.full(h * w, -np.inf, dtype=np.float32)
    for view in views:
        cell, z = _cells_and_heights(view, grid, max_jump)
        np.maximum.at(best, cell, z)
    top = best.reshape(h, w)
    valid = np.isfinite(top)
    data = np.where(valid, np.maximum(top, np.float32(0.0)), np.float32(0.0)).astype(np.float32)
    if fill_holes:
        data, valid = _fill_single_holes(data, valid)
    return StitchResult(Heightmap(data, grid.pixel_size, grid.origin), valid)


def depth_edges(depth: NDArray[np.floating], max_jump: float) -> NDArray[np.bool_]:
    """Pixels with a 4-neighbour whose depth differs by more than ``max_jump``."""
    out = np.zeros(depth.shape, dtype=bool)
    jump_x = np.abs(np.diff(depth, axis=1)) > max_jump
    jump_y = np.abs(np.diff(depth, axis=0)) > max_jump
    out[:, 1:] |= jump_x
    out[:, :-1] |= jump_x
    out[1:, :] |= jump_y
    out[:-1, :] |= jump_y
    return out


def _cells_and_heights(
    view: View, grid: HeightmapGrid, max_jump: float | None
) -> tuple[NDArray[np.intp], NDArray[np.float32]]:
    """Flat grid cell and world z of each valid pixel of ``view`` that lands in ``grid``.

    This is to_world(deproject(depth)) fused per coordinate: the world point of
    pixel (u, v) at depth d is t + d R (xn_u, yn_v, 1), and the (W,) and (H,)
    normalised coordinates broadcast, so no (H, W, 3) array is built. That
    keeps four 640x480 views well inside the stitching time budget.
    """
    f32 = np.float32
    intr, depth = view.intrinsics, np.asarray(view.depth, dtype=np.float32)
    if depth.shape != intr.shape:
        raise ValueError(f"depth shape {depth.shape} does not match intrinsics {intr.shape}")
    r = view.pose.rotation.astype(f32)
    t = view.pose.translation.astype(f32)
    xn = (np.arange(intr.width, dtype=f32) - f32(intr.cx)) / f32(intr.fx)
    yn = (np.arange(intr.height, dtype=f32) - f32(intr.cy)) / f32(intr.fy)
    d = np.where(np.isfinite(depth) & (depth > 0), depth, f32(np.nan))
    if max_jump is not None:
        d = np.where(depth_edges(d, max_jump), f32(np.nan), d)

    def world(i: int) -> NDArray[np.float32]:
        return t[i] + d * (r[i, 0] * xn[None, :] + (r[i, 1] * yn + r[i, 2])[:, None])

    inv_ps = f32(1.0 / grid.pixel_size)
    # Cell (r, c) covers its centre +- pixel_size / 2, hence the +0.5 before flooring.
    col = np.floor((world(0) - f32(grid.origin[0])) * inv_ps + f32(0.5)).ravel()
    row = np.floor((f32(grid.origin[1]) - world(1)) * inv_ps + f32(0.5)).ravel()
    z = world(2).ravel()
    h, w = grid.shape
    # NaN (invalid) pixels fail every comparison, so this drops them too.
    inside = (col >= 0) & (col < w) & (row >= 0) & (row < h)
    cell = row[inside].astype(np.intp) * w + col[inside].astype(np.intp)
    return cell, z[inside]


def _fill_single_holes(
    data: NDArray[np.float32], valid: NDArray[np.bool_]
) -> tuple[NDArray[np.float32], NDArray[np.bool_]]:
    """Fill invalid cells whose four edge neighbours are valid with their max."""
    pad_v = np.pad(valid, 1, constant_values=False)
    pad_d = np.pad(data, 1)
    neighbours_v = (pad_v[:-2, 1:-1], pad_v[2:, 1:-1], pad_v[1:-1, :-2], pad_v[1:-1, 2:])
    neighbours_d = (pad_d[:-2, 1:-1], pad_d[2:, 1:-1], pad_d[1:-1, :-2], pad_d[1:-1, 2:])
    hole = ~valid & np.logical_and.reduce(neighbours_v)
    filled = np.where(hole, np.maximum.reduce(neighbours_d), data).astype(np.float32)
    return filled, valid | hole
