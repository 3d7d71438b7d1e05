"""Greedy rollouts of a policy on a task: the figures ``deictic eval`` prints."""

from __future__ import annotations

from dataclasses import asdict, dataclass

from shared.abstraction import HistoryTracker
from shared.episode import Observer, Policy, run_episode
from shared.tasks.base import Task


@dataclass(frozen=True)
class EvalResult:
    """Greedy performance over a set of episodes."""

    success_rate: float
    mean_steps: float
    """Mean episode length over all episodes, successful or not."""
    episodes: int

    def to_dict(self) -> dict[str, float | int]:
        return asdict(self)


def rollout(
    policy: Policy,
    task: Task,
    tracker: HistoryTracker,
    episodes: int,
    seed: int,
    observers: tuple[Observer, ...] = (),
) -> EvalResult:
    """Run ``episodes`` episodes from the seeded start states; count successes.

    The first episode resets the task with ``seed`` and the others continue its
    stream, so a (task, seed) pair always gives the same start states.
    """
    successes, steps = 0, 0
    for ep in range(episodes):
        summary = run_episode(task, policy, tracker, observers, seed=seed if ep == 0 else None)
        steps += summary.steps
        successes += summary.success
    return EvalResult(successes / episodes, steps / episodes, episodes)
