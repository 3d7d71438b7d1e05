"""The sim backend: the UR5 twin and its wrist camera behind the client's protocols.

Real pybullet throughout. The loop places each wrist view from the arm's
measured TCP and the calibration, exactly as at a real cell, so these tests
check the whole frame chain against the simulator's own ground truth.
"""

from __future__ import annotations

import math
import subprocess
import sys
import tomllib
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import NDArray

from robot_client.calibration import CalibrationError, load_calibration, parse_calibration
from robot_client.loop import (
    CellEnvironment,
    EpisodeRecord,
    LoopConfig,
    StepOutcome,
    run_loop,
    run_primitive,
)
from robot_client.sim_backend import RATED_TCP_SPEED, SimCell, SimWristCamera, make_sim_cell
from shared.api import ActionChoice, ActResponse, Effector, OutcomeReport
from shared.footprint import pick_height
from shared.heightmap import Heightmap
from shared.lattice import Action
from shared.robot import ToolPose
from shared.sim.ur5 import UR5Config
from shared.tasks import TaskConfigError

SIM = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"


@pytest.fixture(scope="module")
def cell() -> Iterator[SimCell]:
    c = make_sim_cell("block-align", load_calibration(SIM), stage=1, rotated_lattice=True)
    yield c
    c.close()


def env_of(cell: SimCell) -> CellEnvironment:
    return CellEnvironment(cell.robot, cell.camera, load_calibration(SIM), cell.episodes, 10)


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
        hm = env_of(cell).observe()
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
    env = env_of(cell)
    hm = env.observe()
    a = task.oracle()
    assert a.effector == "pick"
    z = pick_height(hm, a.x, a.y, a.theta, task.footprint)
    run_primitive(cell.robot, "pick", ToolPose(a.x, a.y, z, a.theta), env.primitive)
    assert cell.robot.holding()
    assert cell.episodes.after_step(True) == StepOutcome(0.0, False, False, held="object")
    # The retreat carried the disk at the calibration's carry speed, a third of the free
    # one, and the twin turned its tool and joints at a third of their limits with it.
    speed, acceleration = load_calibration(SIM).motion.carry()
    assert cell.robot.carrying and cell.robot.motion() == (speed, acceleration)
    twin, rated = task.arm.cfg, UR5Config()  # type: ignore[union-attr]
    assert (twin.tcp_speed, twin.tcp_accel) == (speed, acceleration) and speed < cell.robot.speed
    scale = speed / RATED_TCP_SPEED
    assert twin.rot_speed == pytest.approx(rated.rot_speed * scale)
    assert twin.joint_speed == pytest.approx([w * scale for w in rated.joint_speed])
    assert task.held is not None
    # The held disk rides 9 cm below the camera, nearer than depth_min: the map shows
    # only the disk left on the table (2.5 cm), not one floating at the viewpoints.
    held = env.observe()
    assert held.data.max() < 0.03
    assert (held.data > 0.01).sum() < 0.7 * (hm.data > 0.01).sum()


class CountingCamera:
    """The wrist camera, counting its captures."""

    def __init__(self, camera: SimWristCamera) -> None:
        self.camera = camera
        self.captures = 0

    def capture(self) -> NDArray[np.float32]:
        self.captures += 1
        return self.camera.capture()


def answer(*choices: ActionChoice) -> ActResponse:
    best = choices[0]
    return ActResponse(
        **best.model_dump(exclude={"state_token"}),
        policy_version="0123456789abcdef",
        state_token=best.state_token,
        top_k=list(choices),
    )


def choice(
    effector: Effector, x: float, y: float, z: float, theta: float, token: str
) -> ActionChoice:
    return ActionChoice(
        action=effector, x=x, y=y, z=z, theta=theta, q=0.5, index=0, state_token=token
    )


class ScriptedServer:
    """Picks what the task's oracle picks, then offers only places outside the workspace."""

    def __init__(self, cell: SimCell) -> None:
        self.task = cell.episodes.task
        self.sent: list[tuple[bool, str | None]] = []
        self.outcomes: list[tuple[str, OutcomeReport]] = []
        """How each outcome reached us: with an act ('act') or on its own ('report')."""

    def report_outcome(self, outcome: OutcomeReport) -> None:
        self.outcomes.append(("report", outcome))

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        *,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse:
        self.sent.append((holding, state_token))
        if outcome is not None:
            self.outcomes.append(("act", outcome))
        far = choice("place", 0.5, 0.5, 0.1, 0.0, "far")
        if holding:
            return answer(far)
        a = self.task.oracle()
        z = pick_height(hm, a.x, a.y, a.theta, self.task.footprint)
        return answer(far, choice("pick", a.x, a.y, z, a.theta, "picked"))


def test_a_cell_episode_through_run_episode(cell: SimCell) -> None:
    camera = CountingCamera(cell.camera)
    env = CellEnvironment(cell.robot, camera, load_calibration(SIM), cell.episodes, max_steps=3)
    server = ScriptedServer(cell)
    out = run_loop(env, server, LoopConfig(episodes=1, seed=3, run_id="r1"))
    # The best answer that fits an empty hand is the pick (rank 1); it is executed and
    # its token sent next; the far place cannot be executed, so those steps are no-ops
    # (rank -1) whose token is never sent.
    assert server.sent == [(False, None), (True, "picked"), (True, "picked")]
    assert [(s.rank, s.action, s.executed, s.holding) for s in out.steps] == [
        (1, "pick", True, True),
        (-1, "place", False, True),
        (-1, "place", False, True),
    ]
    assert [s.step for s in out.steps] == [1, 2, 3]
    assert out.episodes == [EpisodeRecord(0, 3, 3, False, 0.0)]
    # Views at the reset and after steps 1 and 2; none after the last step.
    assert camera.captures == 3 * len(env.cal.view_poses())
    # The run's last outcome has no next request to ride on: it is reported on its own.
    report = OutcomeReport(
        episode="r1-0", policy_version="0123456789abcdef", success=False, label_source="judge"
    )
    assert server.outcomes == [("report", report)]


def test_each_outcome_rides_on_the_next_episodes_first_request(cell: SimCell) -> None:
    env = CellEnvironment(
        cell.robot, cell.camera, load_calibration(SIM), cell.episodes, max_steps=1
    )
    server = ScriptedServer(cell)
    run_loop(env, server, LoopConfig(episodes=3, seed=3, run_id="r2"))
    assert [(how, o.episode) for how, o in server.outcomes] == [
        ("act", "r2-0"),
        ("act", "r2-1"),
        ("report", "r2-2"),
    ]


class UnreachableFirst(ScriptedServer):
    """Ranks first a pick high over the far corner, inside the safety box but out of the
    twin's reach, then the oracle's pick."""

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        *,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse:
        ans = super().act(hm, holding, state_token, top_k, outcome=outcome)
        high = choice("pick", 0.25, 0.25, 0.55, 0.0, "high")
        return answer(high, *(ans.top_k or [])[1:])


def test_an_answer_the_twin_cannot_reach_is_skipped_before_anything_moves(
    cell: SimCell,
) -> None:
    env = CellEnvironment(cell.robot, cell.camera, load_calibration(SIM), cell.episodes, 1)
    env.reset(3)
    twin = cell.episodes.task.arm
    assert twin is not None
    before = twin.joints()
    high = Action("pick", 0.25, 0.25, 0.0, 0.55)
    assert not env.can_execute(high, holding=False)
    np.testing.assert_allclose(twin.joints(), before, atol=1e-9)
    assert not env.execute(high, holding=False)
    np.testing.assert_allclose(twin.joints(), before, atol=1e-9)
    # Through the loop the next-ranked answer, the oracle's pick, is executed instead.
    out = run_loop(env, UnreachableFirst(cell), LoopConfig(episodes=1, seed=3))
    assert [(s.rank, s.action, s.executed, s.holding) for s in out.steps] == [
        (1, "pick", True, True)
    ]


def test_a_place_turns_the_hand_the_short_way_from_the_grasp_not_from_the_views() -> None:
    """A block held off-centre lands where training puts it: the views between pick and
    place turn the wrist to yaw 0, and a place at the grasp angle + 0.3 must turn the
    hand (and the block about it) by +0.3 from the grasp, not by its half-turn equal
    0.3 - pi, which the equal nearest the views' yaw would be."""
    cell = make_sim_cell("block-align", load_calibration(SIM), stage=8, rotated_lattice=True)
    try:
        task = cell.episodes.task
        env = env_of(cell)
        env.reset(5)
        c = task.scene.client
        block, other = task.objects
        grasp = math.pi / 2 - 0.12  # 0.12 rad inside the views' half-turn boundary
        c.resetBasePositionAndOrientation(
            block, [0.05, 0.0, 0.0125], c.getQuaternionFromEuler([0.0, 0.0, grasp])
        )
        c.resetBasePositionAndOrientation(other, [-0.15, -0.15, 0.0125], [0, 0, 0, 1])
        task.scene.settle(task.objects)
        hm = env.observe()
        # Jaws across the block's width (along its yaw), 2.5 cm along its length.
        along = np.array([-math.sin(grasp), math.cos(grasp)])
        px, py = np.array([0.05, 0.0]) + 0.025 * along
        z = pick_height(hm, float(px), float(py), grasp, task.footprint)
        assert env.execute(Action("pick", float(px), float(py), grasp, z), holding=False)
        assert cell.robot.holding()
        tcp = cell.robot.tcp_pose()
        held = task.scene.pose(block)[0][:2] - np.array([tcp.x, tcp.y])
        env.observe()  # four views at yaw 0 turn the wrist
        place = Action("place", 0.05, 0.1, grasp + 0.3, z + 0.005)
        (pose,) = env.tool_poses(place, holding=True)
        assert pose.theta == pytest.approx(grasp + 0.3)
        assert env.execute(place, holding=True)
        task.scene.settle(task.objects)
        landed = task.scene.pose(block)[0][:2] - np.array([place.x, place.y])
        turned = math.atan2(landed[1], landed[0]) - math.atan2(held[1], held[0])
        assert abs((turned + math.pi) % (2 * math.pi) - math.pi - 0.3) < 0.15
    finally:
        cell.close()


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
    "shared.api_client",
    "robot_client.robotiq",
    "robot_client.safety",
    "robot_client.sim_backend",
    "robot_client.ur_backend",
]


def python(code: str) -> str:
    """What a fresh interpreter running ``code`` prints."""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, check=True
    ).stdout


def test_the_client_never_imports_torch_and_the_ur_path_not_pybullet() -> None:
    code = (
        "import sys\n"
        f"for m in {UR_PATH!r}: __import__(m)\n"
        "print(sorted(m for m in ('torch', 'pybullet', 'server', 'workers') if m in sys.modules))"
    )
    assert python(code).strip() == "[]"
    # The sim cell itself needs pybullet, but still not torch.
    code = (
        "import sys\n"
        "from robot_client.calibration import load_calibration\n"
        "from robot_client.sim_backend import make_sim_cell\n"
        f"make_sim_cell('block-align', load_calibration({str(SIM)!r}), stage=1).close()\n"
        "print('torch' in sys.modules, 'pybullet' in sys.modules)"
    )
    assert python(code).split()[-2:] == ["False", "True"]
