"""The heightmap contract (docs/contracts.md): metres above the table, with its grid.

Rows run along -y (row 0 is the far edge) and columns along +x, so the array
looks like a photo taken from above with the robot at the bottom. ``origin`` is
the workspace-frame (x, y) of the centre of pixel (0, 0).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from pydantic import ConfigDict
from pydantic.dataclasses import dataclass as checked_dataclass


@dataclass(frozen=True, eq=False)
class Heightmap:
    """A float32 (H, W) height image in metres, with the grid it lives on."""

    data: NDArray[np.float32]
    """Heights above the table in metres; unknown pixels are 0."""
    pixel_size: float
    """Metres per pixel, the same along rows and columns."""
    origin: tuple[float, float]
    """Workspace-frame (x, y) in metres of the centre of pixel (0, 0)."""

    def __post_init__(self) -> None:
        if self.data.ndim != 2:
            raise ValueError(f"heightmap must be 2-D, got shape {self.data.shape}")
        if self.data.dtype != np.float32:
            raise ValueError(f"heightmap must be float32, got {self.data.dtype}")
        if not self.pixel_size > 0:
            raise ValueError(f"pixel_size must be positive, got {self.pixel_size}")

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) in pixels."""
        h, w = self.data.shape
        return int(h), int(w)


@checked_dataclass(frozen=True, config=ConfigDict(extra="forbid"))
class HeightmapContract:
    """The grid a policy was trained on, which its inputs must match exactly.

    The one contract type of checkpoints, models, the policy server's answers and
    the robot client (a pydantic dataclass: it validates what it is built from and
    is a field type of the API's models). Heightmaps are never resampled to fit.
    """

    shape: tuple[int, int]
    """(H, W) in pixels."""
    pixel_size: float
    """Metres per pixel."""
    origin: tuple[float, float]
    """Workspace-frame (x, y) of the centre of pixel (0, 0)."""

    @classmethod
    def of(cls, hm: Heightmap) -> HeightmapContract:
        """The contract ``hm`` satisfies."""
        return cls(hm.shape, hm.pixel_size, (float(hm.origin[0]), float(hm.origin[1])))

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        return {
            "shape": list(d["shape"]),
            "pixel_size": d["pixel_size"],
            "origin": list(d["origin"]),
        }

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> HeightmapContract:
        return cls(**d)

    def mismatch(
        self, shape: tuple[int, int], pixel_size: float, origin: tuple[float, float]
    ) -> str | None:
        """Why a heightmap on this grid breaks the contract, or None when it fits.

        The shape must be equal, the pixel size equal to 1e-6 relative, and the origin
        within a thousandth of a pixel.
        """
        if tuple(shape) != self.shape:
            return (
                f"heightmap shape {shape[0]}x{shape[1]} differs from the policy's "
                f"{self.shape[0]}x{self.shape[1]}; heightmaps are never resampled"
            )
        if not math.isclose(pixel_size, self.pixel_size, rel_tol=1e-6, abs_tol=0.0):
            return f"pixel_size {pixel_size} m differs from the policy's {self.pixel_size} m"
        tol = 1e-3 * self.pixel_size
        if abs(origin[0] - self.origin[0]) > tol or abs(origin[1] - self.origin[1]) > tol:
            return (
                f"origin {tuple(origin)} differs from the policy's {self.origin} "
                f"(tolerance {tol:g} m)"
            )
        return None


def world_to_pixel(
    xy: NDArray[np.floating], origin: tuple[float, float], pixel_size: float
) -> NDArray[np.float64]:
    """Map workspace (x, y) points, shape (..., 2), to fractional (row, col) pixels."""
    xy = np.asarray(xy, dtype=np.float64)
    col = (xy[..., 0] - origin[0]) / pixel_size
    row = (origin[1] - xy[..., 1]) / pixel_size
    return np.stack([row, col], axis=-1)


def pixel_to_world(
    rc: NDArray[np.floating], origin: tuple[float, float], pixel_size: float
) -> NDArray[np.float64]:
    """Map fractional (row, col) pixels, shape (..., 2), to workspace (x, y) points."""
    rc = np.asarray(rc, dtype=np.float64)
    x = origin[0] + rc[..., 1] * pixel_size
    y = origin[1] - rc[..., 0] * pixel_size
    return np.stack([x, y], axis=-1)


def centred_origin(shape: tuple[int, int], pixel_size: float) -> tuple[float, float]:
    """The origin that puts the workspace-frame (0, 0) at the centre of an (H, W) map."""
    h, w = shape
    return (-(w - 1) * pixel_size / 2.0, (h - 1) * pixel_size / 2.0)
