"""The UR5 through ur_rtde: an :class:`~robot_client.cell.Arm` over RTDE.

``URArm`` holds an ``RTDEControlInterface`` and an ``RTDEReceiveInterface``
(or anything with the same methods, such as the tests' fake). Before each move
it checks that both are connected and that the arm is not protective or
emergency stopped; it then sends ``moveL(pose, speed, acceleration, True)``
(asynchronous) and watches the move: a protective stop is answered with
``stopL`` and ``MotionAborted``; an emergency stop or a lost connection (where
no command can reach the arm) raises ``MotionAborted`` at once, as does a move
that takes far longer than its length and speed allow or ends away from its
target. :func:`connect_ur` builds the real interfaces; ur_rtde is
imported there only.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Protocol

from robot_client.calibration import Calibration
from robot_client.cell import CellRobot
from robot_client.robotiq import RobotiqConfig, RobotiqGripper
from robot_client.safety import MotionAborted, SafetyError, check_arm_state


class RTDEControl(Protocol):
    """The part of ur_rtde's ``RTDEControlInterface`` the client uses."""

    def moveL(  # noqa: N802 (ur_rtde's name)
        self, pose: list[float], speed: float, acceleration: float, asynchronous: bool
    ) -> bool: ...

    def stopL(self, a: float) -> None: ...  # noqa: N802

    def setTcp(self, tcp_offset: list[float]) -> bool: ...  # noqa: N802

    def getAsyncOperationProgress(self) -> int: ...  # noqa: N802

    def isPoseWithinSafetyLimits(self, pose: list[float]) -> bool: ...  # noqa: N802

    def getInverseKinematicsHasSolution(self, x: list[float]) -> bool: ...  # noqa: N802

    def isConnected(self) -> bool: ...  # noqa: N802

    def disconnect(self) -> None: ...


class RTDEReceive(Protocol):
    """The part of ur_rtde's ``RTDEReceiveInterface`` the client uses."""

    def getActualTCPPose(self) -> list[float]: ...  # noqa: N802

    def isProtectiveStopped(self) -> bool: ...  # noqa: N802

    def isEmergencyStopped(self) -> bool: ...  # noqa: N802

    def isConnected(self) -> bool: ...  # noqa: N802

    def disconnect(self) -> None: ...


class URConnectionError(RuntimeError):
    """The UR controller (RTDE) could not be reached."""


def nominal_duration(distance: float, speed: float, acceleration: float) -> float:
    """Seconds of a trapezoidal (or triangular) rest-to-rest move of ``distance`` metres."""
    if distance * acceleration <= speed * speed:
        return 2.0 * math.sqrt(distance / acceleration)
    return distance / speed + speed / acceleration


@dataclass(frozen=True)
class MoveTimeout:
    """How long a move may run before it is aborted: ``factor`` x nominal + ``margin``."""

    factor: float = 3.0
    """Multiple of the move's nominal (trapezoid) duration ..."""
    margin: float = 2.0
    """... plus this many seconds."""

    def limit(self, distance: float, speed: float, acceleration: float) -> float:
        """Seconds a move of ``distance`` metres at ``speed``/``acceleration`` may take."""
        return self.factor * nominal_duration(distance, speed, acceleration) + self.margin


@dataclass(frozen=True)
class URArmConfig:
    """How moves are watched."""

    poll_period: float = 0.008
    """Seconds between state checks during a move (RTDE runs at 125-500 Hz)."""
    start_grace: float = 0.2
    """Seconds after sending a move before 'no operation running' may mean 'done'."""
    timeout: MoveTimeout = MoveTimeout()
    """When a move that is still running is stopped and aborted."""
    reach_tolerance: float = 0.003
    """Metres between the target and the measured TCP accepted as arrived."""
    stop_deceleration: float = 2.0
    """Deceleration of stopL (m/s^2) when a move is aborted."""


class URArm:
    """A UR arm over RTDE with the client's state checks around every move."""

    def __init__(
        self,
        control: RTDEControl,
        receive: RTDEReceive,
        cfg: URArmConfig | None = None,
        clock: Callable[[], float] = time.monotonic,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        self.control = control
        self.receive = receive
        self.cfg = cfg or URArmConfig()
        self._clock = clock
        self._sleep = sleep

    def check_state(self) -> None:
        """Raise SafetyError unless connected and not stopped."""
        check_arm_state(
            self.control.isConnected() and self.receive.isConnected(),
            self.receive.isProtectiveStopped(),
            self.receive.isEmergencyStopped(),
        )

    def set_tcp(self, offset: Sequence[float]) -> None:
        self.check_state()
        if not self.control.setTcp([float(v) for v in offset]):
            raise SafetyError(f"the controller refused the TCP offset {list(offset)}")

    def tcp_pose(self) -> list[float]:
        return [float(v) for v in self.receive.getActualTCPPose()]

    def can_reach(self, poses: Sequence[Sequence[float]]) -> bool:
        """Ask the controller, pose by pose: within its safety limits (planes, tool
        orientation, range) and with an inverse-kinematics solution. Raises SafetyError
        when the arm is stopped or disconnected; moves nothing."""
        self.check_state()
        for pose in poses:
            target = [float(v) for v in pose]
            if not self.control.isPoseWithinSafetyLimits(target):
                return False
            if not self.control.getInverseKinematicsHasSolution(target):
                return False
        return True

    def move_linear(self, pose: Sequence[float], speed: float, acceleration: float) -> None:
        """moveL to ``pose`` (base frame) and watch it until it ends; see module docstring."""
        target = [float(v) for v in pose]
        self.check_state()
        start = self.tcp_pose()
        limit = self.cfg.timeout.limit(math.dist(start[:3], target[:3]), speed, acceleration)
        if not self.control.moveL(target, speed, acceleration, True):
            raise MotionAborted(f"the controller refused moveL to {target}")
        t0 = self._clock()
        started = False
        while True:
            self._watch(target)
            running = self.control.getAsyncOperationProgress() >= 0
            started = started or running
            elapsed = self._clock() - t0
            if not running and (started or elapsed >= self.cfg.start_grace):
                break
            if elapsed > limit:
                self._abort(f"moveL to {target} still running after {elapsed:.1f} s")
            self._sleep(self.cfg.poll_period)
        self._watch(target)
        reached = self.tcp_pose()
        miss = math.dist(reached[:3], target[:3])
        if miss > self.cfg.reach_tolerance:
            raise MotionAborted(
                f"moveL ended {miss * 1000:.1f} mm from its target {target} (at {reached})"
            )

    def _watch(self, target: list[float]) -> None:
        """During a move: stop and raise on a stop or a lost connection."""
        if not (self.control.isConnected() and self.receive.isConnected()):
            # Without a connection stopL cannot reach the arm; the controller stops the
            # program itself when RTDE goes silent.
            raise MotionAborted(f"connection to the robot lost during moveL to {target}")
        if self.receive.isEmergencyStopped():
            raise MotionAborted(f"emergency stop during moveL to {target}")
        if self.receive.isProtectiveStopped():
            self._abort(f"protective stop during moveL to {target}")

    def _abort(self, why: str) -> None:
        self.control.stopL(self.cfg.stop_deceleration)
        raise MotionAborted(why)

    def disconnect(self) -> None:
        self.control.disconnect()
        self.receive.disconnect()


def connect_ur(
    robot_ip: str,
    calibration: Calibration,
    gripper: RobotiqConfig | None = None,
    arm: URArmConfig | None = None,
) -> CellRobot:
    """Connect to the UR controller at ``robot_ip`` (RTDE and the Robotiq socket)."""
    try:
        import rtde_control
        import rtde_receive
    except ImportError as err:
        raise RuntimeError("the UR backend needs ur_rtde: pip install 'deictic[ur]'") from err
    try:
        receive = rtde_receive.RTDEReceiveInterface(robot_ip)
        control = rtde_control.RTDEControlInterface(robot_ip)
    except RuntimeError as err:
        raise URConnectionError(
            f"cannot connect to the UR controller at {robot_ip}: {err}"
        ) from None
    grip = RobotiqGripper(gripper or RobotiqConfig(host=robot_ip))
    grip.connect()
    grip.activate()
    return CellRobot(URArm(control, receive, arm), grip, calibration)
