"""A structured-light depth sensor's errors, applied to rendered depth images.

Structured-light sensors (the paper's Structure IO) measure disparity, so
depth error grows with z squared; they quantise disparity to a sub-pixel step,
lose pixels at depth discontinuities, and leave holes where the pattern is not
seen. All randomness comes from the generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from shared.camera import Intrinsics
from shared.stitching import depth_edges


@dataclass(frozen=True)
class DisparityNoise:
    """Disparity measured with Gaussian error and quantised to a sub-pixel step.

    Depth is fx * baseline / disparity, so its error grows with z squared.
    """

    baseline: float = 0.075
    """Projector-camera baseline in metres."""
    sigma: float = 0.05
    """Gaussian disparity noise in pixels."""
    step: float = 0.125
    """Disparity quantisation in pixels (1/8 px)."""

    def apply(
        self, z: NDArray[np.float64], fx: float, rng: np.random.Generator
    ) -> NDArray[np.float64]:
        """Depth read back through a noisy, quantised disparity (0 stays invalid)."""
        valid = z > 0
        fb = fx * self.baseline
        disp = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
        disp = disp + rng.normal(0.0, self.sigma, z.shape)
        disp = np.round(disp / self.step) * self.step
        return np.where(valid & (disp > 0), fb / np.where(disp > 0, disp, 1.0), 0.0)


@dataclass(frozen=True)
class EdgeDropout:
    """Pixels lost at depth discontinuities, where the pattern is seen by only one side."""

    jump: float = 0.01
    """A depth step above this (metres) between 4-neighbours marks an edge."""
    probability: float = 0.5
    """Probability that an edge pixel reads invalid."""

    def apply(
        self, out: NDArray[np.float64], z: NDArray[np.float64], rng: np.random.Generator
    ) -> NDArray[np.float64]:
        """``out`` with edge pixels of the true depth ``z`` dropped at random."""
        edge = depth_edges(z, self.jump)
        return np.where(edge & (rng.random(z.shape) < self.probability), 0.0, out)


@dataclass(frozen=True)
class Holes:
    """Elliptical regions where the pattern is not seen at all."""

    count: int = 3
    """Random elliptical holes per image."""
    radius: tuple[float, float] = (2.0, 8.0)
    """Hole radius range in pixels."""

    def apply(self, out: NDArray[np.float64], rng: np.random.Generator) -> NDArray[np.float64]:
        """``out`` with ``count`` random ellipses read invalid."""
        h, w = out.shape
        rows, cols = np.mgrid[0:h, 0:w]
        out = out.copy()
        for _ in range(self.count):
            r0, c0 = rng.uniform(0, h), rng.uniform(0, w)
            ra, rb = rng.uniform(*self.radius, size=2)
            out[((rows - r0) / ra) ** 2 + ((cols - c0) / rb) ** 2 <= 1.0] = 0.0
        return out


@dataclass(frozen=True)
class DepthNoise:
    """The noise model: the sensor's three sources of error, applied in this order."""

    disparity: DisparityNoise = field(default_factory=DisparityNoise)
    """Error of each depth reading."""
    edges: EdgeDropout = field(default_factory=EdgeDropout)
    """Readings lost at discontinuities."""
    holes: Holes = field(default_factory=Holes)
    """Readings lost where the pattern is not seen."""


def apply_depth_noise(
    depth: NDArray[np.floating], intrinsics: Intrinsics, noise: DepthNoise, rng: np.random.Generator
) -> NDArray[np.float32]:
    """A noisy copy of a metric depth image (0 marks invalid, before and after)."""
    z = np.asarray(depth, dtype=np.float64)
    out = noise.disparity.apply(z, intrinsics.fx, rng)
    out = noise.edges.apply(out, z, rng)
    return noise.holes.apply(out, rng).astype(np.float32)
