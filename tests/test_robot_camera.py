"""The depth-camera protocol's helpers, the RealSense camera's absence, the operator judge."""

from __future__ import annotations

import importlib.util
import io
from pathlib import Path

import numpy as np
import pytest

from robot_client.calibration import load_calibration
from robot_client.camera import CameraError, RealSenseCamera, TableCamera, clip_depth
from robot_client.frames import top_down_matrix
from robot_client.loop import StepOutcome
from robot_client.run import OperatorEpisodes
from shared.camera import Intrinsics, Pose3
from shared.stitching import View, stitch

EXAMPLE = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.example.toml"


def test_clip_depth_drops_near_far_and_invalid_readings() -> None:
    d = np.array([[0.0, 0.1, 0.2, 0.5], [1.5, 1.6, np.nan, np.inf]], dtype=np.float64)
    out = clip_depth(d, 0.2, 1.5)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, np.float32([[0, 0, 0.2, 0.5], [1.5, 0, 0, 0]]))


@pytest.mark.skipif(
    importlib.util.find_spec("pyrealsense2") is not None,
    reason="pyrealsense2 is installed here; this checks the message when it is not",
)
def test_realsense_without_its_library_says_how_to_install() -> None:
    cam = RealSenseCamera(Intrinsics.from_fov(640, 480, 42.0))
    with pytest.raises(CameraError, match=r"pip install 'deictic\[realsense\]'"):
        cam.capture()


def test_operator_resets_and_judges() -> None:
    stdin, stderr = io.StringIO("\nn\ny\n"), io.StringIO()
    judge = OperatorEpisodes(stdin, stderr)
    judge.reset(0)
    assert judge.after_step(True) == StepOutcome(0.0, False, False)
    assert judge.after_step(True) == StepOutcome(1.0, True, True)
    assert stderr.getvalue() == "reset the scene, then press Enter: solved? [y/N] solved? [y/N] "


def test_table_camera_sees_a_flat_table_and_stitches_to_zero() -> None:
    cal = load_calibration(EXAMPLE)
    intr = cal.camera.intrinsics()
    pose = Pose3.look_at((0.0, 0.0, 0.45), (0.0, 0.0, 0.0), up=(0.0, 1.0, 0.0))
    depth = TableCamera(intr, lambda: pose).capture()
    np.testing.assert_allclose(depth, 0.45, rtol=1e-6)  # z-depth of a plane facing the camera
    tilted = Pose3.look_at((0.0, -0.3, 0.45), (0.0, 0.0, 0.0), up=(0.0, 0.0, 1.0))
    d2 = TableCamera(intr, lambda: tilted).capture()
    assert d2.min() > 0 and d2[0].mean() > d2[-1].mean()  # the top rows look farther away
    views = []
    for vp in cal.view_poses():
        cam = cal.camera_pose(top_down_matrix(vp))
        views.append(View(TableCamera(intr, lambda c=cam: c).capture(), intr, cam))
    out = stitch(views, cal.grid())
    assert out.valid.all()
    assert np.abs(out.heightmap.data).max() < 1e-5
