"""A floating two-finger parallel-jaw gripper sized like a Robotiq 2F-85.

The palm is a free body held by a fixed constraint that we move along straight
paths; the two fingers are prismatic joints closing along the palm's x axis
(the jaw axis, at angle theta in the workspace) under a force limit, so a grasp
succeeds only if friction actually lifts the object.

Frames: the tool centre point (TCP) is midway between the fingertips at their
lower edge. A commanded pose (x, y, z, theta) puts the TCP there with the jaws
closing along (cos theta, sin theta, 0).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pybullet
from pybullet_utils.bullet_client import BulletClient

from shared.footprint import JawGeometry
from shared.robot import ToolPose


@dataclass(frozen=True)
class PalmDrive:
    """How the constraint that holds the palm drives it."""

    force: float = 300.0
    """Force limit of the constraint (ten times this once mounted on an arm)."""
    speed: float = 0.6
    """Straight-line speed of the free palm in m/s."""
    turn_speed: float = 3.0
    """Yaw rate of the free palm in rad/s."""


@dataclass(frozen=True)
class GripperConfig:
    """Geometry and actuation of the gripper."""

    jaws: JawGeometry = field(default_factory=JawGeometry)
    """The finger pads, shared with the heightmap footprint."""
    finger_length: float = 0.05
    """Finger length below the palm."""
    palm_size: tuple[float, float, float] = (0.12, 0.06, 0.04)
    """Palm box (along jaw, across jaw, height)."""
    grip_force: float = 20.0
    """Finger force limit in newtons (the 2F-85 range is 20-235 N)."""
    finger_speed: float = 0.15
    """Finger closing speed in m/s."""
    palm: PalmDrive = field(default_factory=PalmDrive)
    """How the palm is moved (free) or held (mounted)."""
    friction: float = 1.5
    """Lateral friction of the finger pads."""


class FloatingGripper:
    """The gripper body in a scene, with open/close and straight-line moves."""

    def __init__(self, client: BulletClient, cfg: GripperConfig | None = None) -> None:
        self.c = client
        self.cfg = cfg or GripperConfig()
        g = self.cfg
        jaws = g.jaws
        px, py, pz = (v / 2 for v in g.palm_size)
        pad = [jaws.pad_thickness / 2, jaws.pad_width / 2, g.finger_length / 2]
        c = client
        palm_col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=[px, py, pz])
        palm_vis = c.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=[px, py, pz], rgbaColor=[0.2, 0.2, 0.2, 1]
        )
        pad_col = c.createCollisionShape(pybullet.GEOM_BOX, halfExtents=pad)
        pad_vis = c.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=pad, rgbaColor=[0.4, 0.4, 0.4, 1]
        )
        # Palm centre sits finger_length + pz above the TCP; fingers hang below it.
        self._tcp_offset = g.finger_length + pz
        open_x = jaws.stroke / 2 + pad[0]
        fz = -(pz + pad[2])
        self.body = c.createMultiBody(
            baseMass=0.5,
            baseCollisionShapeIndex=palm_col,
            baseVisualShapeIndex=palm_vis,
            basePosition=[0, 0, 1.0],
            linkMasses=[0.05, 0.05],
            linkCollisionShapeIndices=[pad_col, pad_col],
            linkVisualShapeIndices=[pad_vis, pad_vis],
            linkPositions=[[open_x, 0, fz], [-open_x, 0, fz]],
            linkOrientations=[[0, 0, 0, 1]] * 2,
            linkInertialFramePositions=[[0, 0, 0]] * 2,
            linkInertialFrameOrientations=[[0, 0, 0, 1]] * 2,
            linkParentIndices=[0, 0],
            linkJointTypes=[pybullet.JOINT_PRISMATIC] * 2,
            linkJointAxis=[[-1, 0, 0], [1, 0, 0]],
        )
        for link in (-1, 0, 1):
            c.changeDynamics(self.body, link, lateralFriction=g.friction, spinningFriction=0.002)
        for j in (0, 1):
            c.changeDynamics(self.body, j, jointLowerLimit=0.0, jointUpperLimit=jaws.stroke / 2)
        self.constraint = c.createConstraint(
            self.body, -1, -1, -1, pybullet.JOINT_FIXED, [0, 0, 0], [0, 0, 0], [0, 0, 1.0]
        )
        self._target = np.array([0.0, 0.0, 1.0])
        self._theta = 0.0
        self._finger_target = 0.0
        self.mounted = False
        # Two independently force-limited fingers balance at any position, so a
        # held object would drift along the jaw axis; the 2F-85's linkage keeps
        # the fingers symmetric, which a gear constraint (q1 = q0) reproduces.
        self.c.setJointMotorControl2(self.body, 1, pybullet.VELOCITY_CONTROL, force=0)
        gear = self.c.createConstraint(
            self.body, 0, self.body, 1, pybullet.JOINT_GEAR, [1, 0, 0], [0, 0, 0], [0, 0, 0]
        )
        self.c.changeConstraint(gear, gearRatio=-1, maxForce=10 * self.cfg.grip_force, erp=0.2)
        self._drive_fingers(0.0)

    # -- state ---------------------------------------------------------------------

    @property
    def tcp_offset(self) -> float:
        """Height of the palm's centre above the TCP."""
        return self._tcp_offset

    def tcp_pose(self) -> ToolPose:
        """Current TCP pose (the palm is assumed level)."""
        pos, quat = self.c.getBasePositionAndOrientation(self.body)
        yaw = self.c.getEulerFromQuaternion(quat)[2]
        return ToolPose(pos[0], pos[1], pos[2] - self._tcp_offset, float(yaw))

    def holding(self) -> bool:
        """Closed on something: the fingers stopped short of meeting."""
        return self._finger_target > 0 and self.opening() > 0.004

    def mount(
        self, parent: int, parent_link: int, tcp_in_parent: tuple[float, float, float]
    ) -> None:
        """Fix the palm to a robot's flange instead of the world (the UR5 twin).

        ``tcp_in_parent`` is where the TCP sits in the parent link's frame, whose
        z axis must point along the tool (down, for top-down grasps).
        """
        c = self.c
        c.removeConstraint(self.constraint)
        x, y, z = tcp_in_parent
        # The palm frame is the TCP frame raised by tcp_offset along its own z,
        # flipped so that the fingers point along the parent's +z.
        flip = c.getQuaternionFromEuler([np.pi, 0, 0])
        # pybullet takes constraint frames relative to the parent's centre of mass,
        # not its link frame, so go through the link's inertial frame.
        info = c.getDynamicsInfo(parent, parent_link)
        com_inv = c.invertTransform(info[3], info[4])
        frame_pos, frame_orn = c.multiplyTransforms(
            com_inv[0], com_inv[1], [x, y, z - self._tcp_offset], flip
        )
        if parent_link == -1:
            com_pos, com_orn = c.getBasePositionAndOrientation(parent)
        else:
            state = c.getLinkState(parent, parent_link, computeForwardKinematics=True)
            com_pos, com_orn = state[0], state[1]
        # Start the palm where the constraint holds it, rather than letting the
        # constraint yank it there from wherever it floated.
        palm_pos, palm_orn = c.multiplyTransforms(com_pos, com_orn, frame_pos, frame_orn)
        c.resetBasePositionAndOrientation(self.body, palm_pos, palm_orn)
        c.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        self.constraint = c.createConstraint(
            parent,
            parent_link,
            self.body,
            -1,
            pybullet.JOINT_FIXED,
            [0, 0, 0],
            frame_pos,
            [0, 0, 0],
            frame_orn,
        )
        c.changeConstraint(self.constraint, maxForce=self.cfg.palm.force * 10)
        for link in (-1, 0, 1):
            c.setCollisionFilterPair(parent, self.body, parent_link, link, 0)
        self.mounted = True

    def opening(self) -> float:
        """Distance between the finger pads in metres."""
        q = [self.c.getJointState(self.body, j)[0] for j in (0, 1)]
        return float(self.cfg.jaws.stroke - q[0] - q[1])

    def contacts(self, body: int) -> bool:
        """True when both fingers touch ``body``."""
        return all(self.c.getContactPoints(self.body, body, j, -1) for j in (0, 1))

    # -- motion --------------------------------------------------------------------

    def teleport(self, pose: ToolPose) -> None:
        """Jump the TCP to a pose at rest (used only where nothing is in the way)."""
        x, y, z, theta = pose
        pos = [x, y, z + self._tcp_offset]
        quat = self.c.getQuaternionFromEuler([0, 0, theta])
        self.c.resetBasePositionAndOrientation(self.body, pos, quat)
        self.c.resetBaseVelocity(self.body, [0, 0, 0], [0, 0, 0])
        self._target = np.array(pos)
        self._theta = theta
        self.c.changeConstraint(self.constraint, pos, quat, maxForce=self.cfg.palm.force)

    def move_to(self, pose: ToolPose, settle: int = 4) -> None:
        """Straight-line move of the TCP at the configured speed."""
        x, y, z, th = pose
        # Jaw angles are equivalent modulo pi: turn the short way.
        dth = (th - self._theta + np.pi / 2) % np.pi - np.pi / 2
        goal = np.array([x, y, z + self._tcp_offset])
        dt = self.c.getPhysicsEngineParameters()["fixedTimeStep"]
        dist = float(np.linalg.norm(goal - self._target))
        palm = self.cfg.palm
        n = max(1, int(np.ceil(max(dist / palm.speed, abs(dth) / palm.turn_speed) / dt)))
        start, th0 = self._target, self._theta
        for i in range(1, n + 1):
            p = start + (goal - start) * i / n
            quat = self.c.getQuaternionFromEuler([0, 0, th0 + dth * i / n])
            self.c.changeConstraint(self.constraint, p.tolist(), quat, maxForce=palm.force)
            self.step()
        th = th0 + dth
        self._target = goal
        self._theta = th
        self.step(settle)

    def step(self, n: int = 1) -> None:
        """Step the simulation (the gear constraint keeps the fingers symmetric)."""
        for _ in range(n):
            self.c.stepSimulation()

    def _drive_fingers(self, q: float) -> None:
        self._finger_target = q
        self.c.setJointMotorControl2(
            self.body,
            0,
            pybullet.POSITION_CONTROL,
            targetPosition=q,
            force=self.cfg.grip_force,
            maxVelocity=self.cfg.finger_speed,
        )

    def _wait_fingers(self, max_steps: int = 240, every: int = 4) -> None:
        """Step until the opening changes by under 0.2 mm in ``every`` steps."""
        last = self.opening()
        for i in range(max_steps):
            self.step()
            if i % every == every - 1:
                now = self.opening()
                if abs(now - last) < 2e-4:
                    return
                last = now

    def close(self) -> None:
        """Close under the force limit until the fingers stop."""
        self._drive_fingers(self.cfg.jaws.stroke / 2)
        self._wait_fingers()

    def open(self) -> None:
        """Open fully (returns at once when already open)."""
        if self._finger_target == 0.0 and self.opening() > self.cfg.jaws.stroke - 1e-3:
            return
        self._drive_fingers(0.0)
        self._wait_fingers()
