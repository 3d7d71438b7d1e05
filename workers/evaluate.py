"""Greedy rollouts of a policy on a task: the figures ``deictic eval`` prints."""

from __future__ import annotations

from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass
from typing import NamedTuple

import torch

from shared.abstraction import AbstractState, HistoryTracker
from shared.lattice import Action, index_to_action
from shared.learning.dense import DenseDeicticQ
from shared.learning.qmodels import QFunction, state_batch
from shared.tasks.base import Observation, StepResult, Task

PolicyFn = Callable[[Observation, AbstractState], Action]
"""Maps the current observation and abstract state to the next action."""


@dataclass(frozen=True)
class EvalResult:
    """Greedy performance over a set of episodes."""

    success_rate: float
    mean_steps: float
    """Mean episode length over all episodes, successful or not."""
    episodes: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def is_success(result: StepResult) -> bool:
    """A step that solved the task: the task says so, or it ended with reward."""
    return bool(result.info.get("success", result.terminated and result.reward > 0))


def greedy_policy(model: QFunction | DenseDeicticQ, device: torch.device) -> PolicyFn:
    """The argmax-Q policy of a Q-function over its lattice."""

    @torch.no_grad()
    def act(obs: Observation, state: AbstractState) -> Action:
        q = model.all_q(state_batch([obs], [state], device))[0]
        return index_to_action(model.lattice, int(q.argmax()))

    return act


def oracle_policy(task: Task) -> PolicyFn:
    """The task's ground-truth solver as a policy."""
    return lambda obs, state: task.oracle()


class Step(NamedTuple):
    """One step of an episode, as :func:`episode` yields it."""

    action: Action
    result: StepResult


def episode(
    policy: PolicyFn, task: Task, tracker: HistoryTracker, first: Observation
) -> Iterator[Step]:
    """Act with ``policy`` from observation ``first`` until the episode ends."""
    obs = first
    state = tracker.reset(obs.hand)
    while True:
        action = policy(obs, state)
        res = task.step(action)
        state = tracker.step(obs.heightmap, action, res.observation.hand)
        obs = res.observation
        yield Step(action, res)
        if res.terminated or res.truncated:
            return


def rollout(
    policy: PolicyFn, task: Task, tracker: HistoryTracker, episodes: int, seed: int
) -> EvalResult:
    """Run ``episodes`` episodes from the seeded start states; count successes."""
    successes, steps = 0, 0
    for ep in range(episodes):
        first = task.reset(seed=seed) if ep == 0 else task.reset()
        solved = False
        for step in episode(policy, task, tracker, first):
            steps += 1
            solved = solved or is_success(step.result)
        successes += solved
    return EvalResult(successes / episodes, steps / episodes, episodes)
