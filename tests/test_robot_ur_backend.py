"""The UR backend against a fake of ur_rtde and a real loopback Robotiq gripper socket.

``FakeUR`` has the methods of ``RTDEControlInterface`` and
``RTDEReceiveInterface`` that the client calls, records every command and
finishes an asynchronous move after a few progress polls (faults can be
injected at a chosen poll). ``RobotiqStub`` (robot_client/robotiq_stub.py) is
a real TCP server on a free loopback port speaking the URCap's ASCII protocol: ``SET ...`` answers
``ack``, ``GET POS`` answers ``POS 227`` and so on, with the fingers stopping
on an object when one is between them.
"""

from __future__ import annotations

import math
import socket
import subprocess
import sys
import threading
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from robot_client.calibration import Calibration, load_calibration
from robot_client.cell import CellRobot
from robot_client.frames import rotvec_to_matrix
from robot_client.loop import run_primitive
from robot_client.robotiq import GripperError, RobotiqConfig, RobotiqGripper
from robot_client.robotiq_stub import RobotiqStub
from robot_client.safety import MotionAborted, SafetyError
from robot_client.ur_backend import URArm, URArmConfig, nominal_duration
from shared.primitives import PrimitiveConfig, pick, place
from shared.robot import ToolPose

EXAMPLE = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.example.toml"
HOME = [-0.05, -0.4, 0.3, math.pi, 0.0, 0.0]
"""Base-frame start pose of the fake arm."""


class FakeUR:
    """In-process stand-in for RTDEControlInterface + RTDEReceiveInterface."""

    def __init__(self, polls_per_move: int = 3) -> None:
        self.pose = list(HOME)
        self.polls_per_move = polls_per_move
        self.moves: list[tuple[list[float], float, float, bool]] = []
        self.stops: list[float] = []
        self.tcp: list[float] | None = None
        self.connected = True
        self.protective = False
        self.estop = False
        self.shortfall = 0.0
        """Metres above its target at which a move ends (0: it arrives)."""
        self.at_poll: tuple[int, str, bool] | None = None
        """(n, flag, value): at the n-th poll (1, 2, ...) of a move, set ``flag`` (protective,
        estop or connected) to ``value``."""
        self._target: list[float] | None = None
        self._poll = 0
        self.max_reach = 0.85
        """Base-frame distance beyond which the controller finds no IK solution."""
        self.queries: list[tuple[str, list[float]]] = []

    # RTDEControlInterface
    def moveL(  # noqa: N802
        self, pose: list[float], speed: float, acceleration: float, asynchronous: bool
    ) -> bool:
        self.moves.append((list(pose), speed, acceleration, asynchronous))
        self._target = list(pose)
        self._poll = 0
        return True

    def getAsyncOperationProgress(self) -> int:  # noqa: N802
        if self._target is None:
            return -1
        self._poll += 1
        if self.at_poll is not None and self.at_poll[0] == self._poll:
            setattr(self, self.at_poll[1], self.at_poll[2])
        if self.protective or self.estop or not self.connected:
            self._target = None  # the controller halted the motion
            return -1
        if self._poll >= self.polls_per_move:
            self.pose, self._target = self._target, None
            self.pose[2] += self.shortfall
            return -1
        return 0

    def isPoseWithinSafetyLimits(self, pose: list[float]) -> bool:  # noqa: N802
        self.queries.append(("safety", list(pose)))
        return pose[2] > -0.05  # a safety plane just below the table

    def getInverseKinematicsHasSolution(self, x: list[float]) -> bool:  # noqa: N802
        self.queries.append(("ik", list(x)))
        return math.dist(x[:3], (0.0, 0.0, 0.0)) <= self.max_reach

    def stopL(self, a: float = 10.0, asynchronous: bool = False) -> None:  # noqa: N802
        self.stops.append(a)
        self._target = None

    def setTcp(self, tcp_offset: list[float]) -> bool:  # noqa: N802
        self.tcp = list(tcp_offset)
        return True

    def isConnected(self) -> bool:  # noqa: N802
        return self.connected

    def disconnect(self) -> None:
        self.connected = False

    # RTDEReceiveInterface
    def getActualTCPPose(self) -> list[float]:  # noqa: N802
        return list(self.pose)

    def isProtectiveStopped(self) -> bool:  # noqa: N802
        return self.protective

    def isEmergencyStopped(self) -> bool:  # noqa: N802
        return self.estop


@pytest.fixture
def gripper_server() -> Iterator[RobotiqStub]:
    server = RobotiqStub()
    thread = threading.Thread(target=server.serve_forever, args=(0.01,), daemon=True)
    thread.start()
    yield server
    server.shutdown()
    server.server_close()


def connect_gripper(server: RobotiqStub) -> RobotiqGripper:
    port = server.server_address[1]
    g = RobotiqGripper(RobotiqConfig(host="127.0.0.1", port=port, poll_period=0.0))
    g.connect()
    g.activate()
    return g


def make_robot(fake: FakeUR, gripper: RobotiqGripper, cal: Calibration | None = None) -> CellRobot:
    arm = URArm(fake, fake, URArmConfig(poll_period=0.0, start_grace=0.0))
    return CellRobot(arm, gripper, cal or load_calibration(EXAMPLE))


def expected_rotvec(theta: float) -> np.ndarray:
    """Example cell, by hand: base = Rz(90 deg) * top-down(theta) is a half turn about the
    horizontal axis at (theta + 90 deg) / 2."""
    phi = (theta + math.pi / 2) / 2
    return math.pi * np.array([math.cos(phi), math.sin(phi), 0.0])


def assert_pose(cmd: list[float], xyz: tuple[float, float, float], theta: float) -> None:
    np.testing.assert_allclose(cmd[:3], xyz, atol=1e-12)
    rv = np.asarray(cmd[3:])
    want = expected_rotvec(theta)
    assert np.allclose(rv, want, atol=1e-9) or np.allclose(rv, -want, atol=1e-9), rv
    # Both signs are the same half turn; the rotation itself must match exactly.
    np.testing.assert_allclose(rotvec_to_matrix(rv), rotvec_to_matrix(want), atol=1e-9)


# -- commanded motion -------------------------------------------------------------


def test_pick_commands_exact_poses_speeds_and_gripper(gripper_server: RobotiqStub) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    assert fake.tcp == [0.0, 0.0, 0.174, 0.0, 0.0, 0.0]  # the calibration's TCP, via setTcp
    gripper_server.lines.clear()
    held = pick(robot, ToolPose(0.1, 0.05, 0.02, 0.3), PrimitiveConfig(approach=0.1, travel_z=0.25))
    assert held
    # Workspace (0.1, 0.05, z) is base (-0.05, -0.4, z - 0.02) in the example cell.
    # Down at the free speed; back up with the block in the jaws at the calibration's carry speed.
    assert [m[1:] for m in fake.moves] == [(0.25, 0.5, True)] * 2 + [(0.15, 0.3, True)]
    assert_pose(fake.moves[0][0], (-0.05, -0.4, 0.23), 0.3)  # above, at travel height
    assert_pose(fake.moves[1][0], (-0.05, -0.4, 0.0), 0.3)  # straight down to z
    assert_pose(fake.moves[2][0], (-0.05, -0.4, 0.23), 0.3)  # straight back up
    sets = [line for line in gripper_server.lines if line.startswith("SET")]
    assert sets == ["SET POS 0 SPE 255 FOR 100 GTO 1", "SET POS 255 SPE 255 FOR 100 GTO 1"]
    assert robot.gripper.position() == 227  # type: ignore[attr-defined]
    assert fake.stops == []


def test_place_opens_at_the_pose_and_reports_empty(gripper_server: RobotiqStub) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    robot.close()
    assert robot.holding()
    place(robot, ToolPose(-0.2, 0.1, 0.05, 2.0), PrimitiveConfig(approach=0.1, travel_z=0.12))
    assert not robot.holding()
    # travel_z 0.12 < z + approach: the descent starts 10 cm above the release height.
    assert_pose(fake.moves[0][0], (-0.1, -0.7, 0.13), 2.0)
    assert_pose(fake.moves[1][0], (-0.1, -0.7, 0.03), 2.0)
    # Carried to the release at the carry speed, back up empty at the free speed.
    assert [m[1:] for m in fake.moves] == [(0.15, 0.3, True)] * 2 + [(0.25, 0.5, True)]
    assert robot.tcp_pose() == pytest.approx(ToolPose(-0.2, 0.1, 0.15, 2.0), abs=1e-9)


def test_speed_and_acceleration_come_from_the_calibration(gripper_server: RobotiqStub) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    robot.speed, robot.acceleration = 0.5, 1.2  # exactly at the limits: allowed
    robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    assert fake.moves[-1][1:] == (0.5, 1.2, True)


# -- safety aborts before any motion ------------------------------------------------


@pytest.mark.parametrize(
    ("pose", "match"),
    [
        (ToolPose(0.5, 0.0, 0.2, 0.0), "outside the workspace bounds"),
        (ToolPose(0.0, -0.4, 0.2, 0.0), "outside the workspace bounds"),
        (ToolPose(0.0, 0.0, 0.001, 0.0), "below the floor"),
        (ToolPose(0.0, 0.0, -0.05, 0.0), "below the floor"),
        (ToolPose(0.0, 0.0, 0.9, 0.0), "above the ceiling"),
        (ToolPose(0.0, float("nan"), 0.2, 0.0), "not finite"),
    ],
)
def test_unsafe_poses_never_reach_the_arm(
    gripper_server: RobotiqStub, pose: ToolPose, match: str
) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    with pytest.raises(SafetyError, match=match):
        robot.move_to(pose)
    for effector in ("pick", "place"):
        with pytest.raises(SafetyError, match=match):
            run_primitive(robot, effector, pose, PrimitiveConfig())
    assert fake.moves == []
    assert not any(line.startswith("SET POS") for line in gripper_server.lines)


@pytest.mark.parametrize(
    ("speed", "acc", "match"),
    [(0.51, 0.5, "speed 0.51"), (0.25, 1.3, "acceleration 1.3"), (-0.1, 0.5, "speed")],
)
def test_too_fast_is_refused(
    gripper_server: RobotiqStub, speed: float, acc: float, match: str
) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    robot.speed, robot.acceleration = speed, acc
    with pytest.raises(SafetyError, match=match):
        robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    assert fake.moves == []


@pytest.mark.parametrize(
    ("fault", "match"),
    [
        ("protective", "protective stopped"),
        ("estop", "emergency stopped"),
        ("connected", "connection to the robot is lost"),
    ],
)
def test_stopped_or_disconnected_arm_refuses_motion(
    gripper_server: RobotiqStub, fault: str, match: str
) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    setattr(fake, fault, fault == "protective" or fault == "estop")
    with pytest.raises(SafetyError, match=match):
        robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    assert fake.moves == []


def test_can_reach_asks_the_controller_and_never_moves(gripper_server: RobotiqStub) -> None:
    fake = FakeUR()
    robot = make_robot(fake, connect_gripper(gripper_server))
    near = [ToolPose(0.1, 0.05, 0.25, 0.3), ToolPose(0.1, 0.05, 0.02, 0.3)]
    assert robot.can_reach(near)
    # Both checks, pose by pose, on the base-frame poses moveL would get.
    assert [q[0] for q in fake.queries] == ["safety", "ik", "safety", "ik"]
    assert_pose(fake.queries[1][1], (-0.05, -0.4, 0.23), 0.3)
    fake.max_reach = 0.3  # the arm's reach shrinks: no IK solution for the same poses
    assert not robot.can_reach(near)
    # Outside the client's own box it is refused before the controller is asked.
    fake.queries.clear()
    assert not robot.can_reach([ToolPose(0.1, 0.05, 0.9, 0.0)])
    assert fake.queries == []
    assert fake.moves == []
    fake.protective = True
    with pytest.raises(SafetyError, match="protective stopped"):
        robot.can_reach(near)
    assert fake.moves == []


# -- aborts during motion -----------------------------------------------------------


def test_protective_stop_mid_motion_stops_and_blocks_further_moves(
    gripper_server: RobotiqStub,
) -> None:
    fake = FakeUR(polls_per_move=5)
    fake.at_poll = (2, "protective", True)
    robot = make_robot(fake, connect_gripper(gripper_server))
    with pytest.raises(MotionAborted, match="protective stop during moveL"):
        run_primitive(robot, "pick", ToolPose(0.0, 0.0, 0.02, 0.0), PrimitiveConfig())
    assert len(fake.moves) == 1  # the approach move; nothing after the stop
    assert fake.stops == [2.0]
    assert fake.pose == HOME  # the fake never arrived
    with pytest.raises(SafetyError, match="protective stopped"):
        robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    assert len(fake.moves) == 1


def test_lost_connection_mid_motion_aborts(gripper_server: RobotiqStub) -> None:
    fake = FakeUR(polls_per_move=5)
    fake.at_poll = (3, "connected", False)
    robot = make_robot(fake, connect_gripper(gripper_server))
    with pytest.raises(MotionAborted, match="connection to the robot lost"):
        robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    with pytest.raises(SafetyError, match="connection to the robot is lost"):
        robot.move_to(ToolPose(0.0, 0.0, 0.3, 0.0))
    assert len(fake.moves) == 1


def test_a_move_that_never_ends_times_out_and_is_stopped() -> None:
    fake = FakeUR(polls_per_move=10**9)
    now = [0.0]

    def sleep(dt: float) -> None:
        now[0] += dt

    arm = URArm(fake, fake, URArmConfig(poll_period=0.05), clock=lambda: now[0], sleep=sleep)
    target = [-0.05, -0.4, 0.1, math.pi, 0.0, 0.0]  # 0.2 m below HOME
    with pytest.raises(MotionAborted, match="still running"):
        arm.move_linear(target, 0.25, 0.5)
    assert fake.stops == [2.0]
    limit = 3.0 * nominal_duration(0.2, 0.25, 0.5) + 2.0
    assert limit < now[0] <= limit + 0.051


def test_a_move_that_ends_short_of_its_target_is_an_abort() -> None:
    fake = FakeUR()
    arm = URArm(fake, fake, URArmConfig(poll_period=0.0, start_grace=0.0))
    fake.shortfall = 0.0029  # within the 3 mm tolerance
    arm.move_linear([-0.05, -0.4, 0.1, math.pi, 0.0, 0.0], 0.25, 0.5)
    fake.shortfall = 0.01
    with pytest.raises(MotionAborted, match="10.0 mm from its target"):
        arm.move_linear([-0.05, -0.4, 0.2, math.pi, 0.0, 0.0], 0.25, 0.5)


def test_nominal_duration() -> None:
    assert nominal_duration(0.5, 0.25, 0.5) == pytest.approx(0.5 / 0.25 + 0.25 / 0.5)
    # Too short to reach full speed: a triangle profile.
    assert nominal_duration(0.02, 0.25, 0.5) == pytest.approx(2 * math.sqrt(0.02 / 0.5))


# -- the gripper socket -------------------------------------------------------------


def test_gripper_protocol_activation_and_object_detection(gripper_server: RobotiqStub) -> None:
    g = connect_gripper(gripper_server)
    assert gripper_server.lines[:2] == ["GET STA", "SET ACT 1"]
    assert g.get("STA") == 3
    g.close()
    assert g.holding() and g.position() == 227
    g.open()
    assert not g.holding() and g.position() == 0
    gripper_server.object_at = None
    g.close()
    assert not g.holding() and g.position() == 255  # closed on nothing
    g.disconnect()


def test_gripper_errors_are_clear(gripper_server: RobotiqStub) -> None:
    g = connect_gripper(gripper_server)
    with pytest.raises(GripperError, match="answered '\\?'"):
        g.set(sta=3)  # a read-only variable: the server answers '?'
    with pytest.raises(GripperError, match="cannot reach the gripper socket"):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            free = s.getsockname()[1]
        RobotiqGripper(RobotiqConfig(host="127.0.0.1", port=free)).connect()
    with pytest.raises(GripperError, match="not connected"):
        RobotiqGripper(RobotiqConfig(host="127.0.0.1")).get("POS")


def test_the_stub_runs_as_a_process_for_ursim() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "robot_client.robotiq_stub", "--port", str(port)],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None
        assert proc.stdout.readline().strip() == f"robotiq stub on 127.0.0.1:{port}"
        g = RobotiqGripper(RobotiqConfig(host="127.0.0.1", port=port, poll_period=0.0))
        g.connect()
        g.activate()
        g.close()
        assert g.holding() and g.position() == 227
        g.disconnect()
    finally:
        proc.terminate()
        proc.wait(timeout=10)
