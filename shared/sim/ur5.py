"""A pybullet twin of the UR5 arm carrying the floating gripper on its flange.

The arm is built from Universal Robots' published Denavit-Hartenberg table
(standard DH, ``T_i = Rz(q_i) Tz(d_i) Tx(a_i) Rx(alpha_i)``) as one
``createMultiBody`` of primitive shapes, so no URDF or mesh files are needed
and the pure-numpy :func:`forward_kinematics` describes exactly the same arm.
Pybullet link ``i`` (joint ``i``) has its frame where DH frame ``i-1`` is once
rotated by ``q_i``, so every joint turns about its link's z axis; a fixed link
``FLANGE_LINK`` carries DH frame 6, the tool flange, with z out of the flange.
The gripper's palm sits on the flange: the TCP is ``tool_length`` along flange
z and the jaws close along flange x, so a top-down pose at jaw angle theta is
the flange rotation :func:`top_down_rotation` ``(theta)``.

:class:`UR5Twin` implements :class:`shared.robot.Robot`, so the pick and place
primitives that drive the floating gripper drive the arm unchanged:
``move_to`` solves damped-least-squares IK on the DH model along a straight
Cartesian line of the TCP, then tracks the joint path with position control,
stepping through ``FloatingGripper.step`` so the finger coupling keeps working.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import pybullet
from numpy.typing import ArrayLike, NDArray
from pybullet_utils.bullet_client import BulletClient

from shared.geometry import wrap_angle
from shared.robot import ToolPose
from shared.se3 import matrix_to_rotvec as rot_log
from shared.se3 import rotvec_to_matrix as rot_exp
from shared.se3 import top_down_rotation
from shared.se3 import transform as _transform
from shared.sim.gripper import FloatingGripper

DH_D = (0.089159, 0.0, 0.0, 0.10915, 0.09465, 0.0823)
"""UR5 DH link offsets d_i in metres (Universal Robots)."""
DH_A = (0.0, -0.425, -0.39225, 0.0, 0.0, 0.0)
"""UR5 DH link lengths a_i in metres."""
DH_ALPHA = (math.pi / 2, 0.0, 0.0, math.pi / 2, -math.pi / 2, 0.0)
"""UR5 DH link twists alpha_i in radians."""
N_JOINTS = 6
FLANGE_LINK = 6
"""Pybullet link index of the tool flange (DH frame 6), fixed to wrist 3."""

_MASSES = (3.7, 8.393, 2.275, 1.219, 1.219, 0.1879)
"""Link masses in kg (shoulder ... wrist 3), as in UR's published URDF."""
_BASE_HEIGHT = 0.05
"""Height of the fixed base cylinder; the shoulder link starts above it, clear of the table."""

Mat = NDArray[np.float64]


@dataclass(frozen=True)
class UR5Config:
    """Placement, limits and motion settings of the UR5 twin."""

    base_position: tuple[float, float, float] = (0.0, -0.45, 0.0)
    """Workspace-frame origin of the robot base frame: behind the near (-y) edge, on the table."""
    base_yaw: float = 0.0
    """Rotation of the base frame about z from the workspace frame; at 0 the workspace is along
    the base's +y, reached with the shoulder pan near -pi/2."""
    home: tuple[float, float, float, float, float, float] = (
        -math.pi / 2,
        -2.0,
        1.0,
        -math.pi / 2 + 1.0,
        -math.pi / 2,
        0.0,
    )
    """Joint angles (rad) to start and park at: tool straight down, jaw theta 0, TCP at about
    (-0.11, -0.32, 0.63), so arm and gripper stay above z = 0.5 or behind the workspace,
    out of the orthographic camera's view."""
    joint_speed: tuple[float, float, float, float, float, float] = (math.pi,) * 6
    """Joint speed limits in rad/s (UR5: 180 deg/s on every joint)."""
    joint_force: tuple[float, float, float, float, float, float] = (
        150.0,
        150.0,
        150.0,
        28.0,
        28.0,
        28.0,
    )
    """Joint torque limits in N m (UR5 data sheet)."""
    tcp_speed: float = 0.5
    """Peak TCP speed of a straight-line move in m/s."""
    tcp_accel: float = 3.0
    """Peak TCP acceleration of a straight-line move in m/s^2."""
    rot_speed: float = 2.0
    """Peak tool rotation speed in rad/s."""
    rot_accel: float = 12.0
    """Peak tool angular acceleration in rad/s^2."""
    joint_limit: float = 2 * math.pi
    """Largest |angle| of any joint in radians (UR5: +-360 deg)."""
    ik_tolerance: float = 1e-3
    """Largest IK position residual in metres; a pose needing more is unreachable."""
    ik_rot_tolerance: float = 0.01
    """Largest IK orientation residual in radians."""
    path_resolution: float = 0.002
    """Metres between IK waypoints along a line (radians / 0.05 m for rotation)."""
    settle_steps: int = 120
    """Most simulation steps to wait after a move for the joints to reach the goal."""


# -- kinematics (pure numpy) -------------------------------------------------------


def _dh(q: float, d: float, a: float, alpha: float) -> Mat:
    cq, sq, ca, sa = math.cos(q), math.sin(q), math.cos(alpha), math.sin(alpha)
    return np.array(
        [
            [cq, -sq * ca, sq * sa, a * cq],
            [sq, cq * ca, -cq * sa, a * sq],
            [0.0, sa, ca, d],
            [0.0, 0.0, 0.0, 1.0],
        ]
    )


def dh_frames(q: ArrayLike) -> list[Mat]:
    """DH frames 0..6 in the base frame (frame 0 is the base, frame 6 the flange)."""
    qs = np.asarray(q, dtype=np.float64).reshape(N_JOINTS)
    frames = [np.eye(4)]
    for i in range(N_JOINTS):
        frames.append(frames[-1] @ _dh(float(qs[i]), DH_D[i], DH_A[i], DH_ALPHA[i]))
    return frames


def forward_kinematics(q: ArrayLike) -> Mat:
    """4x4 pose of the tool flange in the robot base frame for joint angles ``q``."""
    return dh_frames(q)[-1]


def jacobian(q: ArrayLike) -> Mat:
    """6x6 geometric Jacobian of the flange (linear rows first) in the base frame."""
    return _jacobian_of(dh_frames(q))


def _jacobian_of(frames: list[Mat]) -> Mat:
    """The Jacobian of :func:`jacobian` from the DH frames already computed."""
    joints = np.stack(frames[:N_JOINTS])  # (6, 4, 4): joint i turns about frame i's z
    z, p = joints[:, :3, 2], joints[:, :3, 3]
    r = frames[-1][:3, 3] - p
    linear = np.stack(
        [
            z[:, 1] * r[:, 2] - z[:, 2] * r[:, 1],
            z[:, 2] * r[:, 0] - z[:, 0] * r[:, 2],
            z[:, 0] * r[:, 1] - z[:, 1] * r[:, 0],
        ]
    )
    return np.concatenate([linear, z.T])


def inverse_kinematics(
    target: ArrayLike, seed: ArrayLike, max_iter: int = 100, damping: float = 1e-3
) -> tuple[Mat, float, float]:
    """Damped-least-squares IK of the flange pose ``target`` (4x4, base frame) from ``seed``.

    Returns the joint angles and the remaining position (m) and orientation (rad)
    residuals; the caller decides whether they are small enough. Seeded close to
    the answer (as along a path) it converges in one or two Newton steps and stays
    on the seed's branch.
    """
    t = np.asarray(target, dtype=np.float64)
    q = np.asarray(seed, dtype=np.float64).reshape(N_JOINTS).copy()
    lam2 = damping**2
    for _ in range(max_iter):
        frames = dh_frames(q)
        cur = frames[-1]
        err = np.concatenate([t[:3, 3] - cur[:3, 3], rot_log(t[:3, :3] @ cur[:3, :3].T)])
        if np.linalg.norm(err[:3]) < 1e-7 and np.linalg.norm(err[3:]) < 1e-7:
            break
        jac = _jacobian_of(frames)
        dq = jac.T @ np.linalg.solve(jac @ jac.T + lam2 * np.eye(6), err)
        # Cap the step so a far seed cannot fling the solution onto another branch.
        q += dq * min(1.0, 0.5 / max(float(np.abs(dq).max()), 1e-12))
    cur = forward_kinematics(q)
    pos_err = float(np.linalg.norm(t[:3, 3] - cur[:3, 3]))
    rot_err = float(np.linalg.norm(rot_log(t[:3, :3] @ cur[:3, :3].T)))
    return q, pos_err, rot_err


def _smoothstep(u: Mat) -> Mat:
    """Rest-to-rest time profile s(u) = 3u^2 - 2u^3: peak rate 1.5, peak accel 6."""
    return u * u * (3.0 - 2.0 * u)


# -- the pybullet body -------------------------------------------------------------


class _Cylinder(NamedTuple):
    """A cylinder of a link's shape, its axis from p0 to p1 in the link frame."""

    p0: tuple[float, float, float]
    p1: tuple[float, float, float]
    radius: float


class _Link(NamedTuple):
    parts: list[_Cylinder]
    rgba: list[float]
    com: tuple[float, float, float]
    """Centre of mass in the link frame."""


def _cylinder_pose(cyl: _Cylinder) -> tuple[list[float], float, list[float]]:
    """Centre, length and orientation (quaternion) of a cylinder in its link frame."""
    a, b = np.asarray(cyl.p0, dtype=np.float64), np.asarray(cyl.p1, dtype=np.float64)
    length = float(np.linalg.norm(b - a))
    z = (b - a) / length
    # Rotate pybullet's cylinder axis (local z) onto z.
    w = np.cross([0.0, 0.0, 1.0], z)
    angle = math.atan2(float(np.linalg.norm(w)), float(z[2]))
    axis = w / np.linalg.norm(w) if np.linalg.norm(w) > 1e-9 else np.array([1.0, 0.0, 0.0])
    xyz = axis * math.sin(angle / 2)
    quat = [float(xyz[0]), float(xyz[1]), float(xyz[2]), math.cos(angle / 2)]
    return [float(v) for v in (a + b) / 2], length, quat


def _link_shapes(
    client: BulletClient, parts: list[_Cylinder], rgba: list[float]
) -> tuple[int, int]:
    """Compound collision and visual shapes of a link's cylinders."""
    poses = [_cylinder_pose(cyl) for cyl in parts]
    n = len(parts)
    radii = [cyl.radius for cyl in parts]
    lengths = [length for _, length, _ in poses]
    centres = [centre for centre, _, _ in poses]
    orns = [quat for _, _, quat in poses]
    col = client.createCollisionShapeArray(
        shapeTypes=[pybullet.GEOM_CYLINDER] * n,
        radii=radii,
        lengths=lengths,
        collisionFramePositions=centres,
        collisionFrameOrientations=orns,
    )
    vis = client.createVisualShapeArray(
        shapeTypes=[pybullet.GEOM_CYLINDER] * n,
        radii=radii,
        lengths=lengths,
        rgbaColors=[rgba] * n,
        visualFramePositions=centres,
        visualFrameOrientations=orns,
    )
    return int(col), int(vis)


def _build_arm(client: BulletClient, cfg: UR5Config) -> int:
    """The UR5 as a fixed-base multibody of cylinders sized roughly like the real arm."""
    d1, a2, a3, d4, d5, d6 = DH_D[0], DH_A[1], DH_A[2], DH_D[3], DH_D[4], DH_D[5]
    grey, blue = [0.7, 0.7, 0.72, 1.0], [0.35, 0.55, 0.75, 1.0]
    # Each link in its own frame (z = its joint axis): a housing around the joint
    # and a tube towards the next joint.
    links = [
        _Link([_Cylinder((0, 0, _BASE_HEIGHT), (0, 0, d1 - 0.01), 0.06)], blue, (0, 0, 0.07)),
        _Link(
            [
                _Cylinder((0, 0, -0.065), (0, 0, 0.065), 0.06),
                _Cylinder((-0.05, 0, 0), (a2 + 0.05, 0, 0), 0.045),
            ],
            grey,
            (a2 / 2, 0, 0),
        ),
        _Link(
            [
                _Cylinder((0, 0, -0.055), (0, 0, 0.055), 0.05),
                _Cylinder((-0.04, 0, 0), (a3 + 0.03, 0, 0), 0.038),
            ],
            grey,
            (a3 / 2, 0, 0),
        ),
        _Link([_Cylinder((0, 0, -0.045), (0, 0, d4), 0.045)], blue, (0, 0, d4 / 2)),
        _Link([_Cylinder((0, 0, -0.045), (0, 0, d5), 0.045)], blue, (0, 0, d5 / 2)),
        _Link([_Cylinder((0, 0, 0.0), (0, 0, d6 - 0.002), 0.04)], grey, (0, 0, d6 / 2)),
    ]
    cols, viss = [], []
    for link in links:
        col, vis = _link_shapes(client, link.parts, link.rgba)
        cols.append(col)
        viss.append(vis)
    base_col, base_vis = _link_shapes(
        client, [_Cylinder((0, 0, 0), (0, 0, _BASE_HEIGHT), 0.075)], blue
    )
    # Joint i's frame, at q_i = 0, in link i-1's frame: the rest of DH transform i-1.
    joint_pos: list[list[float]] = [[0.0, 0.0, 0.0]]
    joint_orn: list[list[float]] = [[0.0, 0.0, 0.0, 1.0]]
    for i in range(N_JOINTS):
        joint_pos.append([DH_A[i], 0.0, DH_D[i]])
        joint_orn.append(list(client.getQuaternionFromEuler([DH_ALPHA[i], 0.0, 0.0])))
    body = client.createMultiBody(
        baseMass=0.0,
        baseCollisionShapeIndex=base_col,
        baseVisualShapeIndex=base_vis,
        basePosition=list(cfg.base_position),
        baseOrientation=client.getQuaternionFromEuler([0.0, 0.0, cfg.base_yaw]),
        linkMasses=[*_MASSES, 0.01],
        linkCollisionShapeIndices=[*cols, -1],
        linkVisualShapeIndices=[*viss, -1],
        linkPositions=joint_pos,
        linkOrientations=joint_orn,
        linkInertialFramePositions=[list(link.com) for link in links] + [[0.0, 0.0, 0.0]],
        linkInertialFrameOrientations=[[0.0, 0.0, 0.0, 1.0]] * (N_JOINTS + 1),
        linkParentIndices=[0, 1, 2, 3, 4, 5, 6],
        linkJointTypes=[pybullet.JOINT_REVOLUTE] * N_JOINTS + [pybullet.JOINT_FIXED],
        linkJointAxis=[[0.0, 0.0, 1.0]] * (N_JOINTS + 1),
    )
    return int(body)


# -- the twin ------------------------------------------------------------------------


class LinePlan(NamedTuple):
    """IK waypoints of a straight TCP line."""

    s: Mat
    """Path parameter of each waypoint, 0 (start) to 1 (goal)."""
    joints: Mat
    """Joint angles at each waypoint, shape (len(s), 6)."""
    length: float
    """TCP travel in metres."""
    angle: float
    """Tool rotation in radians."""


class UR5Twin:
    """A simulated UR5 with the 2F-85-sized gripper mounted on its flange (a ``Robot``)."""

    def __init__(
        self,
        client: BulletClient,
        cfg: UR5Config | None = None,
        gripper: FloatingGripper | None = None,
    ) -> None:
        self.c = client
        self.cfg = cfg or UR5Config()
        self.gripper = gripper or FloatingGripper(client)
        self.body = _build_arm(client, self.cfg)
        self._joints = list(range(N_JOINTS))
        self._dt = float(client.getPhysicsEngineParameters()["fixedTimeStep"])
        cy, sy = math.cos(self.cfg.base_yaw), math.sin(self.cfg.base_yaw)
        self._base = _transform(
            np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]]), self.cfg.base_position
        )
        self._base_inv = np.linalg.inv(self._base)
        g = self.gripper.cfg
        # The palm sits on the flange and the TCP is at the fingertips below it.
        self.tool_length = g.palm_size[2] + g.finger_length
        self._tool = np.eye(4)
        self._tool[2, 3] = self.tool_length
        self._tool_inv = np.linalg.inv(self._tool)
        for j, q in zip(self._joints, self.cfg.home, strict=True):
            client.resetJointState(self.body, j, q, 0.0)
        # The gripper is rigidly attached; contacts between it and the wrist mean nothing.
        for link in range(-1, FLANGE_LINK + 1):
            for glink in (-1, 0, 1):
                client.setCollisionFilterPair(self.body, self.gripper.body, link, glink, 0)
        self.gripper.mount(self.body, FLANGE_LINK, (0.0, 0.0, self.tool_length))
        self._settle(np.asarray(self.cfg.home, dtype=np.float64))

    # -- state ------------------------------------------------------------------------

    def joints(self) -> Mat:
        """Current joint angles in radians."""
        return np.array([s[0] for s in self.c.getJointStates(self.body, self._joints)])

    def flange_matrix(self, q: ArrayLike) -> Mat:
        """4x4 workspace-frame pose of the flange for joint angles ``q`` (DH model)."""
        return self._base @ forward_kinematics(q)

    def tcp_matrix(self, q: ArrayLike) -> Mat:
        """4x4 workspace-frame pose of the TCP for joint angles ``q`` (DH model)."""
        return self.flange_matrix(q) @ self._tool

    def tcp_pose(self) -> ToolPose:
        """The TCP of the gripper body as it actually is, not as commanded."""
        pos, quat = self.c.getBasePositionAndOrientation(self.gripper.body)
        rot = np.asarray(self.c.getMatrixFromQuaternion(quat)).reshape(3, 3)
        tcp = np.asarray(pos) - rot[:, 2] * self.gripper.tcp_offset
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        return ToolPose(float(tcp[0]), float(tcp[1]), float(tcp[2]), yaw)

    def holding(self) -> bool:
        return self.gripper.holding()

    # -- motion -----------------------------------------------------------------------

    def open(self) -> None:
        self.gripper.open()

    def close(self) -> None:
        self.gripper.close()

    def plan_line(self, pose: ToolPose, q0: ArrayLike | None = None) -> LinePlan:
        """IK waypoints of a straight TCP line from joints ``q0`` (default: the current
        ones) to ``pose``.

        Position and tool rotation are interpolated together. The TCP ends at the
        yaw asked, exactly, as a UR's moveL does: the jaws are symmetric, but what
        they hold off-centre is not, so which of a jaw angle's two equals to ask
        for is the caller's choice (``robot_client.loop.CellEnvironment``). The yaw
        turns the short way or, when that would wind a wrist past its limit, a
        full turn further, the other way round first (the same end rotation), then
        the same way. Raises ValueError
        for a non-finite pose or one the arm cannot reach, before anything moves.
        """
        if not all(math.isfinite(v) for v in pose):
            raise ValueError(f"UR5Twin: pose must be finite, got {pose}")
        start = self.joints() if q0 is None else np.asarray(q0, dtype=np.float64)
        r0 = self.tcp_matrix(start)[:3, :3]
        th0 = math.atan2(r0[1, 0], r0[0, 0])
        short = wrap_angle(pose.theta - th0)
        # Then a full turn further either way, the smaller turn first. Both are needed
        # for a turn near zero: which sense unwinds depends on the joint at its limit,
        # not on the sign of a turn as small as the wrist's settling error.
        full = math.copysign(2.0 * math.pi, short)
        for turn in (short, short - full, short + full):
            plan = self._plan(pose, start, turn)
            if float(np.abs(plan.joints).max()) <= self.cfg.joint_limit:
                return plan
        raise ValueError(f"UR5Twin: pose {tuple(pose)} is beyond the joint limits")

    def reachable(self, poses: Sequence[ToolPose]) -> bool:
        """Whether straight lines through ``poses`` in turn, from the current joints,
        stay within reach and the joint limits; plans only, nothing moves."""
        q: Mat = self.joints()
        for pose in poses:
            try:
                q = self.plan_line(pose, q).joints[-1]
            except ValueError:
                return False
        return True

    def _plan(self, pose: ToolPose, q0: Mat, turn: float) -> LinePlan:
        """The line to ``pose`` turning the tool by ``turn`` rad about the vertical."""
        cfg = self.cfg
        start = self.tcp_matrix(q0)
        r0, p0 = start[:3, :3], start[:3, 3]
        th0 = math.atan2(r0[1, 0], r0[0, 0])
        p1 = np.array([pose.x, pose.y, pose.z])
        # The turn about the vertical (in the start tool frame), then what is left of
        # the end rotation (a tilt, near zero when the start is top-down): a turn of
        # any size, either sense, ends at exactly the rotation asked.
        turn_w = turn * r0[2, :]
        rest = rot_log(rot_exp(turn_w).T @ r0.T @ top_down_rotation(th0 + turn))
        length = float(np.linalg.norm(p1 - p0))
        angle = abs(turn) + float(np.linalg.norm(rest))
        m = max(1, math.ceil(max(length, 0.05 * angle) / cfg.path_resolution))
        s = np.linspace(0.0, 1.0, m + 1)
        path = np.empty((m + 1, N_JOINTS))
        path[0] = q = q0
        for k in range(1, m + 1):
            rot = r0 @ rot_exp(s[k] * turn_w) @ rot_exp(s[k] * rest)
            tcp = _transform(rot, p0 + s[k] * (p1 - p0))
            q, pos_err, rot_err = inverse_kinematics(self._base_inv @ tcp @ self._tool_inv, q)
            if pos_err > cfg.ik_tolerance or rot_err > cfg.ik_rot_tolerance:
                raise ValueError(
                    f"UR5Twin: pose {tuple(pose)} is out of reach (IK residual "
                    f"{pos_err * 1e3:.1f} mm, {rot_err:.3f} rad at {s[k]:.0%} of the line)"
                )
            path[k] = q
        return LinePlan(s, path, length, angle)

    def move_to(self, pose: ToolPose) -> None:
        """Move the TCP to ``pose`` along a straight line (blocking)."""
        plan = self.plan_line(pose)
        cfg = self.cfg
        # A smoothstep profile has peak rate 1.5/T and peak acceleration 6/T^2; take
        # the shortest duration within the TCP's and every joint's limits.
        dq_ds = np.abs(np.diff(plan.joints, axis=0)).max(axis=0) * (len(plan.s) - 1)
        duration = max(
            1.5 * plan.length / cfg.tcp_speed,
            math.sqrt(6.0 * plan.length / cfg.tcp_accel),
            1.5 * plan.angle / cfg.rot_speed,
            math.sqrt(6.0 * plan.angle / cfg.rot_accel),
            float(np.max(1.5 * dq_ds / np.asarray(cfg.joint_speed))),
        )
        self._track(plan.s, plan.joints, duration)

    def move_joints(self, q: ArrayLike) -> None:
        """Move to joint angles ``q`` by joint interpolation (not a straight TCP line)."""
        goal = np.asarray(q, dtype=np.float64).reshape(N_JOINTS)
        if not np.all(np.isfinite(goal)):
            raise ValueError(f"UR5Twin: joint angles must be finite, got {goal}")
        path = np.stack([self.joints(), goal])
        dq = np.abs(path[1] - path[0])
        duration = float(np.max(1.5 * dq / np.asarray(self.cfg.joint_speed)))
        self._track(np.array([0.0, 1.0]), path, duration)

    def home(self) -> None:
        """Return to the configured home joints, out of the camera's view."""
        self.move_joints(self.cfg.home)

    def _track(self, s: Mat, path: Mat, duration: float) -> None:
        """Follow the joint path ``path(s)`` in ``duration`` seconds, then settle at its end."""
        n = max(1, math.ceil(duration / self._dt))
        st = _smoothstep(np.arange(1, n + 1) / n)
        targets = np.stack([np.interp(st, s, path[:, j]) for j in range(N_JOINTS)], axis=1)
        velocities = np.diff(np.vstack([path[:1], targets]), axis=0) / self._dt
        for k in range(n):
            self._command(targets[k], velocities[k])
            self.gripper.step()
        self._settle(path[-1])

    def _settle(self, goal: Mat, tol: float = 1e-4) -> None:
        """Hold ``goal`` until every joint is within ``tol`` rad (or settle_steps pass)."""
        self._command(goal, np.zeros(N_JOINTS))
        for _ in range(self.cfg.settle_steps):
            self.gripper.step()
            if float(np.abs(self.joints() - goal).max()) < tol:
                return

    def _command(self, q: Mat, qd: Mat) -> None:
        self.c.setJointMotorControlArray(
            self.body,
            self._joints,
            pybullet.POSITION_CONTROL,
            targetPositions=q.tolist(),
            targetVelocities=qd.tolist(),
            forces=list(self.cfg.joint_force),
        )
