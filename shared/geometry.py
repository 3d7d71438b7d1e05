"""Rotated, zero-padded crops: the deictic action image crop(I, a_m) of Eq. 2.

All functions are pure. A crop of side ``size`` centred on pixel (r0, c0) with
orientation theta samples the image bilinearly at

    p + R(theta) . d,     d = (u, v) for u, v in {-(size-1)/2, ..., (size-1)/2}

where (u, v) are the patch's own axes: u along the pose's x axis (the jaws'
closing direction), v along the pose's y axis. Patch row i runs along -v and
patch column j along +u, so at theta = 0 a crop is a plain window of the image.
Samples outside the image read 0 (Eq. 2's zero padding).
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

SNAP = 1e-9
"""Pixels: sample points this close to a pixel centre snap onto it."""


class BilinearTaps(NamedTuple):
    """Where and how much each patch pixel reads from a flattened image.

    ``pixel`` points into ``image.ravel()`` extended by one trailing zero, so an
    out-of-image tap reads index H*W (value 0) with weight 0.
    """

    pixel: NDArray[np.int64]
    """(n, size, size, 4) flat pixel indices; H*W marks the zero pad."""
    weight: NDArray[np.float64]
    """(n, size, size, 4) bilinear weights, summing to 1 inside the image."""


def wrap_angle(angle: float, period: float = 2 * math.pi) -> float:
    """``angle`` folded into [-period / 2, period / 2) (period pi: a symmetric gripper)."""
    return (angle + period / 2) % period - period / 2


def equivalent_theta(theta: float, reference: float) -> float:
    """The jaw angle equal to ``theta`` modulo pi nearest ``reference`` (the jaws are
    symmetric): a turn from ``reference`` the short way."""
    return reference + wrap_angle(theta - reference, math.pi)


def patch_offsets(size: int) -> NDArray[np.float64]:
    """(size, size, 2) patch-frame offsets (u, v) in pixels of each patch pixel."""
    if size < 1:
        raise ValueError(f"crop size must be >= 1, got {size}")
    half = (size - 1) / 2.0
    j = np.arange(size, dtype=np.float64) - half
    u = np.broadcast_to(j[None, :], (size, size))
    v = np.broadcast_to(-j[:, None], (size, size))
    return np.stack([u, v], axis=-1)


def sample_points(
    centers_rc: NDArray[np.floating],
    thetas: NDArray[np.floating],
    size: int,
    spacing: float = 1.0,
) -> NDArray[np.float64]:
    """(n, size, size, 2) fractional (row, col) image points sampled by n crops whose
    samples lie ``spacing`` pixels apart (a foveated patch's coarse context: > 1)."""
    centers = np.asarray(centers_rc, dtype=np.float64).reshape(-1, 2)
    th = np.broadcast_to(np.asarray(thetas, dtype=np.float64), (centers.shape[0],))
    d = patch_offsets(size) * spacing
    u, v = d[..., 0], d[..., 1]
    c = np.cos(th)[:, None, None]
    s = np.sin(th)[:, None, None]
    # Workspace offset R(theta) (u, v); rows run along -y, columns along +x.
    dx = c * u - s * v
    dy = s * u + c * v
    rows = centers[:, 0, None, None] - dy
    cols = centers[:, 1, None, None] + dx
    return np.stack([rows, cols], axis=-1)


def bilinear_taps(points_rc: NDArray[np.floating], shape: tuple[int, int]) -> BilinearTaps:
    """The four bilinear taps of each point in an image of ``shape``, zero outside.

    Points within ``SNAP`` pixels of a pixel centre read that pixel alone, so
    round-off in world <-> pixel maps cannot leak weight into its neighbours.
    """
    h, w = shape
    pts = np.asarray(points_rc, dtype=np.float64)
    near = np.round(pts)
    pts = np.where(np.abs(pts - near) < SNAP, near, pts)
    r, c = pts[..., 0], pts[..., 1]
    r0 = np.floor(r)
    c0 = np.floor(c)
    fr = r - r0
    fc = c - c0
    rows = np.stack([r0, r0, r0 + 1, r0 + 1], axis=-1).astype(np.int64)
    cols = np.stack([c0, c0 + 1, c0, c0 + 1], axis=-1).astype(np.int64)
    weight = np.stack([(1 - fr) * (1 - fc), (1 - fr) * fc, fr * (1 - fc), fr * fc], axis=-1)
    inside = (rows >= 0) & (rows < h) & (cols >= 0) & (cols < w)
    index = np.where(inside, rows * w + cols, h * w)
    weight = np.where(inside, weight, 0.0)
    return BilinearTaps(pixel=index, weight=weight)


def crop_taps(
    centers_rc: NDArray[np.floating],
    thetas: NDArray[np.floating],
    size: int,
    shape: tuple[int, int],
    spacing: float = 1.0,
) -> BilinearTaps:
    """Taps of n rotated crops of side ``size`` (samples ``spacing`` px apart) from an
    image of ``shape``."""
    return bilinear_taps(sample_points(centers_rc, thetas, size, spacing), shape)


def apply_taps(image: NDArray[np.floating], taps: BilinearTaps) -> NDArray[np.float32]:
    """Read the patches that ``taps`` describe out of a 2-D image."""
    flat = np.append(np.asarray(image, dtype=np.float64).ravel(), 0.0)
    return (flat[taps.pixel] * taps.weight).sum(axis=-1).astype(np.float32)


def crop(
    image: NDArray[np.floating], center_rc: tuple[float, float], theta: float, size: int
) -> NDArray[np.float32]:
    """Eq. 2's crop(I, a_m): the (size, size) patch centred on and aligned with a pose."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"crop needs a 2-D image, got shape {img.shape}")
    taps = crop_taps(np.asarray([center_rc]), np.asarray([theta]), size, img.shape)
    return apply_taps(img, taps)[0]


def crop_many(
    image: NDArray[np.floating],
    centers_rc: NDArray[np.floating],
    thetas: NDArray[np.floating],
    size: int,
) -> NDArray[np.float32]:
    """(n, size, size) crops at n poses of one image."""
    img = np.asarray(image)
    if img.ndim != 2:
        raise ValueError(f"crop needs a 2-D image, got shape {img.shape}")
    return apply_taps(img, crop_taps(centers_rc, thetas, size, img.shape))


def held_tcp_xy(
    tcp_xy: tuple[float, float],
    tcp_theta: float,
    held_xy: tuple[float, float],
    target_xy: tuple[float, float],
    theta: float,
) -> tuple[float, float]:
    """TCP (x, y) that, with the jaws turned to ``theta``, puts a held object's centre on target.

    A held object moves rigidly with the jaws, so its offset in the jaws' frame
    (measured with the TCP at ``tcp_xy``, jaws at ``tcp_theta``, object centre at
    ``held_xy``) turns with them.
    """
    c, s = np.cos(tcp_theta), np.sin(tcp_theta)
    dx, dy = held_xy[0] - tcp_xy[0], held_xy[1] - tcp_xy[1]
    u, v = c * dx + s * dy, -s * dx + c * dy
    c, s = np.cos(theta), np.sin(theta)
    return float(target_xy[0] - (c * u - s * v)), float(target_xy[1] - (s * u + c * v))


class Rect:
    """A rectangle in the table plane: centre, yaw and half sides along its own x and y."""

    def __init__(self, x: float, y: float, yaw: float, half_u: float, half_v: float) -> None:
        c, s = math.cos(yaw), math.sin(yaw)
        self.axes = np.array([[c, s], [-s, c]])
        local = np.array([[1, 1], [1, -1], [-1, -1], [-1, 1]]) * (half_u, half_v)
        self.corners: NDArray[np.float64] = np.array([x, y]) + local @ self.axes

    def overlaps(self, other: Rect) -> bool:
        """Separating-axis test: no gap along any of the four edge normals."""
        for axis in (*self.axes, *other.axes):
            a, b = self.corners @ axis, other.corners @ axis
            if a.max() <= b.min() or b.max() <= a.min():
                return False
        return True
