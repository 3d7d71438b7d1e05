"""Greedy rollouts of a policy on a task: the figures ``deictic eval`` prints.

Evaluation follows docs/evaluation.md: episodes start from one of the seed
streams of :mod:`shared.seeding` (``validation`` while training, ``test`` for
held-out figures), each episode's start state is recorded by its reset seed
and scene hash, and success comes with a Wilson 95% interval.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

from shared.abstraction import HistoryTracker
from shared.episode import Observer, PassiveObserver, Policy, run_episode
from shared.seeding import episode_seed
from shared.stats import wilson
from shared.tasks.base import Observation, Task


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """Wilson score interval of a success rate (95% for z = 1.96): ``shared.stats.wilson``."""
    return wilson(successes, n, z)


@dataclass(frozen=True)
class EpisodeRecord:
    """One evaluation episode, enough to audit and replay it."""

    seed: int | None
    """Reset seed (None: the episode continued the task's stream)."""
    scene_hash: str
    """The task's digest of its start scene ('' for tasks without one)."""
    success: bool
    steps: int
    hits: int = 0
    """Its scored attempts that succeeded (shared.episode.EpisodeSummary.hits)."""
    attempts: int = 1
    """Its scored attempts: 1, or a task's per-attempt count (stack-rect's places)."""


@dataclass(frozen=True)
class EvalResult:
    """Greedy performance over a set of episodes."""

    success_rate: float
    """Solved episodes per episode; for a task scored per attempt (stack-rect), succeeded
    attempts per attempt over all the episodes (shared.episode.attempt_effector)."""
    mean_steps: float
    """Mean episode length over all episodes, successful or not."""
    episodes: int
    ci_low: float = 0.0
    """Lower end of the Wilson 95% interval of ``success_rate``."""
    ci_high: float = 1.0
    """Upper end of that interval."""
    records: tuple[EpisodeRecord, ...] = field(default=(), repr=False)

    def to_dict(self) -> dict[str, float | int]:
        d = asdict(self)
        d.pop("records")
        return d


class _SceneHash(PassiveObserver):
    def __init__(self, task: Task) -> None:
        self.task = task
        self.hash = ""

    def first(self, observation: Observation) -> None:
        self.hash = str(getattr(self.task, "scene_hash", ""))


def rollout(
    policy: Policy,
    task: Task,
    tracker: HistoryTracker,
    episodes: int,
    seed: int,
    stream: str | None = None,
    observers: tuple[Observer, ...] = (),
) -> EvalResult:
    """Run ``episodes`` episodes of ``policy`` on ``task``; count successes.

    With ``stream`` ('train', 'validation' or 'test'), episode i resets with
    :func:`shared.seeding.episode_seed` (``seed``, ``stream``, i). Without it the
    first episode resets with ``seed`` and the others continue the task's stream.
    Either way a (task, seed, stream) triple always gives the same start states.
    """
    if episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {episodes}")
    scene = _SceneHash(task)
    records = []
    for ep in range(episodes):
        if stream is not None:
            reset: int | None = episode_seed(seed, stream, ep)
        else:
            reset = seed if ep == 0 else None
        summary = run_episode(task, policy, tracker, (scene, *observers), seed=reset)
        records.append(
            EpisodeRecord(
                reset, scene.hash, summary.success, summary.steps, summary.hits, summary.attempts
            )
        )
    wins, tries = sum(r.hits for r in records), sum(r.attempts for r in records)
    low, high = wilson_interval(wins, tries)
    steps = sum(r.steps for r in records)
    rate = wins / tries if tries else 0.0
    return EvalResult(rate, steps / episodes, episodes, low, high, tuple(records))
