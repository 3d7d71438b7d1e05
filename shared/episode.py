"""The one episode loop: observe -> select -> step -> observe, for every consumer.

Training, the Zenoh actor, evaluation, rendering and the robot client run
their episodes through :func:`run_episode`, in the shape of Acme's
environment loop: an :class:`Environment` (a simulated task, or the robot
cell), a :class:`Policy` that selects an action from what it sees, and
:class:`Observer` objects (Acme's adders) that see every step and do the rest:
store transitions, publish them, log, draw. The abstract state f_k(s) of the
paper's Eq. 3 is tracked here, by a :class:`shared.abstraction.HistoryTracker`,
so a change to seeding, masking or logging is made once.

This module imports neither torch nor pybullet (the robot client uses it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from shared.abstraction import AbstractState, HistoryTracker
from shared.lattice import ON_LATTICE, Action, Offset
from shared.profiling import OFF, Sections
from shared.tasks.base import Observation, StepResult


class Environment(Protocol):
    """What an episode runs in: a simulated task, or a real or simulated robot cell."""

    def reset(self, seed: int | None = None) -> Observation:
        """Start an episode; ``seed`` fixes its start state (None: the next of the stream)."""
        ...

    def step(self, action: Action) -> StepResult:
        """Execute one pick or place and observe the outcome."""
        ...


@dataclass(frozen=True)
class Decision:
    """What a policy chose: the action and, where it knows them, its index and value."""

    action: Action
    index: int = -1
    """Lattice index of ``action`` (-1: the policy does not act on a lattice)."""
    q: float | None = None
    """Q-value of the chosen action, where the policy computed one."""
    explored: bool = False
    """Chosen by exploration rather than by the greedy policy."""
    info: Mapping[str, Any] = field(default_factory=dict)
    """Whatever else the policy wants its observers to see (e.g. the server's answer)."""
    offset: Offset = ON_LATTICE
    """Where ``action`` lies from the lattice pose of ``index`` (shared.lattice.pose_offset):
    zero for a lattice action, else a pose between lattice poses that was executed
    (a refined answer, an exploratory draw, an oracle's own pose) and is learned there."""


class Policy(Protocol):
    """Selects actions; the Q-function, an oracle or the policy server behind it."""

    def begin(self, observation: Observation) -> None:
        """A new episode starts at ``observation``."""
        ...

    def select(self, observation: Observation, state: AbstractState) -> Decision:
        """The action for this step, given the observation and the abstract state f_k(s)."""
        ...

    def after(self, step: Step) -> None:
        """The chosen action was executed (e.g. keep the server's new state token)."""
        ...


@dataclass(frozen=True)
class Step:
    """One step of an episode, as the observers see it."""

    index: int
    """0-based step number within the episode."""
    observation: Observation
    state: AbstractState
    decision: Decision
    result: StepResult
    next_state: AbstractState

    @property
    def done(self) -> bool:
        return self.result.terminated or self.result.truncated


class Observer(Protocol):
    """Sees an episode as it runs (Acme's adder/observer): stores, publishes, logs, draws."""

    def first(self, observation: Observation) -> None:
        """The episode's first observation."""
        ...

    def step(self, step: Step) -> None:
        """One executed step."""
        ...


def is_success(result: StepResult) -> bool:
    """A step that solved the task: the task says so, or it ended with reward."""
    return bool(result.info.get("success", result.terminated and result.reward > 0))


@dataclass(frozen=True)
class EpisodeSummary:
    """How an episode went."""

    steps: int
    reward: float
    success: bool
    """Some step solved the task (:func:`is_success`)."""
    stopped: bool = False
    """An observer or the policy cut the episode short (:class:`StopEpisode`)."""
    hits: int = 0
    """Scored attempts that succeeded: its steps of the task's :func:`attempt_effector`
    that were a success, or, for a task scored per episode, 1 if it was solved."""
    attempts: int = 1
    """Scored attempts: its steps of the task's attempt effector (stack-rect's places), or
    1 for a task scored per episode."""
    per_attempt: bool = False
    """Its task scores attempts (:func:`attempt_effector`), not episodes."""

    @property
    def score(self) -> float:
        """The episode's measure: hits per attempt (0 without an attempt) where its task
        scores attempts; else 1.0 or 0.0, solved or not."""
        if not self.per_attempt:
            return float(self.success)
        return self.hits / self.attempts if self.attempts else 0.0


def attempt_effector(env: object) -> str | None:
    """The effector whose every step is one scored attempt of ``env``'s task
    (``attempt_effector`` on the task: stack-rect's ``"place"``, the paper's stacking
    attempts), or None for a task scored once per episode."""
    return getattr(env, "attempt_effector", None)


class StopEpisode(Exception):
    """Raised by a policy or observer to end the episode now (e.g. the lattice changed)."""


class PassiveObserver:
    """An observer that does nothing; subclass and override what you need."""

    def first(self, observation: Observation) -> None:
        return None

    def step(self, step: Step) -> None:
        return None


class StepRecorder(PassiveObserver):
    """Keeps every step of an episode (a demonstration's, an actor's)."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def step(self, step: Step) -> None:
        self.steps.append(step)


def run_episode(
    env: Environment,
    policy: Policy,
    tracker: HistoryTracker,
    observers: Sequence[Observer] = (),
    seed: int | None = None,
    first: Observation | None = None,
    max_steps: int | None = None,
    sections: Sections = OFF,
) -> EpisodeSummary:
    """Run one episode of ``policy`` in ``env``; every observer sees every step.

    The episode starts at ``first`` when given (an observation the caller already
    reset to), else at ``env.reset(seed)``. It ends when the environment says it is
    terminated or truncated, after ``max_steps`` steps, or when the policy or an
    observer raises :class:`StopEpisode`. ``sections`` times selection, the
    environment step and the observers (profiles).
    """
    obs = env.reset(seed) if first is None else first
    state = tracker.reset(obs.hand)
    policy.begin(obs)
    for o in observers:
        o.first(obs)
    steps, total, solved = 0, 0.0, False
    scored = attempt_effector(env)
    hits = attempts = 0
    stopped = False
    try:
        while max_steps is None or steps < max_steps:
            with sections("select"):
                decision = policy.select(obs, state)
            with sections("env_step"):
                result = env.step(decision.action)
            nxt = tracker.step(obs.heightmap, decision.action, result.observation.hand)
            step = Step(steps, obs, state, decision, result, nxt)
            steps += 1
            total += result.reward
            solved = solved or is_success(result)
            if decision.action.effector == scored:
                attempts += 1
                hits += is_success(result)
            policy.after(step)
            with sections("observers"):
                for o in observers:
                    o.step(step)
            if step.done:
                break
            obs, state = result.observation, nxt
    except StopEpisode:
        stopped = True
    if scored is None:
        hits, attempts = int(solved), 1
    return EpisodeSummary(steps, total, solved, stopped, hits, attempts, scored is not None)
