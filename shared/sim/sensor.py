"""An active-stereo depth sensor (RealSense D415/D435 class) applied to rendered views.

The renderer gives true depth from the true camera pose. :func:`sense` turns
each view into what a calibrated cell would hand the stitcher:

- **holes** where the second imager cannot see the point (the stereo
  occlusion band on the side of each depth step facing away from it), where
  the projector's pattern cannot reach (its own shadow band, lost with a
  probability: real surfaces keep some passive texture), nearer than the
  sensor's Min-Z (its disparity search range), and on surfaces the episode
  chose as dark or specular;
- **flying pixels** at depth steps, reading a mix of the near and far depth;
- **range noise**: disparity error ``subpixel`` (px RMS) becomes a depth error
  of RMS z^2 * subpixel / (focal * baseline), focal in the sensor's own pixels;
- **quantisation** to the depth unit;
- **calibration error**, drawn once per episode (:func:`draw_episode`): the
  stitcher is told a camera pose off the true one by a small rigid motion
  (mm, degrees) and a focal length off by a scale factor.

Every parameter, its value in the presets and its source are in
docs/sensor.md. All randomness comes from the generators passed in, which the
task derives from the episode's seed, so a seed gives the same readings.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from shared.camera import Intrinsics, Pose3
from shared.se3 import rotvec_to_matrix
from shared.sim.depth_noise import DepthNoise, apply_depth_noise
from shared.stitching import View, depth_edges

DISPARITIES = 126
"""Disparity search range of the D4 vision processor in its default mode (pixels): with
focal f and baseline B, depths nearer than f * B / 126 are not measured (Min-Z)."""


@dataclass(frozen=True)
class StereoSensor:
    """An active-stereo depth camera's artefacts (docs/sensor.md gives each source)."""

    baseline: float
    """Metres between the two imagers; the second sits at +x of the depth origin."""
    focal: float
    """The sensor's focal length in its own depth pixels (its depth resolution and FOV)."""
    subpixel: float
    """RMS disparity error in pixels (the stereo matcher's sub-pixel accuracy)."""
    depth_unit: float
    """Metres per depth count: readings are rounded to it."""
    projector_offset: float
    """Metres from the depth origin to the projector along +x."""
    projector_dropout: float
    """Probability that a pixel the pattern cannot reach reads no depth."""
    flying: float
    """Probability that a pixel at a depth step reads a mix of the two depths."""
    edge_jump: float
    """A depth step above this (metres) between 4-neighbours makes an edge."""
    dark_fraction: float
    """Fraction of the table's ``dark_cell`` squares whose objects are dark or specular
    this episode (chosen per episode in world coordinates, the same in every view)."""
    dark_dropout: float
    """Probability that a pixel on a dark or specular surface reads no depth."""
    extrinsic_mm: float
    """Per-episode hand-eye error: RMS translation per axis, millimetres."""
    extrinsic_deg: float
    """Per-episode hand-eye error: RMS rotation per axis, degrees."""
    intrinsic_scale: float
    """Per-episode RMS relative error of the focal length the stitcher is told."""
    dark_cell: float = 0.04
    """Side (metres) of the world squares that are dark or not, about an object's size."""
    extrinsic_exact: bool = False
    """True: ``extrinsic_mm`` and ``extrinsic_deg`` are the error's exact size (along and
    about directions drawn uniformly on the sphere), not per-axis RMS."""
    surface_above: float = 0.004
    """World heights above this (metres) are object surfaces, below it the table."""

    @property
    def min_z(self) -> float:
        """Metres: nearer points fall outside the disparity search range."""
        return self.focal * self.baseline / DISPARITIES

    def rms_error(self, z: NDArray[np.floating] | float) -> NDArray[np.float64]:
        """RMS depth error (metres) at range ``z``: z^2 * subpixel / (focal * baseline)."""
        return np.asarray(z, dtype=np.float64) ** 2 * self.subpixel / (self.focal * self.baseline)


@dataclass(frozen=True)
class LegacySensor:
    """The structured-light model of ``shared.sim.depth_noise``, as it was (no calibration
    error): the ``legacy`` preset, drawing from the generator exactly as before."""

    noise: DepthNoise


@dataclass(frozen=True)
class Miscalibration:
    """True depth, placed with a hand-eye error of a fixed size: issue 27's calibration
    axis on its own, with no other artefact. Each episode the error is a translation of
    exactly ``translation_mm`` along a direction drawn uniformly on the sphere and a
    rotation of exactly ``rotation_deg`` about another such axis."""

    translation_mm: float
    rotation_deg: float
    intrinsic_scale: float = 0.0
    """Relative focal-length error the stitcher is told, exactly this (0: none)."""


Sensor = StereoSensor | LegacySensor | Miscalibration


def _focal(hfov_deg: float, width: int) -> float:
    return width / 2 / math.tan(math.radians(hfov_deg) / 2)


D415 = StereoSensor(
    baseline=0.055, focal=_focal(65.0, 848), subpixel=0.08, depth_unit=0.001,
    projector_offset=0.0275, projector_dropout=0.5, flying=0.3, edge_jump=0.01,
    dark_fraction=0.15, dark_dropout=0.6,
    extrinsic_mm=1.5, extrinsic_deg=0.3, intrinsic_scale=0.003,
)  # fmt: skip
"""D415: 55 mm baseline, 65 deg depth HFOV, run at 848 x 480 (Min-Z about 0.29 m)."""
D435 = replace(
    D415, baseline=0.050, focal=_focal(87.0, 848), projector_offset=0.025, flying=0.4,
    extrinsic_mm=2.0, extrinsic_deg=0.4, intrinsic_scale=0.005,
)  # fmt: skip
"""D435: as the D415 but a 50 mm baseline and an 87 deg depth HFOV (Min-Z about 0.18 m),
with more flying pixels and a looser factory calibration."""
CALIBRATION = Miscalibration(translation_mm=3.0, rotation_deg=1.0)
"""Issue 27's calibration axis: 3 mm and 1 degree of hand-eye error, true depth."""
D435_MISCALIBRATED = replace(D435, extrinsic_mm=3.0, extrinsic_deg=1.0, extrinsic_exact=True)
"""The D435's artefacts and issue 27's calibration axis at once (the combined axes)."""
SENSORS: dict[str, Sensor | None] = {
    "none": None,
    "legacy": LegacySensor(DepthNoise()),
    "d415": D415,
    "d435": D435,
    "calibration": CALIBRATION,
    "d435-miscalibrated": D435_MISCALIBRATED,
}
"""The named presets: ``none`` (true depth), ``legacy`` (today's ``DepthNoise``),
``d415`` and ``d435`` (docs/sensor.md), ``calibration`` (true depth with a 3 mm,
1 degree hand-eye error: docs/robustness.md) and ``d435-miscalibrated`` (both)."""


def sensor_preset(name: str) -> Sensor | None:
    """The preset called ``name``; ValueError naming the known ones."""
    if name not in SENSORS:
        raise ValueError(f"unknown sensor {name!r}; choose from {', '.join(SENSORS)}")
    return SENSORS[name]


@dataclass(frozen=True, eq=False)
class SensorEpisode:
    """What one episode's sensor gets wrong the same way in every view."""

    camera_from_believed: Pose3
    """The stitcher's camera pose is world_from_camera @ this (the hand-eye error)."""
    focal_scale: float
    """The stitcher's focal lengths are the true ones times this."""
    dark: NDArray[np.bool_]
    """(G, G) dark or specular world squares, row 0 at -y, column 0 at -x."""
    dark_cell: float
    dark_origin: float
    """World x (and y) of the first square's lower edge."""

    @classmethod
    def exact(cls) -> SensorEpisode:
        """No calibration error and no dark surfaces."""
        return cls(Pose3(np.eye(3), np.zeros(3)), 1.0, np.zeros((1, 1), bool), 1.0, -0.5)


DARK_EXTENT = 1.0
"""Metres of table (centred) over which dark squares are drawn."""


def draw_episode(sensor: Sensor | None, rng: np.random.Generator) -> SensorEpisode:
    """One episode's calibration error and dark surfaces, from ``rng``."""
    if isinstance(sensor, Miscalibration):
        t, w = _exact_error(rng, sensor.translation_mm, sensor.rotation_deg)
        error = Pose3(rotvec_to_matrix(w), t)
        return replace(SensorEpisode.exact(), camera_from_believed=error,
                       focal_scale=1.0 + sensor.intrinsic_scale)  # fmt: skip
    if not isinstance(sensor, StereoSensor):
        return SensorEpisode.exact()
    if sensor.extrinsic_exact:
        t, w = _exact_error(rng, sensor.extrinsic_mm, sensor.extrinsic_deg)
    else:
        t = rng.normal(0.0, sensor.extrinsic_mm / 1000.0, 3)
        w = rng.normal(0.0, math.radians(sensor.extrinsic_deg), 3)
    scale = 1.0 + float(rng.normal(0.0, sensor.intrinsic_scale))
    g = max(1, math.ceil(DARK_EXTENT / sensor.dark_cell))
    dark = rng.random((g, g)) < sensor.dark_fraction
    return SensorEpisode(
        Pose3(rotvec_to_matrix(w), t), scale, dark, sensor.dark_cell, -g * sensor.dark_cell / 2
    )


def _unit(rng: np.random.Generator) -> NDArray[np.float64]:
    """A direction drawn uniformly on the unit sphere."""
    v = rng.normal(size=3)
    return np.asarray(v / np.linalg.norm(v), dtype=np.float64)


def _exact_error(
    rng: np.random.Generator, mm: float, deg: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A hand-eye error of exactly ``mm`` and ``deg``: (translation in metres, rotation
    vector in radians), each along a direction drawn uniformly on the sphere."""
    t = _unit(rng) * mm / 1000.0
    return t, _unit(rng) * math.radians(deg)


def shadow(depth: NDArray[np.floating], fx: float, offset: float) -> NDArray[np.bool_]:
    """Pixels a second viewpoint ``offset`` metres along +x cannot see.

    The second viewpoint sees pixel u at u - d(u), d = fx * offset / z; it cannot see
    u when a pixel to its right lands at or left of that (a nearer surface in front), a
    band as wide as the disparity step on the far side of each depth step. Invalid
    pixels (0) hide nothing.
    """
    z = np.asarray(depth, dtype=np.float64)
    valid = z > 0
    u = np.arange(z.shape[1], dtype=np.float64)
    seen_at = np.where(valid, u - fx * offset / np.where(valid, z, 1.0), np.inf)
    right_min = np.minimum.accumulate(seen_at[:, ::-1], axis=1)[:, ::-1]
    nearest_right = np.concatenate([right_min[:, 1:], np.full((z.shape[0], 1), np.inf)], axis=1)
    return valid & (nearest_right < seen_at - 1e-6)


def _neighbour_range(z: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """(nearest, farthest) valid depth among each pixel's 3x3 neighbourhood."""
    pad = np.pad(np.where(z > 0, z, np.nan), 1, constant_values=np.nan)
    h, w = z.shape
    stack = np.stack([pad[i : i + h, j : j + w] for i in range(3) for j in range(3)])
    with np.errstate(all="ignore"):
        near = np.where(np.isnan(stack), np.inf, stack).min(axis=0)
        far = np.where(np.isnan(stack), -np.inf, stack).max(axis=0)
    return near, far


def stereo_depth(
    view: View, sensor: StereoSensor, episode: SensorEpisode, rng: np.random.Generator
) -> NDArray[np.float32]:
    """What ``sensor`` reads of ``view``'s true depth (0 marks no reading)."""
    z = np.asarray(view.depth, dtype=np.float64)
    z = np.where(np.isfinite(z) & (z > 0), z, 0.0)
    valid = z > 0
    fx = view.intrinsics.fx
    lost = shadow(z, fx, sensor.baseline)
    lit_shadow = shadow(z, fx, sensor.projector_offset)
    lost |= lit_shadow & (rng.random(z.shape) < sensor.projector_dropout)
    lost |= valid & (z < sensor.min_z)
    lost |= _dark(view, z, sensor, episode) & (rng.random(z.shape) < sensor.dark_dropout)
    # Flying pixels: a mix of the nearest and farthest depth around the step.
    edge = depth_edges(np.where(valid, z, np.nan), sensor.edge_jump) & valid
    fly = edge & (rng.random(z.shape) < sensor.flying)
    near, far = _neighbour_range(z)
    alpha = rng.random(z.shape)
    out = np.where(fly, alpha * near + (1 - alpha) * far, z)
    out = out + rng.normal(0.0, 1.0, z.shape) * sensor.rms_error(out)
    out = np.round(out / sensor.depth_unit) * sensor.depth_unit
    return np.where(valid & ~lost & (out > 0), out, 0.0).astype(np.float32)


def _dark(
    view: View, z: NDArray[np.float64], sensor: StereoSensor, episode: SensorEpisode
) -> NDArray[np.bool_]:
    """Pixels on an object surface (above the table) inside a dark world square."""
    if not episode.dark.any():
        return np.zeros(z.shape, bool)
    intr, pose = view.intrinsics, view.pose
    xn = (np.arange(intr.width) - intr.cx) / intr.fx
    yn = (np.arange(intr.height) - intr.cy) / intr.fy
    r, t = pose.rotation, pose.translation

    def world(i: int) -> NDArray[np.float64]:
        return t[i] + z * (r[i, 0] * xn[None, :] + (r[i, 1] * yn + r[i, 2])[:, None])

    g = episode.dark.shape[0]
    col = np.floor((world(0) - episode.dark_origin) / episode.dark_cell).astype(np.intp)
    row = np.floor((world(1) - episode.dark_origin) / episode.dark_cell).astype(np.intp)
    inside = (col >= 0) & (col < g) & (row >= 0) & (row < g)
    dark = np.zeros(z.shape, bool)
    dark[inside] = episode.dark[row[inside], col[inside]]
    return dark & (z > 0) & (world(2) > sensor.surface_above)


def believed(view: View, episode: SensorEpisode) -> View:
    """``view`` with the pose and intrinsics the miscalibrated cell believes."""
    intr = view.intrinsics
    s = episode.focal_scale
    told = replace(intr, fx=intr.fx * s, fy=intr.fy * s)
    m = view.pose.matrix() @ episode.camera_from_believed.matrix()
    return View(view.depth, told, Pose3(m[:3, :3], m[:3, 3]))


def true_camera(
    pose: Pose3, intrinsics: Intrinsics, episode: SensorEpisode
) -> tuple[Pose3, Intrinsics]:
    """Where a camera the cell believes at ``pose`` with ``intrinsics`` truly is, and its
    true intrinsics: the inverse of :func:`believed`, for a twin that renders from the
    truth while its cell computes poses from the (wrong) calibration."""
    s = episode.focal_scale
    m = pose.matrix() @ np.linalg.inv(episode.camera_from_believed.matrix())
    true = replace(intrinsics, fx=intrinsics.fx / s, fy=intrinsics.fy / s)
    return Pose3(m[:3, :3], m[:3, 3]), true


def read_depth(
    view: View, sensor: Sensor | None, episode: SensorEpisode, rng: np.random.Generator
) -> NDArray[np.float32]:
    """What ``sensor`` reads of one true view's depth (its pose stays the true one)."""
    if sensor is None:
        return np.asarray(view.depth, dtype=np.float32)
    if isinstance(sensor, LegacySensor):
        return apply_depth_noise(view.depth, view.intrinsics, sensor.noise, rng)
    if isinstance(sensor, Miscalibration):  # true depth; only the pose is off
        return np.asarray(view.depth, dtype=np.float32)
    return stereo_depth(view, sensor, episode, rng)


def sense(
    views: Sequence[View],
    sensor: Sensor | None,
    episode: SensorEpisode,
    rng: np.random.Generator,
) -> list[View]:
    """The views as the cell's stitcher receives them: the sensor's readings of each
    true depth image, placed with the episode's (mis)calibration. ``None`` passes the
    views through."""
    if sensor is None:
        return list(views)
    if isinstance(sensor, LegacySensor):  # no calibration error, as before
        return [View(read_depth(v, sensor, episode, rng), v.intrinsics, v.pose) for v in views]
    return [
        believed(View(read_depth(v, sensor, episode, rng), v.intrinsics, v.pose), episode)
        for v in views
    ]
