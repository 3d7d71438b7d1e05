"""The UR5 twin: DH kinematics against pybullet, straight-line moves, and the shared primitives."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from shared.primitives import pick, place
from shared.robot import Robot, ToolPose
from shared.sim.scene import Scene
from shared.sim.ur5 import (
    FLANGE_LINK,
    UR5Config,
    UR5Twin,
    forward_kinematics,
    inverse_kinematics,
    rot_exp,
    rot_log,
)

HALF = 0.25
"""Half side of the 50 x 50 cm workspace."""


@pytest.fixture
def scene() -> Iterator[Scene]:
    with Scene() as s:
        yield s


@pytest.fixture
def robot(scene: Scene) -> UR5Twin:
    return UR5Twin(scene.client)


def _yaw_error(a: float, b: float) -> float:
    """Yaw difference modulo 2 pi, in [-pi, pi): the twin ends at the yaw asked, not at
    its half-turn equal (what the hand holds off-centre is not symmetric)."""
    return (a - b + math.pi) % (2 * math.pi) - math.pi


def _tool_axis(robot: UR5Twin) -> np.ndarray:
    _, quat = robot.c.getBasePositionAndOrientation(robot.gripper.body)
    rot = np.asarray(robot.c.getMatrixFromQuaternion(quat)).reshape(3, 3)
    return -rot[:, 2]  # the fingers hang along the palm's -z


def test_implements_the_robot_protocol(robot: UR5Twin) -> None:
    for name in Robot.__dict__:
        if not name.startswith("_"):
            assert callable(getattr(robot, name)), name
    assert isinstance(robot.tcp_pose(), ToolPose)


@pytest.mark.parametrize(
    "cfg",
    [UR5Config(), UR5Config(base_position=(0.1, -0.5, 0.02), base_yaw=0.7)],
    ids=["default-base", "moved-base"],
)
def test_forward_kinematics_matches_pybullet(cfg: UR5Config) -> None:
    rng = np.random.default_rng(0)
    with Scene() as scene:
        robot = UR5Twin(scene.client, cfg)
        c = robot.c
        for _ in range(20):
            q = rng.uniform(-math.pi, math.pi, 6)
            for j, v in enumerate(q):
                c.resetJointState(robot.body, j, float(v))
            state = c.getLinkState(robot.body, FLANGE_LINK, computeForwardKinematics=True)
            rot = np.asarray(c.getMatrixFromQuaternion(state[5])).reshape(3, 3)
            want = robot.flange_matrix(q)
            assert np.linalg.norm(np.asarray(state[4]) - want[:3, 3]) < 1e-3
            assert np.linalg.norm(rot_log(rot.T @ want[:3, :3])) < 0.01


def test_dh_zero_pose_is_the_published_arm() -> None:
    # All joints at zero: the arm lies along base -x, reach a2 + a3, wrist offsets d4, d6.
    m = forward_kinematics(np.zeros(6))
    np.testing.assert_allclose(m[:3, 3], [-0.81725, -0.19145, -0.005491], atol=1e-6)


def test_rotation_log_exp_round_trip() -> None:
    rng = np.random.default_rng(1)
    for _ in range(50):
        w = rng.normal(size=3)
        w *= rng.uniform(0, math.pi - 1e-3) / np.linalg.norm(w)
        np.testing.assert_allclose(rot_log(rot_exp(w)), w, atol=1e-6)
    np.testing.assert_allclose(np.abs(rot_log(rot_exp([0, math.pi, 0]))), [0, math.pi, 0])


def test_inverse_kinematics_recovers_a_pose() -> None:
    q = np.array([-1.4, -1.6, 1.3, -1.2, -1.5, 0.4])
    target = forward_kinematics(q)
    sol, pos_err, rot_err = inverse_kinematics(target, q + 0.1)
    assert pos_err < 1e-6 and rot_err < 1e-6
    np.testing.assert_allclose(forward_kinematics(sol), target, atol=1e-6)


def test_home_is_tool_down_and_out_of_view(robot: UR5Twin) -> None:
    tcp = robot.tcp_pose()
    assert np.dot(_tool_axis(robot), [0, 0, -1]) > 0.9999
    c = robot.c
    lo, _ = c.getAABB(robot.gripper.body, -1)
    assert lo[2] > 0.5 and tcp.z > 0.5
    # Every link is above the orthographic camera's view (z < 0.5) or beside the workspace.
    links = [(robot.body, i) for i in range(-1, FLANGE_LINK + 1)]
    links += [(robot.gripper.body, i) for i in (-1, 0, 1)]
    for body, link in links:
        lo, hi = c.getAABB(body, link)
        over_workspace = lo[0] < HALF and hi[0] > -HALF and lo[1] < HALF and hi[1] > -HALF
        assert lo[2] > 0.5 or not over_workspace, (body, link, lo, hi)


def test_move_to_reaches_top_down_poses(robot: UR5Twin) -> None:
    rng = np.random.default_rng(2)
    corners = [ToolPose(sx * HALF, sy * HALF, 0.02, 0.0) for sx in (-1, 1) for sy in (-1, 1)]
    poses = corners + [
        ToolPose(
            float(rng.uniform(-HALF, HALF)),
            float(rng.uniform(-HALF, HALF)),
            float(rng.uniform(0.01, 0.35)),
            float(rng.uniform(-math.pi, math.pi)),
        )
        for _ in range(10)
    ]
    for pose in poses:
        robot.move_to(pose)
        got = robot.tcp_pose()
        assert np.linalg.norm(np.subtract(got[:3], pose[:3])) < 2e-3, (pose, got)
        assert abs(_yaw_error(got.theta, pose.theta)) < 0.02, (pose, got)
        assert np.dot(_tool_axis(robot), [0, 0, -1]) > math.cos(0.02)


def test_move_to_follows_a_straight_line(robot: UR5Twin) -> None:
    robot.move_to(ToolPose(-0.2, -0.15, 0.05, 0.2))
    start = np.array(robot.tcp_pose()[:3])
    goal = ToolPose(0.22, 0.2, 0.25, 0.2 + 1.4)
    trace: list[np.ndarray] = []
    step = robot.gripper.step

    def recording_step(n: int = 1) -> None:
        step(n)
        trace.append(np.array(robot.tcp_pose()[:3]))

    robot.gripper.step = recording_step  # type: ignore[method-assign]
    robot.move_to(goal)
    axis = (np.array(goal[:3]) - start) / np.linalg.norm(np.array(goal[:3]) - start)
    offsets = np.array(trace) - start
    deviation = np.linalg.norm(offsets - np.outer(offsets @ axis, axis), axis=1)
    assert len(trace) > 50
    assert deviation.max() < 5e-3
    assert abs(_yaw_error(robot.tcp_pose().theta, goal.theta)) < 0.02


def test_yaw_ends_where_asked_not_at_its_half_turn_equal(robot: UR5Twin) -> None:
    """0.1 + pi - 0.2 is -0.1 for empty jaws, but not for what they hold off-centre:
    the wrist turns the short way to the yaw asked (pi - 0.2), not to its equal (-0.2)."""
    robot.move_to(ToolPose(0.0, 0.0, 0.1, 0.1))
    q6 = robot.joints()[5]
    robot.move_to(ToolPose(0.0, 0.0, 0.1, 0.1 + math.pi - 0.2))
    assert abs(abs(robot.joints()[5] - q6) - (math.pi - 0.2)) < 0.05
    assert abs(_yaw_error(robot.tcp_pose().theta, 0.1 + math.pi - 0.2)) < 0.02
    robot.move_to(ToolPose(0.0, 0.0, 0.1, -0.1))
    assert abs(abs(robot.joints()[5] - q6) - 0.2) < 0.05
    assert abs(_yaw_error(robot.tcp_pose().theta, -0.1)) < 0.02


def test_yaw_takes_the_long_way_at_the_wrist_limit(robot: UR5Twin) -> None:
    robot.move_to(ToolPose(0.0, 0.0, 0.1, 0.0))
    q = robot.joints()
    q[5] = robot.cfg.joint_limit - 0.1
    robot.move_joints(q)
    for turn in (0.5, -0.5, -0.5, 0.5):
        goal = ToolPose(0.0, 0.0, 0.1, robot.tcp_pose().theta + turn)
        robot.move_to(goal)
        assert np.abs(robot.joints()).max() <= robot.cfg.joint_limit + 1e-3
        assert abs(_yaw_error(robot.tcp_pose().theta, goal.theta)) < 0.02


@pytest.mark.parametrize("nudge", [0.0, 1e-3, -1e-3], ids=["same", "nudged+", "nudged-"])
@pytest.mark.parametrize("limit_sign", [1.0, -1.0], ids=["upper", "lower"])
@pytest.mark.parametrize("x", [-0.2, 0.2], ids=["left", "right"])
def test_a_move_with_no_turn_unwinds_a_wrist_at_its_limit(
    robot: UR5Twin, limit_sign: float, x: float, nudge: float
) -> None:
    """A move along the table with the same yaw turns the base, so wrist 3 must wind
    with it; next to its limit the move goes a full turn round instead, whichever
    way the yaw asked differs from the wrist's by a milliradian (a wrist views
    settled at, then a view at yaw 0: seen on the twin with q6 at -6.258)."""
    robot.move_to(ToolPose(0.0, 0.0, 0.25, 0.0))
    q = robot.joints()
    q[5] = limit_sign * (robot.cfg.joint_limit - 0.05)
    robot.move_joints(q)
    theta = robot.tcp_pose().theta + nudge
    goal = ToolPose(x, 0.18, 0.25, theta)
    assert robot.reachable([goal, goal._replace(z=0.1), goal])
    robot.move_to(goal)
    assert np.abs(robot.joints()).max() <= robot.cfg.joint_limit + 1e-3
    assert abs(_yaw_error(robot.tcp_pose().theta, theta)) < 0.02


def test_reachable_plans_without_moving(robot: UR5Twin) -> None:
    before = robot.joints()
    assert robot.reachable([ToolPose(0.1, 0.1, 0.2, 0.3), ToolPose(0.1, 0.1, 0.05, 0.3)])
    assert not robot.reachable([ToolPose(0.1, 0.1, 0.2, 0.3), ToolPose(0.0, 0.7, 0.02, 0.0)])
    np.testing.assert_allclose(robot.joints(), before, atol=1e-9)


@pytest.mark.parametrize(
    "pose",
    [
        ToolPose(0.0, 0.7, 0.02, 0.0),
        ToolPose(0.0, 0.0, 1.2, 0.0),
        ToolPose(0.0, -1.4, 0.1, 0.0),
    ],
    ids=["too-far", "too-high", "behind-too-far"],
)
def test_unreachable_pose_raises_before_moving(robot: UR5Twin, pose: ToolPose) -> None:
    before = robot.joints()
    with pytest.raises(ValueError, match="out of reach"):
        robot.move_to(pose)
    np.testing.assert_allclose(robot.joints(), before, atol=1e-9)


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_non_finite_pose_raises(robot: UR5Twin, bad: float) -> None:
    with pytest.raises(ValueError, match="finite"):
        robot.move_to(ToolPose(0.0, 0.0, bad, 0.0))
    with pytest.raises(ValueError, match="finite"):
        robot.move_to(ToolPose(0.0, 0.0, 0.1, bad))


def test_home_returns_to_the_home_joints(robot: UR5Twin) -> None:
    robot.move_to(ToolPose(0.1, 0.1, 0.05, 1.0))
    robot.home()
    np.testing.assert_allclose(robot.joints(), robot.cfg.home, atol=1e-3)


def test_primitives_pick_and_stack_with_the_arm(scene: Scene, robot: UR5Twin) -> None:
    half = (0.02, 0.02, 0.02)
    src, dst = np.array([0.15, -0.10]), np.array([-0.12, 0.12])
    # Jaws across the carry direction: FloatingGripper.step couples the fingers only
    # loosely (finger 1 tracks finger 0), so a held cube slides along the jaw axis
    # when the TCP accelerates along it; that is the gripper's business, not the arm's.
    carry = dst - src
    theta = math.atan2(carry[1], carry[0]) - math.pi / 2
    cube = scene.add_box(half, *src, theta=theta)
    base = scene.add_box(half, *dst, theta=theta + 0.3, color=(0.2, 0.7, 0.3, 1.0))
    scene.settle([cube, base])
    assert pick(robot, ToolPose(*src, 0.02, theta))
    assert robot.gripper.contacts(cube)
    # The cube hangs 2 cm below the TCP's grasp height: release it 5 mm above the base.
    place(robot, ToolPose(*dst, 0.04 + 0.02 + 0.005, theta))
    robot.home()
    scene.settle([cube, base])
    pos, _ = scene.pose(cube)
    base_pos, _ = scene.pose(base)
    assert abs(pos[2] - 0.06) < 5e-3
    assert np.linalg.norm(pos[:2] - base_pos[:2]) < 0.01
    assert scene.tilt(cube) < 0.05
    assert not robot.holding()
