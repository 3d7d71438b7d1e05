"""The sim backend: the UR5 twin and its wrist camera behind the client's protocols.

Real pybullet throughout. The loop places each wrist view from the arm's
measured TCP and the calibration, exactly as at a real cell, so these tests
check the whole frame chain against the simulator's own ground truth.
"""

from __future__ import annotations

import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from robot_client.calibration import CalibrationError, load_calibration, parse_calibration
from robot_client.loop import RobotLoop, StepOutcome, run_primitive
from robot_client.sim_backend import SimCell, make_sim_cell
from shared.footprint import pick_height
from shared.robot import ToolPose
from shared.tasks import TaskConfigError

SIM = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"


@pytest.fixture(scope="module")
def cell() -> Iterator[SimCell]:
    c = make_sim_cell("block-align", load_calibration(SIM), stage=1, rotated_lattice=True)
    yield c
    c.close()


def loop_of(cell: SimCell) -> RobotLoop:
    cal = load_calibration(SIM)
    return RobotLoop(cell.robot, cell.camera, cal, policy=None, episodes=cell.episodes)  # type: ignore[arg-type]


def test_camera_pose_from_the_calibration_is_where_the_camera_is(cell: SimCell) -> None:
    cal = load_calibration(SIM)
    for vp in cal.view_poses():
        cell.robot.move_to(vp)
        # Measured TCP -> calibration -> camera, against the twin's true flange mount.
        seen = cal.camera_pose(cell.robot.tcp_matrix())
        true = cell.camera.pose()
        np.testing.assert_allclose(seen.translation, true.translation, atol=1e-6)
        np.testing.assert_allclose(seen.rotation, true.rotation, atol=1e-6)
        # And the move ended where it was sent.
        assert cell.robot.tcp_pose() == pytest.approx(vp, abs=1e-3)


def test_stitched_wrist_views_match_the_simulators_heightmap(cell: SimCell) -> None:
    task = cell.episodes.task
    for seed in (0, 1):
        cell.episodes.reset(seed)
        hm = loop_of(cell).observe()
        task.arm.home()  # type: ignore[union-attr]
        ref = task.scene.heightmap()
        assert hm.shape == ref.shape and hm.origin == ref.origin
        diff = np.abs(hm.data - ref.data)
        # Only object rims may differ by a pixel: under 0.5 % of cells off by > 5 mm.
        assert (diff > 0.005).mean() < 0.005
        assert np.median(diff[ref.data > 0.01]) < 0.002
        assert hm.data.max() == pytest.approx(ref.data.max(), abs=0.003)


def test_pick_through_the_client_and_the_held_object_stays_out_of_view(cell: SimCell) -> None:
    task = cell.episodes.task
    cell.episodes.reset(3)
    loop = loop_of(cell)
    hm = loop.observe()
    a = task.oracle()
    assert a.effector == "pick"
    z = pick_height(hm, a.x, a.y, a.theta, task.footprint)
    run_primitive(cell.robot, "pick", ToolPose(a.x, a.y, z, a.theta), loop.primitive)
    assert cell.robot.holding()
    assert cell.episodes.after_step(True) == StepOutcome(0.0, False, False)
    assert task.held is not None
    # The held disk rides 9 cm below the camera, nearer than depth_min: the map shows
    # only the disk left on the table (2.5 cm), not one floating at the viewpoints.
    held = loop.observe()
    assert held.data.max() < 0.03
    assert (held.data > 0.01).sum() < 0.7 * (hm.data > 0.01).sum()


def test_sim_calibration_must_match_the_twin(tmp_path: Path) -> None:
    data = tomllib.loads(SIM.read_text())
    data["workspace"]["origin"] = [0.0, 0.40, 0.0]
    with pytest.raises(CalibrationError, match="where the twin's base sees it"):
        make_sim_cell("block-align", parse_calibration(data), stage=1)
    data = tomllib.loads(SIM.read_text())
    data["tool"]["offset"] = [0.0, 0.0, 0.10, 0.0, 0.0, 0.0]
    with pytest.raises(CalibrationError, match="does not match the twin's gripper"):
        make_sim_cell("block-align", parse_calibration(data), stage=1)
    data = tomllib.loads(SIM.read_text())
    data["workspace"]["pixel_size"] = 0.0025
    with pytest.raises(CalibrationError, match="must match the simulated task"):
        make_sim_cell("block-align", parse_calibration(data), stage=1)
    with pytest.raises(TaskConfigError, match="not a simulated task"):
        make_sim_cell("grid-disk-3", parse_calibration(tomllib.loads(SIM.read_text())))


UR_PATH = [
    "robot_client.calibration",
    "robot_client.camera",
    "robot_client.cell",
    "robot_client.run",
    "cli.robot",
    "robot_client.frames",
    "robot_client.loop",
    "shared.policy_client",
    "robot_client.robotiq",
    "robot_client.safety",
    "robot_client.sim_backend",
    "robot_client.ur_backend",
]


def test_the_client_never_imports_torch_and_the_ur_path_not_pybullet() -> None:
    code = (
        "import sys\n"
        f"for m in {UR_PATH!r}: __import__(m)\n"
        "print(sorted(m for m in ('torch', 'pybullet', 'server', 'workers') if m in sys.modules))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.strip() == "[]"
    # The sim cell itself needs pybullet, but still not torch.
    code = (
        "import sys\n"
        "from robot_client.calibration import load_calibration\n"
        "from robot_client.sim_backend import make_sim_cell\n"
        f"make_sim_cell('block-align', load_calibration({str(SIM)!r}), stage=1).close()\n"
        "print('torch' in sys.modules, 'pybullet' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout
    assert out.split()[-2:] == ["False", "True"]
