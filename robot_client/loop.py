"""The client's loop: look, ask, act, check; the same code for the UR5 and its twin.

Per step (paper §5, the robot experiments):

1. move the wrist camera to each viewpoint (four by default), take a depth
   image, and place it in the workspace frame from the arm's measured TCP and
   the hand-eye calibration;
2. stitch the views with ``shared.stitching.stitch``, the simulator's function;
3. ``POST /v1/act`` with the heightmap, the gripper state and the previous
   answer's ``state_token``;
4. execute the answer with ``shared.primitives``: approach above, straight
   descent to z, close or open, straight retreat (``CellRobot`` converts to
   the base frame and enforces the safety limits);
5. read the gripper: does it hold something?

The client asks for the server's ``top_k`` ranked actions and executes the
best one the gripper state allows: a pick needs an empty hand (the pick
primitive opens the gripper first, which would drop what it holds) and a
place a full one. When none of them fits, or the pose lies outside the
workspace square, the step is a no-op, as in the simulated tasks. What ends an episode
and whether it succeeded comes from an :class:`Episodes` judge: the simulated
task's ground truth, or an operator at a real cell.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from typing import NamedTuple, Protocol

from robot_client.calibration import Calibration
from robot_client.camera import DepthCamera, clip_depth
from robot_client.cell import CellRobot
from shared.api import MAX_TOP_K, ActionChoice, ActResponse
from shared.heightmap import Heightmap
from shared.primitives import PrimitiveConfig, pick, place
from shared.robot import ToolPose
from shared.stitching import View, stitch


class StepOutcome(NamedTuple):
    """What the judge says after a step."""

    reward: float
    done: bool
    """The episode is over (solved, or failed for good)."""
    success: bool


class Episodes(Protocol):
    """Resets the scene and judges each step."""

    def reset(self, seed: int) -> None: ...

    def after_step(self, executed: bool) -> StepOutcome: ...


class Policy(Protocol):
    """The policy server, as the loop sees it (``PolicyClient``)."""

    def act(
        self, hm: Heightmap, holding: bool, state_token: str | None, top_k: int = 1
    ) -> ActResponse: ...


@dataclass(frozen=True)
class LoopConfig:
    """How many episodes, and how long each may run."""

    episodes: int = 1
    max_steps: int = 10
    """Steps after which an unsolved episode ends."""
    seed: int = 0
    """Episode i resets the scene with seed + i."""
    top_k: int = MAX_TOP_K
    """Ranked actions to ask for; the best one the gripper state allows is executed."""


@dataclass(frozen=True)
class StepRecord:
    """One step, for the log."""

    episode: int
    step: int
    rank: int
    """Rank of the executed action among the server's answers (0 = its best); -1 when
    none fitted the gripper state."""
    action: str
    x: float
    y: float
    z: float
    theta: float
    q: float
    policy_version: str
    executed: bool
    """False for a no-op step (nothing moved)."""
    holding: bool
    """The gripper's report after the step."""
    reward: float
    done: bool
    observe_s: float
    """Seconds to take and stitch the views."""
    act_s: float
    """Seconds of the /v1/act round trip."""
    execute_s: float


@dataclass(frozen=True)
class EpisodeRecord:
    episode: int
    seed: int
    steps: int
    success: bool
    reward: float


@dataclass
class LoopResult:
    """Every episode and step of a run."""

    episodes: list[EpisodeRecord] = field(default_factory=list)
    steps: list[StepRecord] = field(default_factory=list)
    wall_s: float = 0.0

    @property
    def success_rate(self) -> float:
        return sum(e.success for e in self.episodes) / max(1, len(self.episodes))

    def summary(self) -> dict[str, object]:
        n = len(self.episodes)
        return {
            "success_rate": self.success_rate,
            "episodes": n,
            "mean_steps": sum(e.steps for e in self.episodes) / max(1, n),
            "policy_versions": sorted({s.policy_version for s in self.steps}),
            "wall_s": round(self.wall_s, 2),
        }


def equivalent_theta(theta: float, current: float) -> float:
    """The jaw angle equal to ``theta`` modulo pi nearest ``current`` (the jaws are symmetric)."""
    return current + (theta - current + math.pi / 2) % math.pi - math.pi / 2


def primitive_waypoints(pose: ToolPose, cfg: PrimitiveConfig) -> tuple[ToolPose, ...]:
    """The TCP poses a pick or place at ``pose`` visits: above, at, above (shared.primitives)."""
    above = pose._replace(z=max(cfg.travel_z, pose.z + cfg.approach))
    return (above, pose, above)


def run_primitive(robot: CellRobot, effector: str, pose: ToolPose, cfg: PrimitiveConfig) -> None:
    """Check every waypoint against the safety limits, then pick or place at ``pose``.

    Checking the whole path first means a grasp below the z floor is refused
    before the arm moves to the approach pose, not half way through.
    """
    for p in primitive_waypoints(pose, cfg):
        robot.safety.check_pose(p)
    robot.safety.check_motion(robot.speed, robot.acceleration)
    if effector == "pick":
        pick(robot, pose, cfg)
    elif effector == "place":
        place(robot, pose, cfg)
    else:
        raise ValueError(f"unknown effector {effector!r}")


def fitting_choice(answer: ActResponse, holding: bool) -> tuple[int, ActionChoice]:
    """(rank, choice) of the best answer the gripper state allows; (-1, the best) if none."""
    ranked = answer.top_k or [_best(answer)]
    for rank, choice in enumerate(ranked):
        if (choice.action == "place") == holding:
            return rank, choice
    return -1, ranked[0]


def _best(answer: ActResponse) -> ActionChoice:
    return ActionChoice(
        action=answer.action,
        x=answer.x,
        y=answer.y,
        z=answer.z,
        theta=answer.theta,
        q=answer.q,
        index=answer.index,
        state_token=answer.state_token,
    )


class RobotLoop:
    """One cell (robot, wrist camera, calibration) driven by one policy."""

    def __init__(
        self,
        robot: CellRobot,
        camera: DepthCamera,
        calibration: Calibration,
        policy: Policy,
        episodes: Episodes,
        on_step: Callable[[StepRecord, Heightmap], None] | None = None,
    ) -> None:
        self.robot = robot
        self.camera = camera
        self.cal = calibration
        self.policy = policy
        self.judge = episodes
        self.on_step = on_step
        self.primitive = calibration.motion.primitive()
        self._half = calibration.workspace.size / 2.0

    def observe(self) -> Heightmap:
        """Take the depth views and stitch them into the workspace heightmap."""
        cam = self.cal.camera
        intr = cam.intrinsics()
        views = []
        for vp in self.cal.view_poses():
            self.robot.move_to(vp)
            pose = self.cal.camera_pose(self.robot.tcp_matrix())
            depth = clip_depth(self.camera.capture(), cam.depth_min, cam.depth_max)
            views.append(View(depth, intr, pose))
        return stitch(views, self.cal.grid()).heightmap

    def execute(self, choice: ActionChoice) -> bool:
        """Run the choice's primitive; False (nothing moved) outside the workspace."""
        if abs(choice.x) > self._half or abs(choice.y) > self._half:
            return False
        theta = equivalent_theta(choice.theta, self.robot.tcp_pose().theta)
        run_primitive(
            self.robot, choice.action, ToolPose(choice.x, choice.y, choice.z, theta), self.primitive
        )
        return True

    def run_episode(
        self, episode: int, seed: int, max_steps: int, top_k: int, out: LoopResult
    ) -> None:
        self.judge.reset(seed)
        self.robot.open()
        token: str | None = None
        holding = False
        outcome = StepOutcome(0.0, False, False)
        steps = 0
        while steps < max_steps and not outcome.done:
            steps += 1
            t0 = time.perf_counter()
            hm = self.observe()
            t1 = time.perf_counter()
            answer = self.policy.act(hm, holding, token, top_k)
            t2 = time.perf_counter()
            rank, choice = fitting_choice(answer, holding)
            executed = rank >= 0 and self.execute(choice)
            holding = self.robot.holding()
            t3 = time.perf_counter()
            if executed:
                token = choice.state_token
            outcome = self.judge.after_step(executed)
            record = StepRecord(
                episode,
                steps,
                rank,
                choice.action,
                choice.x,
                choice.y,
                choice.z,
                choice.theta,
                choice.q,
                answer.policy_version,
                executed,
                holding,
                outcome.reward,
                outcome.done,
                t1 - t0,
                t2 - t1,
                t3 - t2,
            )
            out.steps.append(record)
            if self.on_step is not None:
                self.on_step(record, hm)
        out.episodes.append(EpisodeRecord(episode, seed, steps, outcome.success, outcome.reward))

    def run(self, cfg: LoopConfig) -> LoopResult:
        out = LoopResult()
        t0 = time.perf_counter()
        for i in range(cfg.episodes):
            self.run_episode(i, cfg.seed + i, cfg.max_steps, cfg.top_k, out)
        out.wall_s = time.perf_counter() - t0
        return out


def record_row(record: StepRecord | EpisodeRecord) -> dict[str, object]:
    """A CSV row of a record."""
    return asdict(record)
