"""A structured-light depth sensor's errors, applied to rendered depth images.

Structured-light sensors (the paper's Structure IO) measure disparity, so
depth error grows with z squared; they quantise disparity to a sub-pixel step,
lose pixels at depth discontinuities, and leave holes where the pattern is not
seen. All randomness comes from the generator passed in.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.camera import Intrinsics
from shared.stitching import depth_edges


@dataclass(frozen=True)
class DepthNoise:
    """Parameters of the noise model."""

    baseline: float = 0.075
    """Projector-camera baseline in metres."""
    disparity_sigma: float = 0.05
    """Gaussian disparity noise in pixels."""
    disparity_step: float = 0.125
    """Disparity quantisation in pixels (1/8 px)."""
    edge_jump: float = 0.01
    """A depth step above this (metres) between 4-neighbours marks an edge."""
    edge_dropout: float = 0.5
    """Probability that an edge pixel reads invalid."""
    holes: int = 3
    """Random elliptical holes per image."""
    hole_radius: tuple[float, float] = (2.0, 8.0)
    """Hole radius range in pixels."""


def apply_depth_noise(
    depth: NDArray[np.floating], intrinsics: Intrinsics, noise: DepthNoise, rng: np.random.Generator
) -> NDArray[np.float32]:
    """A noisy copy of a metric depth image (0 marks invalid, before and after)."""
    z = np.asarray(depth, dtype=np.float64)
    valid = z > 0
    fb = intrinsics.fx * noise.baseline
    disp = np.where(valid, fb / np.where(valid, z, 1.0), 0.0)
    disp = disp + rng.normal(0.0, noise.disparity_sigma, z.shape)
    disp = np.round(disp / noise.disparity_step) * noise.disparity_step
    out = np.where(valid & (disp > 0), fb / np.where(disp > 0, disp, 1.0), 0.0)
    edge = depth_edges(z, noise.edge_jump)
    out[edge & (rng.random(z.shape) < noise.edge_dropout)] = 0.0
    h, w = z.shape
    rows, cols = np.mgrid[0:h, 0:w]
    for _ in range(noise.holes):
        r0, c0 = rng.uniform(0, h), rng.uniform(0, w)
        ra, rb = rng.uniform(*noise.hole_radius, size=2)
        out[((rows - r0) / ra) ** 2 + ((cols - c0) / rb) ** 2 <= 1.0] = 0.0
    return out.astype(np.float32)
