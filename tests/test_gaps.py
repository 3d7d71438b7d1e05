"""The twin's named gaps (``shared.sim.gaps``, ``deictic robot --gap``): each changes what
it says, the same way every episode, and nothing else; unknown names are refused."""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from cli.main import main
from robot_client.calibration import load_calibration
from robot_client.loop import CellEnvironment
from robot_client.run import SIM_CALIBRATION, RobotRunConfig, write_cell
from robot_client.sim_backend import SimCell, make_sim_cell
from shared.footprint import JawGeometry
from shared.heightmap import world_to_pixel
from shared.se3 import matrix_to_rotvec
from shared.sim.gaps import GAPS, Gap, gap_named
from shared.sim.gripper import GripperConfig
from shared.sim.scene import Scene
from shared.tasks import TaskConfigError

CAL = load_calibration(SIM_CALIBRATION)
SCENE = {"stage": 1, "rotated_lattice": True}
"""A small stack-3 scene: three cubes, the twin as ``deictic robot --backend sim`` builds it."""


def cell_with(gap: str) -> Iterator[SimCell]:
    cell = make_sim_cell("stack-3", CAL, gap, **SCENE)
    yield cell
    cell.close()


@pytest.fixture(scope="module")
def nominal() -> Iterator[SimCell]:
    yield from cell_with("none")


def dynamics(cell: SimCell) -> list[tuple[float, float, tuple[float, ...]]]:
    """(mass, lateral friction, inertia diagonal) of each movable body."""
    task = cell.episodes.task
    out = []
    for b in task.bodies:
        info = task.scene.client.getDynamicsInfo(b, -1)
        out.append((float(info[0]), float(info[1]), tuple(float(v) for v in info[2])))
    return out


def test_every_gap_is_named_in_kebab_case_and_none_changes_nothing() -> None:
    assert "none" in GAPS and GAPS["none"] == Gap()
    for name, gap in GAPS.items():
        assert re.fullmatch(r"[a-z0-9]+(-[a-z0-9]+)*", name), name
        assert gap_named(name) is gap
    none = GAPS["none"]
    assert not (none.changes_dynamics or none.changes_gripper or none.changes_camera)


def test_an_unknown_gap_is_refused_naming_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown gap 'slippy'; choose from none, "):
        gap_named("slippy")
    with pytest.raises(TaskConfigError, match="unknown gap 'slippy'"):
        make_sim_cell("stack-3", CAL, "slippy", **SCENE)


def test_the_command_line_refuses_an_unknown_gap(capsys: pytest.CaptureFixture[str]) -> None:
    argv = ["robot", "--server", "http://127.0.0.1:9", "--backend", "sim", "--task", "stack-3"]
    with pytest.raises(SystemExit) as exit_:
        main([*argv, "--gap", "slippy"])
    assert exit_.value.code == 2
    assert "invalid choice: 'slippy'" in capsys.readouterr().err


def test_a_gap_is_for_the_twin_only(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    example = SIM_CALIBRATION.with_name("calibration.example.toml")
    argv = ["robot", "--server", "http://127.0.0.1:9", "--backend", "ur", "--robot-ip", "10.0.0.9"]
    code = main([*argv, "--task", "stack-3", "--calibration", str(example), "--gap", "narrow-pads"])
    assert code == 2
    assert "--gap narrow-pads is a condition of the twin (--backend sim)" in capsys.readouterr().err


def test_gap_values_are_checked() -> None:
    with pytest.raises(ValueError, match="mass_factor must be > 0"):
        Gap(mass_factor=0.0)
    with pytest.raises(ValueError, match="pad_width must be > 0"):
        Gap(pad_width=-0.01)


def test_heavy_objects_scale_every_bodys_mass_and_inertia_at_each_reset(nominal: SimCell) -> None:
    gap = GAPS["heavy-objects"]
    assert gap.mass_factor > 1 and gap.friction is None
    for heavy in cell_with("heavy-objects"):
        for seed in (3, 4):  # every reset spawns new bodies; each gets the gap
            nominal.episodes.reset(seed)
            heavy.episodes.reset(seed)
            assert heavy.episodes.task.scene_hash == nominal.episodes.task.scene_hash
            base, got = dynamics(nominal), dynamics(heavy)
            assert len(got) == len(base) == 3
            for (m0, f0, i0), (m1, f1, i1) in zip(base, got, strict=True):
                assert m1 == pytest.approx(m0 * gap.mass_factor)
                assert i1 == pytest.approx(tuple(v * gap.mass_factor for v in i0))
                assert f1 == f0


def test_dynamics_replace_friction_and_leave_fixed_bodies_fixed() -> None:
    with Scene() as scene:
        box = scene.add_box((0.02, 0.02, 0.02), 0.0, 0.0, mass=0.05, friction=1.0)
        fixed = scene.add_box((0.02, 0.02, 0.02), 0.1, 0.0, mass=0.0)
        Gap(mass_factor=4.0, friction=0.3).apply_dynamics(scene.client, [box, fixed])
        info = scene.client.getDynamicsInfo(box, -1)
        assert info[0] == pytest.approx(0.2) and info[1] == pytest.approx(0.3)
        assert scene.client.getDynamicsInfo(fixed, -1)[0] == 0.0


@pytest.mark.parametrize(
    "gap",
    [GAPS["hand-eye-3mm"], Gap(hand_eye_mm=(1.0, -2.0, 0.5), hand_eye_deg=(0.0, 0.5, 0.3))],
)
def test_hand_eye_gaps_move_the_camera_off_its_calibrated_mount(gap: Gap) -> None:
    for cell in cell_with("none"):
        cell.camera.mount_error = gap.camera_error()
        error = gap.camera_error().camera_from_believed.matrix()
        for vp in CAL.view_poses():  # the same error at every viewpoint
            cell.robot.move_to(vp)
            calibrated = CAL.camera_pose(cell.robot.tcp_matrix()).matrix()
            true = cell.camera.pose().matrix()
            # The cell believes its camera at true @ error (shared.sim.sensor's convention).
            np.testing.assert_allclose(true @ error, calibrated, atol=1e-9)
            # In the true camera's frame: the stated millimetres and degrees.
            believed_in_true = np.linalg.inv(true) @ calibrated
            np.testing.assert_allclose(believed_in_true[:3, 3] * 1000, gap.hand_eye_mm, atol=1e-6)
            turn = np.degrees(matrix_to_rotvec(believed_in_true[:3, :3]))
            np.testing.assert_allclose(turn, gap.hand_eye_deg, atol=1e-6)


def test_hand_eye_3mm_is_3mm_along_the_workspace_x_at_the_views(nominal: SimCell) -> None:
    for cell in cell_with("hand-eye-3mm"):
        for vp in CAL.view_poses():
            cell.robot.move_to(vp)
            calibrated = CAL.camera_pose(cell.robot.tcp_matrix())
            offset = (cell.camera.pose().translation - calibrated.translation) * 1000
            # Along the workspace's axes to within the arm's settling tilt (under 1 mrad).
            np.testing.assert_allclose(offset, (-3.0, 0.0, 0.0), atol=0.01)
            np.testing.assert_allclose(cell.camera.pose().rotation, calibrated.rotation, atol=1e-9)
    # Without a gap the camera is where the calibration says.
    vp = CAL.view_poses()[0]
    nominal.robot.move_to(vp)
    calibrated = CAL.camera_pose(nominal.robot.tcp_matrix())
    np.testing.assert_allclose(nominal.camera.pose().translation, calibrated.translation, atol=1e-9)


def object_centres(cell: SimCell, seeds: tuple[int, ...]) -> list[NDArray[np.float64]]:
    """Each cube's (x, y) in the stitched heightmap the cell sends, in millimetres: the
    height-weighted centroid of a window around its true position."""
    env = CellEnvironment(cell.robot, cell.camera, CAL, cell.episodes, 10)
    task = cell.episodes.task
    out = []
    for seed in seeds:
        cell.episodes.reset(seed)
        hm = env.observe()
        for body in task.objects:
            xy = task.scene.pose(body)[0][:2]
            r, c = np.round(world_to_pixel(xy, hm.origin, hm.pixel_size)).astype(int)
            rows, cols = np.mgrid[r - 8 : r + 9, c - 8 : c + 9]
            h = hm.data[rows, cols]
            x0, y0 = hm.origin
            xs, ys = x0 + cols * hm.pixel_size, y0 - rows * hm.pixel_size
            out.append(np.array([(h * xs).sum(), (h * ys).sum()]) / h.sum() * 1000)
    return out


def test_hand_eye_3mm_shifts_what_the_cell_sees_along_x(nominal: SimCell) -> None:
    seeds = (3, 5)
    base = object_centres(nominal, seeds)
    for cell in cell_with("hand-eye-3mm"):
        shift = np.mean([b - a for a, b in zip(base, object_centres(cell, seeds), strict=True)], 0)
        # 5 mm pixels: each cube moves by whole bins, 3 mm on average.
        assert 2.0 <= shift[0] <= 5.0 and abs(shift[1]) < 1.0


def test_narrow_pads_are_the_twins_finger_pads() -> None:
    gap = GAPS["narrow-pads"]
    assert gap.pad_width is not None and gap.pad_friction is not None
    nominal_jaws = JawGeometry()
    for cell in cell_with("narrow-pads"):
        grip = cell.episodes.task.gripper
        c = cell.episodes.task.scene.client
        assert grip.cfg.jaws == JawGeometry(pad_width=gap.pad_width)
        for finger in (0, 1):
            shape = c.getCollisionShapeData(grip.body, finger)[0]
            thickness, width, length = shape[3]  # a box's full extents
            assert width == pytest.approx(gap.pad_width)
            assert thickness == pytest.approx(nominal_jaws.pad_thickness)
            assert length == pytest.approx(GripperConfig().finger_length)
            assert c.getDynamicsInfo(grip.body, finger)[1] == pytest.approx(gap.pad_friction)
        # The stroke, and so the tool centre point the calibration checks, are unchanged.
        assert grip.opening() == pytest.approx(nominal_jaws.stroke, abs=1e-3)


def test_a_pad_gap_keeps_the_rest_of_a_gripper_config() -> None:
    base = GripperConfig(grip_force=40.0)
    got = Gap(pad_thickness=0.012).gripper(base)
    assert got.jaws.pad_thickness == 0.012 and got.grip_force == 40.0
    assert got.friction == base.friction and got.jaws.pad_width == base.jaws.pad_width


def test_the_run_records_its_gap(tmp_path: Path) -> None:
    cfg = RobotRunConfig(
        "http://127.0.0.1:9", "sim", None, None, "realsense", "stack-3", {}, 2, None, 5,
        SIM_CALIBRATION, tmp_path, gap="heavy-objects",
    )  # fmt: skip
    write_cell(tmp_path, cfg, {"stage": 1})
    record = json.loads((tmp_path / "cell.json").read_text())
    assert record["gap"] == "heavy-objects"
    assert record["gap_settings"]["mass_factor"] == GAPS["heavy-objects"].mass_factor
    assert record["task_options"] == {"stage": 1} and record["seed"] == 5
