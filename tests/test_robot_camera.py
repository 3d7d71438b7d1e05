"""The depth-camera protocol's helpers, the RealSense camera's absence, the operator judge."""

from __future__ import annotations

import importlib.util
import io

import numpy as np
import pytest

from robot_client.camera import CameraError, RealSenseCamera, clip_depth
from robot_client.cli import OperatorEpisodes
from robot_client.loop import StepOutcome
from shared.camera import Intrinsics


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
