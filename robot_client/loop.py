"""The client's episodes: look, ask, act, check; the same code for the UR5 and its twin.

Each episode runs through :func:`shared.episode.run_episode`, the loop that
training, the actors and evaluation use, with three robot-side roles:

- :class:`CellEnvironment`, the cell as an ``Environment``: ``reset`` resets
  the scene (the :class:`Episodes` judge), opens the gripper and looks;
  ``step`` executes one pick or place and looks again;
- :class:`RemotePolicy`, the policy server as a ``Policy``: it asks
  ``POST /v1/act`` and carries the ``state_token`` of each executed answer;
- :class:`StepLog`, an ``Observer`` that writes the step and episode rows and
  calls the ``on_step`` hook (the step pictures).

A step at the cell (paper §5, the robot experiments):

1. move the wrist camera to each viewpoint (four by default), take a depth
   image, and place it in the workspace frame from the arm's measured TCP and
   the hand-eye calibration;
2. stitch the views with ``shared.stitching.stitch``, the simulator's function,
   and clean the map with its validity mask (``shared.cleaning.clean_heightmap``,
   the server's and the simulator's step: outliers and flying pixels out, holes
   filled);
3. ``POST /v1/act`` with the heightmap, the gripper state and the previous
   answer's ``state_token``;
4. execute the answer with ``shared.primitives``: approach above, straight
   descent to z, close or open, straight retreat (``CellRobot`` converts to
   the base frame and enforces the safety limits);
5. read the gripper: does it hold something?

The client asks for the server's ``top_k`` ranked actions and executes the
best one the cell can execute (:meth:`CellEnvironment.can_execute`): the
gripper state allows it (a pick needs an empty hand, since the pick primitive
opens the gripper first and would drop what it holds, and a place a full one),
its pose lies in the workspace square, and every waypoint of its primitive
passes the safety limits and lies within the arm's reach (the twin plans the
lines through its joint limits, the UR asks its controller), all checked
before anything moves. When none of them can be executed the step is a no-op
(rank -1), as in the simulated tasks. What ends an
episode and whether it succeeded comes from an :class:`Episodes` judge: the
simulated task's ground truth, or an operator at a real cell. After an
episode's last step the cell does not look again: the arm makes no move that
no decision needs.
"""

from __future__ import annotations

import math
import secrets
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple, Protocol

from robot_client.calibration import Calibration
from robot_client.camera import DepthCamera, clip_depth
from robot_client.cell import CellRobot
from shared.abstraction import AbstractState, HistoryTracker
from shared.api import MAX_TOP_K, ActionChoice, ActResponse, LabelSource, OutcomeReport
from shared.episode import Decision, Observer, Step, run_episode
from shared.heightmap import Heightmap
from shared.lattice import Action
from shared.primitives import PrimitiveConfig, carry_angle, pick, place, waypoints
from shared.robot import ToolPose
from shared.stitching import View, stitch
from shared.tasks.base import Observation, StepResult


class StepOutcome(NamedTuple):
    """What the judge says after a step."""

    reward: float
    done: bool
    """The episode is over (solved, or failed for good)."""
    success: bool
    held: str = ""
    """What the fingers hold after the step, where the judge knows: ``object`` (one of
    the task's), ``distractor``, or ``""`` (nothing, or a judge that cannot tell)."""


class Episodes(Protocol):
    """Resets the scene and judges each step."""

    def reset(self, seed: int | None) -> None: ...

    def started(self, hm: Heightmap) -> None:
        """The episode's first heightmap (the scene as reset)."""

    def after_step(
        self, executed: bool, holding: bool, look: Callable[[], Heightmap]
    ) -> StepOutcome:
        """The step's outcome; ``holding`` says whether the fingers hold something now, and
        ``look`` gives the heightmap after the step (taken once, and the loop's next)."""
        ...


class PolicyServer(Protocol):
    """The policy server, as the loop sees it (``ApiClient``)."""

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        *,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse: ...

    def report_outcome(self, outcome: OutcomeReport) -> Any: ...


@dataclass(frozen=True)
class LoopConfig:
    """How many episodes, and what to ask the server (the cell sets the step limit)."""

    episodes: int = 1
    seed: int = 0
    """Episode i resets the scene with seed + i."""
    top_k: int = MAX_TOP_K
    """Ranked actions to ask for; the best one the cell can execute is executed."""
    run_id: str = ""
    """Names this run's episodes in the outcomes reported to the server's canary
    (episode i is ``<run_id>-<i>``); '': a fresh random id."""
    label_source: LabelSource = "judge"
    """Who judges the episodes the outcomes report: the cell's check or an operator."""


@dataclass(frozen=True)
class StepRecord:
    """One step, for the log."""

    episode: int
    step: int
    rank: int
    """Rank of the executed action among the server's answers (0 = its best); -1 when
    the cell could execute none of them."""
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
    held: str = ""
    """The judge's word on what the fingers hold after the step (:class:`StepOutcome`)."""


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
    publish: dict[str, object] | None = None
    """With ``--publish``: episodes submitted and those not yet acknowledged at the end."""
    http_retries: int = 0
    """Requests sent again on a fresh connection (``shared.api_client.ApiClient.retries``)."""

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
            "http_retries": self.http_retries,
            **({} if self.publish is None else {"publish": self.publish}),
        }


OnStep = Callable[[StepRecord, Heightmap, ActResponse], None]
"""A hook seeing each step's row, the heightmap it acted on and the server's answer."""


def run_primitive(robot: CellRobot, effector: str, pose: ToolPose, cfg: PrimitiveConfig) -> None:
    """Check every waypoint against the safety limits, then pick or place at ``pose``.

    Checking the whole path first means a grasp below the z floor is refused
    before the arm moves to the approach pose, not half way through.
    """
    for p in waypoints(pose, cfg):
        robot.safety.check_pose(p)
    robot.check_motion()
    if effector == "pick":
        pick(robot, pose, cfg)
    elif effector == "place":
        place(robot, pose, cfg)
    else:
        raise ValueError(f"unknown effector {effector!r}")


def fits(effector: str, holding: bool) -> bool:
    """A pick needs an empty hand (it opens the gripper first), a place a full one."""
    return (effector == "place") == holding


Executable = Callable[[Action, bool], bool]
"""Whether the cell can execute an action with the hand full (True) or empty."""


def action_of(choice: ActionChoice) -> Action:
    """The server's ranked answer as the ``Action`` the cell executes."""
    return Action(choice.action, choice.x, choice.y, choice.theta, choice.z)


def fitting_choice(
    answer: ActResponse, holding: bool, can_execute: Executable | None = None
) -> tuple[int, ActionChoice]:
    """(rank, choice) of the best answer the cell can execute (by default: that the
    gripper state allows); (-1, the best) if none."""
    # The server ranks at least one action; an answer without the list is its best alone.
    ranked = answer.top_k or [
        ActionChoice.model_validate(answer.model_dump(exclude={"policy_version", "top_k"}))
    ]
    for rank, choice in enumerate(ranked):
        if can_execute is None:
            ok = fits(choice.action, holding)
        else:
            ok = can_execute(action_of(choice), holding)
        if ok:
            return rank, choice
    return -1, ranked[0]


class CellEnvironment:
    """The cell (robot, wrist camera, calibration, judge) as a ``shared.episode.Environment``.

    ``step`` returns ``info`` with ``success`` (the judge's), ``executed`` (False for a
    no-op step), ``observe_s`` (seconds spent taking the views the step acted on) and
    ``execute_s`` (seconds of the motion and the gripper read). An episode is truncated
    after ``max_steps`` steps.
    """

    def __init__(
        self,
        robot: CellRobot,
        camera: DepthCamera,
        calibration: Calibration,
        judge: Episodes,
        max_steps: int,
        clean: bool = True,
    ) -> None:
        self.robot, self.camera, self.cal, self.judge = robot, camera, calibration, judge
        self.clean = clean
        """Clean each stitched map with its mask (False: send it as stitched)."""
        self.max_steps = max_steps
        self.primitive = calibration.motion.primitive()
        self._half = calibration.workspace.size / 2.0
        self._steps = 0
        self._current: Observation | None = None
        self._observe_s = 0.0
        self._checked: tuple[Action, bool, ToolPose] | None = None
        """The (action, hand, pose) that ``can_execute`` passed last, until the arm moves."""
        self._grasp_theta: float | None = None
        """The jaw angle of the last pick or place of what the hand holds (None: nothing)."""

    def observe(self) -> Heightmap:
        """Take the depth views, stitch them into the workspace heightmap and clean it."""
        self._checked = None
        cam = self.cal.camera
        intr = cam.intrinsics()
        views = []
        for vp in self.cal.view_poses():
            self.robot.move_to(vp)
            pose = self.cal.camera_pose(self.robot.tcp_matrix())
            depth = clip_depth(self.camera.capture(), cam.depth_min, cam.depth_max)
            views.append(View(depth, intr, pose))
        got = stitch(views, self.cal.grid())
        return got.cleaned() if self.clean else got.heightmap

    def _look(self, holding: bool) -> Observation:
        t0 = time.perf_counter()
        self._current = Observation(self.observe(), 1.0 if holding else 0.0)
        self._observe_s = time.perf_counter() - t0
        return self._current

    def reset(self, seed: int | None = None) -> Observation:
        """Reset the scene, open the gripper (the hand is then empty) and look."""
        self.judge.reset(seed)
        self.robot.open()
        self._grasp_theta = None
        self._steps = 0
        first = self._look(holding=False)
        self.judge.started(first.heightmap)
        return first

    def tool_poses(self, action: Action, holding: bool) -> tuple[ToolPose, ...]:
        """The TCP poses that execute ``action``, best first.

        The jaws are symmetric, so a jaw angle has two equals modulo pi, but what
        they hold off-centre is not: training turns the hand the short way from
        the grasp, so a place's angle is the equal nearest the angle of the grasp
        (the views in between turn the wrist; the held object turns with it). A
        pick's is the equal nearest the jaw angle now, then the other.
        """
        if action.z is None:
            raise ValueError(f"the cell needs the height z of {action} (the server gives it)")
        now = self.robot.tcp_pose().theta
        grasp = self._grasp_theta if holding else None
        near = carry_angle(action.theta, now, grasp)  # the rule the simulator trains with
        thetas = (near,) if grasp is not None else (near, near - math.copysign(math.pi, near - now))
        return tuple(ToolPose(action.x, action.y, action.z, t) for t in thetas)

    def can_execute(self, action: Action, holding: bool) -> bool:
        """Whether ``action`` can run from here, checked before anything moves: the
        effector fits the gripper state, the pose lies in the workspace square, and
        every waypoint of the primitive at one of its :meth:`tool_poses` passes the
        safety limits and is within reach."""
        return self._executable(action, holding) is not None

    def _executable(self, action: Action, holding: bool) -> ToolPose | None:
        if self._checked is not None and self._checked[:2] == (action, holding):
            return self._checked[2]
        self._checked = None
        if not fits(action.effector, holding):
            return None
        if abs(action.x) > self._half or abs(action.y) > self._half:
            return None
        for pose in self.tool_poses(action, holding):
            if self.robot.can_reach(waypoints(pose, self.primitive)):
                self._checked = (action, holding, pose)
                return pose
        return None

    def execute(self, action: Action, holding: bool) -> bool:
        """Run the action's primitive at the first of its :meth:`tool_poses` the cell
        can execute; False (nothing moved) when there is none (:meth:`can_execute`;
        not planned again for the action it has just passed)."""
        pose = self._executable(action, holding)
        self._checked = None
        if pose is None:
            return False
        run_primitive(self.robot, action.effector, pose, self.primitive)
        # The hand and what it holds turned together to pose.theta; a place that
        # released nothing leaves the object in the hand at that angle.
        self._grasp_theta = pose.theta if self.robot.holding() else None
        return True

    def step(self, action: Action) -> StepResult:
        current = self._current
        if current is None:
            raise RuntimeError("step() before reset()")
        t0 = time.perf_counter()
        executed = self.execute(action, current.hand > 0.5)
        holding = self.robot.holding()
        execute_s = time.perf_counter() - t0
        seen: list[Observation] = []

        def look() -> Heightmap:
            if not seen:
                seen.append(self._look(holding))
            return seen[0].heightmap

        outcome = self.judge.after_step(executed, holding, look)
        self._steps += 1
        truncated = not outcome.done and self._steps >= self.max_steps
        info = {
            "success": outcome.success,
            "executed": executed,
            "observe_s": self._observe_s,
            "execute_s": execute_s,
            "held": outcome.held,
        }
        if seen:  # the judge looked already
            nxt = seen[0]
        elif outcome.done or truncated:
            # The episode is over: keep the last views rather than move the arm for new ones.
            nxt = Observation(current.heightmap, 1.0 if holding else 0.0)
        else:
            nxt = self._look(holding)
        return StepResult(nxt, outcome.reward, outcome.done, truncated, info)


class RemotePolicy:
    """The policy server as a ``shared.episode.Policy``.

    It asks for ``top_k`` ranked actions and chooses the best the cell can execute
    (:func:`fitting_choice` with ``can_execute``; without it, the best the gripper state
    allows). The server tracks the abstract state f_k(s) itself, in the
    ``state_token`` of each answer: the token of the chosen answer is sent with the next
    request once that answer has been executed. ``Decision.info`` holds the ``answer``,
    the ``choice``, its ``rank`` and ``act_s`` (seconds of the round trip).
    """

    def __init__(
        self,
        server: PolicyServer,
        top_k: int = MAX_TOP_K,
        can_execute: Executable | None = None,
        label_source: LabelSource = "judge",
    ) -> None:
        self.server = server
        self.top_k = top_k
        self.can_execute = can_execute
        self.label_source: LabelSource = label_source
        self.episode_id = ""
        """The id the current episode's outcome is reported under (set by the loop)."""
        self.outcome: OutcomeReport | None = None
        """How the last episode ended, not yet delivered to the server: it goes with the
        next request (the canary's live record), or by :meth:`flush_outcome`."""
        self._token: str | None = None

    def begin(self, observation: Observation) -> None:
        self._token = None

    def flush_outcome(self) -> None:
        """Deliver a pending outcome on its own (the run's last episode)."""
        if self.outcome is not None:
            self.server.report_outcome(self.outcome)
            self.outcome = None

    def select(self, observation: Observation, state: AbstractState) -> Decision:
        holding = observation.hand > 0.5
        t0 = time.perf_counter()
        answer = self.server.act(
            observation.heightmap, holding, self._token, self.top_k, outcome=self.outcome
        )
        self.outcome = None
        act_s = time.perf_counter() - t0
        rank, c = fitting_choice(answer, holding, self.can_execute)
        return Decision(
            action_of(c),
            index=c.index,
            q=c.q,
            info={"answer": answer, "choice": c, "rank": rank, "act_s": act_s},
            offset=c.offset,
        )

    def after(self, step: Step) -> None:
        if step.result.info["executed"]:
            self._token = step.decision.info["choice"].state_token
        if step.done and self.episode_id:
            self.outcome = OutcomeReport(
                episode=self.episode_id,
                policy_version=step.decision.info["answer"].policy_version,
                success=bool(step.result.info["success"]),
                label_source=self.label_source,
            )


@dataclass
class StepLog:
    """An ``Observer`` writing one episode's :class:`StepRecord` rows and its
    :class:`EpisodeRecord` into ``out``; ``on_step`` sees each row, the heightmap
    the step acted on and the server's answer (its ranked ``top_k``)."""

    out: LoopResult
    episode: int
    seed: int
    on_step: OnStep | None = None

    def first(self, observation: Observation) -> None:
        return None

    def step(self, step: Step) -> None:
        d, r = step.decision, step.result
        choice: ActionChoice = d.info["choice"]
        record = StepRecord(
            episode=self.episode,
            step=step.index + 1,
            rank=d.info["rank"],
            **choice.model_dump(include={"action", "x", "y", "z", "theta", "q"}),
            policy_version=d.info["answer"].policy_version,
            executed=r.info["executed"],
            holding=r.observation.hand > 0.5,
            reward=r.reward,
            done=r.terminated,
            observe_s=r.info["observe_s"],
            act_s=d.info["act_s"],
            execute_s=r.info["execute_s"],
            held=r.info.get("held", ""),
        )
        self.out.steps.append(record)
        if self.on_step is not None:
            self.on_step(record, step.observation.heightmap, d.info["answer"])
        if step.done:
            self.out.episodes.append(
                EpisodeRecord(self.episode, self.seed, record.step, r.info["success"], r.reward)
            )


def run_loop(
    env: CellEnvironment,
    server: PolicyServer,
    cfg: LoopConfig,
    on_step: OnStep | None = None,
    observers: Sequence[Observer] = (),
    tracker: HistoryTracker | None = None,
) -> LoopResult:
    """Run ``cfg.episodes`` episodes of the policy ``server`` at the cell ``env``;
    ``observers`` see every step too (the cell publisher), with the abstract state of
    ``tracker`` (default: the gripper state only)."""
    policy = RemotePolicy(server, cfg.top_k, env.can_execute, cfg.label_source)
    run_id = cfg.run_id or secrets.token_hex(6)
    # The server keeps f_k(s) in its state token; locally the gripper state (k = 1)
    # is enough, unless an observer publishes the held patch of a k = 2 model.
    tracker = tracker or HistoryTracker(k=1, crop_size=1)
    out = LoopResult()
    t0 = time.perf_counter()
    for i in range(cfg.episodes):
        seed = cfg.seed + i
        watch = [StepLog(out, i, seed, on_step), *observers]
        policy.episode_id = f"{run_id}-{i}"
        run_episode(env, policy, tracker, watch, seed=seed)
    policy.flush_outcome()
    out.wall_s = time.perf_counter() - t0
    return out
