"""Calibration files, frames and safety limits of the robot client (pure, no robot)."""

from __future__ import annotations

import copy
import math
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from robot_client.calibration import CalibrationError, load_calibration, parse_calibration
from robot_client.frames import (
    matrix_to_pose_vector,
    matrix_to_rotvec,
    pose_vector_to_matrix,
    rotvec_to_matrix,
    tool_pose_of,
    top_down_matrix,
)
from robot_client.safety import Safety, SafetyConfig, SafetyError
from shared.robot import ToolPose

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "robot_client" / "calibration.example.toml"
SIM = ROOT / "robot_client" / "calibration.sim.toml"


def example_data() -> dict[str, Any]:
    return tomllib.loads(EXAMPLE.read_text())


def test_both_shipped_files_load() -> None:
    for path in (EXAMPLE, SIM):
        cal = load_calibration(path)
        assert cal.grid().shape == (100, 100)
        assert len(cal.view_poses()) == 4


def test_default_viewpoints_put_the_camera_above_each_quadrant_centre() -> None:
    for path in (EXAMPLE, SIM):
        cal = load_calibration(path)
        centres = []
        for vp in cal.view_poses():
            cam = cal.camera_pose(top_down_matrix(vp))
            centres.append(cam.translation)
            # Optical axis straight down.
            np.testing.assert_allclose(cam.rotation[:, 2], [0, 0, -1], atol=1e-12)
        np.testing.assert_allclose(
            np.array(centres),
            [
                [-0.125, 0.125, 0.45],
                [0.125, 0.125, 0.45],
                [-0.125, -0.125, 0.45],
                [0.125, -0.125, 0.45],
            ],
            atol=1e-12,
        )


def test_workspace_to_base_by_hand() -> None:
    # Example cell: workspace centre at base (0, -0.5, -0.02), turned +90 degrees, so
    # workspace (x, y) is base (-y, x) from that origin.
    cal = load_calibration(EXAMPLE)
    p = cal.base_from_workspace() @ np.array([0.1, 0.05, 0.02, 1.0])
    np.testing.assert_allclose(p[:3], [-0.05, -0.4, 0.0], atol=1e-12)


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda d: d.pop("camera"), "camera: Field required"),
        (lambda d: d["camera"].pop("fx"), "camera.fx: Field required"),
        (lambda d: d["camera"].update(fx=-1.0), "camera.fx"),
        (lambda d: d["camera"].update(cx=700.0), "cx 700.0 lies outside the image width 640"),
        (lambda d: d["camera"].update(depth_min=2.0), "depth_min 2.0 must be below depth_max"),
        (lambda d: d["workspace"].update(pixel_size=0.007), "not a whole number of pixels"),
        (lambda d: d["tool"].update(offset=[0.0, 0.0, 0.1]), "tool.offset"),
        (lambda d: d["hand_eye"].update(pose=[0, 0, "a", 0, 0, 0]), "hand_eye.pose.2"),
        (lambda d: d["motion"].update(speed=0.8), "motion.speed 0.8 exceeds safety.max_speed"),
        (
            lambda d: d["motion"].update(acceleration=2.0),
            "motion.acceleration 2.0 exceeds safety.max_acceleration",
        ),
        (
            lambda d: d["motion"].update(carry_speed=0.6),
            "motion.carry_speed 0.6 exceeds safety.max_speed",
        ),
        (
            lambda d: d["motion"].update(carry_acceleration=1.3),
            "motion.carry_acceleration 1.3 exceeds safety.max_acceleration",
        ),
        (lambda d: d["motion"].update(carry_speed=0.0), "motion.carry_speed"),
        (lambda d: d["safety"].update(z_floor=0.8), "z_floor 0.8 must be below z_ceiling"),
        (lambda d: d["safety"].update(max_speed=3.0), "safety.max_speed"),
        (lambda d: d.update(viewpoints=[{"x": 0.0, "y": 0.0, "z": 0.001}]), "viewpoint 0"),
        (lambda d: d.update(viewpoints=[{"x": 0.9, "y": 0.0, "z": 0.3}]), "outside the workspace"),
        (lambda d: d["camera"].update(focal=1.0), "camera.focal: Extra inputs"),
        (lambda d: d["camera"].update(fy=float("nan")), "camera.fy"),
    ],
)
def test_bad_values_are_named(edit: Any, message: str) -> None:
    data = copy.deepcopy(example_data())
    edit(data)
    with pytest.raises(CalibrationError, match=r"^cell\.toml: ") as err:
        parse_calibration(data, "cell.toml")
    assert message in str(err.value)


def test_an_unset_carry_motion_is_the_free_motion() -> None:
    data = example_data()
    assert parse_calibration(data, "cell.toml").motion.carry() == (0.15, 0.3)
    for key in ("carry_speed", "carry_acceleration"):
        data["motion"].pop(key)
    assert parse_calibration(data, "cell.toml").motion.carry() == (0.25, 0.5)


def test_every_bad_field_is_reported_at_once() -> None:
    data = example_data()
    data["camera"]["fx"] = 0.0
    del data["tool"]
    with pytest.raises(CalibrationError) as err:
        parse_calibration(data)
    assert "camera.fx" in str(err.value) and "tool: Field required" in str(err.value)


def test_unreadable_files(tmp_path: Path) -> None:
    with pytest.raises(CalibrationError, match="cannot read calibration"):
        load_calibration(tmp_path / "missing.toml")
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera\nwidth = 3")
    with pytest.raises(CalibrationError, match="not valid TOML"):
        load_calibration(bad)


def test_explicit_viewpoints_are_kept_in_order() -> None:
    data = example_data()
    data["viewpoints"] = [
        {"x": 0.1, "y": 0.0, "z": 0.3},
        {"x": -0.1, "y": 0.0, "z": 0.3, "theta": 1.0},
    ]
    cal = parse_calibration(data)
    assert cal.view_poses() == (ToolPose(0.1, 0.0, 0.3, 0.0), ToolPose(-0.1, 0.0, 0.3, 1.0))


# -- frames -------------------------------------------------------------------------

angles = st.floats(-math.pi, math.pi, allow_nan=False)
lengths = st.floats(-1.0, 1.0, allow_nan=False)


@given(st.tuples(lengths, lengths, lengths).filter(lambda v: 1e-3 < np.linalg.norm(v) < 3.0))
def test_rotvec_round_trip(v: tuple[float, float, float]) -> None:
    r = rotvec_to_matrix(v)
    np.testing.assert_allclose(r.T @ r, np.eye(3), atol=1e-12)
    np.testing.assert_allclose(rotvec_to_matrix(matrix_to_rotvec(r)), r, atol=1e-9)


@given(lengths, lengths, lengths, angles)
def test_top_down_pose_round_trip(x: float, y: float, z: float, theta: float) -> None:
    pose = ToolPose(x, y, z, theta)
    m = top_down_matrix(pose)
    back = tool_pose_of(pose_vector_to_matrix(matrix_to_pose_vector(m)))
    np.testing.assert_allclose(back[:3], pose[:3], atol=1e-9)
    assert abs(math.remainder(back.theta - theta, 2 * math.pi)) < 1e-7


def test_top_down_rotation_is_a_half_turn_about_the_bisector() -> None:
    # Straight down with the jaws at theta: a half turn about (cos theta/2, sin theta/2, 0).
    theta = 0.7
    rv = matrix_to_rotvec(top_down_matrix(ToolPose(0, 0, 0, theta))[:3, :3])
    axis = np.array([math.cos(theta / 2), math.sin(theta / 2), 0.0])
    assert np.allclose(rv, math.pi * axis) or np.allclose(rv, -math.pi * axis)


# -- safety -------------------------------------------------------------------------


def test_safety_box_and_limits() -> None:
    s = Safety(SafetyConfig(max_speed=0.5, max_acceleration=1.0, z_floor=0.01, margin=0.1), 0.5)
    s.check_pose(ToolPose(0.35, -0.35, 0.01, 0.0))  # corners of the box are inside
    s.check_motion(0.5, 1.0)
    for bad in (
        ToolPose(0.36, 0.0, 0.1, 0.0),
        ToolPose(0.0, -0.36, 0.1, 0.0),
        ToolPose(0.0, 0.0, 0.009, 0.0),
        ToolPose(0.0, 0.0, 0.71, 0.0),
        ToolPose(float("nan"), 0.0, 0.1, 0.0),
        ToolPose(0.0, 0.0, 0.1, float("inf")),
    ):
        with pytest.raises(SafetyError, match="refused"):
            s.check_pose(bad)
    for speed, acc in ((0.51, 1.0), (0.5, 1.01), (0.0, 1.0), (0.1, float("nan"))):
        with pytest.raises(SafetyError, match="refused"):
            s.check_motion(speed, acc)
