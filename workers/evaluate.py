"""Greedy rollouts of a policy on a task: the figures ``deictic eval`` prints."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import asdict, dataclass

import torch

from shared.abstraction import AbstractState, HistoryTracker
from shared.lattice import Action, index_to_action
from shared.learning.qmodels import DeicticQ, FlatQ, state_batch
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


def greedy_policy(model: FlatQ | DeicticQ, device: torch.device) -> PolicyFn:
    """The argmax-Q policy of a Q-function over its lattice."""

    @torch.no_grad()
    def act(obs: Observation, state: AbstractState) -> Action:
        q = model.all_q(state_batch([obs], [state], device))[0]
        return index_to_action(model.lattice, int(q.argmax()))

    return act


def oracle_policy(task: Task) -> PolicyFn:
    """The task's ground-truth solver as a policy."""
    return lambda obs, state: task.oracle()


def rollout(
    policy: PolicyFn, task: Task, tracker: HistoryTracker, episodes: int, seed: int
) -> EvalResult:
    """Run ``episodes`` episodes from the seeded start states; count successes."""
    successes, steps = 0, 0
    obs = task.reset(seed=seed)
    for ep in range(episodes):
        if ep:
            obs = task.reset()
        state = tracker.reset(obs.hand)
        solved = False
        while True:
            action = policy(obs, state)
            res = task.step(action)
            steps += 1
            state = tracker.step(obs.heightmap, action, res.observation.hand)
            obs = res.observation
            solved = solved or is_success(res)
            if res.terminated or res.truncated:
                break
        successes += solved
    return EvalResult(successes / episodes, steps / episodes, episodes)
