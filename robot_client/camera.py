"""The wrist depth camera behind a small protocol, and an Intel RealSense implementation.

A :class:`DepthCamera` returns one metric z-depth image (float32 metres along
the optical axis, 0 = no reading) whose pixels match the calibration's
intrinsics; the loop knows where the camera was from the arm's pose and the
hand-eye calibration. :class:`TableCamera` is a dry-run stand-in (URSim has
no camera): the depth a camera would see of a bare table from where the arm
says it is. :class:`RealSenseCamera` needs the optional
``pyrealsense2`` package (``pip install 'deictic[realsense]'``; its wheel also
needs the system's ``libusb-1.0``) and is imported only when used.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, Protocol

import numpy as np
from numpy.typing import NDArray

from shared.camera import Intrinsics, Pose3


class CameraError(RuntimeError):
    """The camera is missing, cannot start or gave a bad frame."""


class DepthCamera(Protocol):
    """A depth camera that can take one frame on request."""

    def capture(self) -> NDArray[np.float32]:
        """(H, W) float32 metric z-depth; 0 where the sensor has no reading."""
        ...


def clip_depth(depth: NDArray[np.floating], near: float, far: float) -> NDArray[np.float32]:
    """``depth`` with readings outside [near, far] (and non-finite ones) set to 0."""
    d = np.asarray(depth, dtype=np.float32)
    keep = np.isfinite(d) & (d >= near) & (d <= far)
    return np.where(keep, d, np.float32(0.0)).astype(np.float32)


class RealSenseCamera:
    """An Intel RealSense depth stream at the calibration's resolution."""

    def __init__(self, intrinsics: Intrinsics, fps: int = 30, serial: str | None = None) -> None:
        self.intrinsics = intrinsics
        self.fps = fps
        self.serial = serial
        self._pipeline: Any = None
        self._scale = 0.0

    def start(self) -> None:
        try:
            import pyrealsense2 as rs
        except ImportError as err:
            raise CameraError(
                f"the RealSense camera needs pyrealsense2 (pip install 'deictic[realsense]'): {err}"
            ) from None
        config = rs.config()
        if self.serial is not None:
            config.enable_device(self.serial)
        w, h = self.intrinsics.width, self.intrinsics.height
        config.enable_stream(rs.stream.depth, w, h, rs.format.z16, self.fps)
        pipeline = rs.pipeline()
        try:
            profile = pipeline.start(config)
        except RuntimeError as err:
            raise CameraError(f"cannot start a {w}x{h} RealSense depth stream: {err}") from None
        self._scale = float(profile.get_device().first_depth_sensor().get_depth_scale())
        self._pipeline = pipeline

    def capture(self) -> NDArray[np.float32]:
        if self._pipeline is None:
            self.start()
        frames = self._pipeline.wait_for_frames()
        depth = frames.get_depth_frame()
        if not depth:
            raise CameraError("RealSense returned no depth frame")
        raw = np.asanyarray(depth.get_data())
        if raw.shape != self.intrinsics.shape:
            raise CameraError(f"depth frame {raw.shape} does not match {self.intrinsics.shape}")
        return (raw.astype(np.float32) * np.float32(self._scale)).astype(np.float32)

    def stop(self) -> None:
        if self._pipeline is not None:
            self._pipeline.stop()
            self._pipeline = None


class TableCamera:
    """The depth image of an empty table (z = 0) from the camera's current pose."""

    def __init__(self, intrinsics: Intrinsics, pose: Callable[[], Pose3]) -> None:
        self.intrinsics = intrinsics
        self.pose = pose
        """world_from_camera now, e.g. from the arm's measured TCP and the calibration."""

    def capture(self) -> NDArray[np.float32]:
        i = self.intrinsics
        cam = self.pose()
        xn = (np.arange(i.width) - i.cx) / i.fx
        yn = (np.arange(i.height) - i.cy) / i.fy
        # The ray of pixel (u, v) is (xn, yn, 1) in the camera frame, so the table's z-depth
        # is where t + d R (xn, yn, 1) reaches z = 0.
        r = cam.rotation
        down = r[2, 0] * xn[None, :] + r[2, 1] * yn[:, None] + r[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            depth = -cam.translation[2] / down
        return np.where(np.isfinite(depth) & (depth > 0), depth, 0.0).astype(np.float32)
