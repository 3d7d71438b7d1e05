"""What every task offers: observations, steps and a ground-truth oracle."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Protocol

from shared.heightmap import Heightmap
from shared.lattice import Action, Lattice
from shared.profiling import Sections

SPLITS = ("train", "test", "pose-train", "pose-test", "final")
"""Generalisation splits every simulated task offers (docs/contracts.md). ``final`` is
sealed: a task config asks for it only with the release key
(``shared.tasks.sim_task.SimTaskConfig.release_key``). Here, away from pybullet, so that
the command line can name them without importing the simulator."""


@dataclass(frozen=True, eq=False)
class Observation:
    """What the agent sees at the start of a step: image I_t and gripper state theta_t."""

    heightmap: Heightmap
    hand: float
    """1.0 when the gripper holds an object, else 0.0."""


@dataclass(frozen=True, eq=False)
class StepResult:
    """The outcome of one move-effect action."""

    observation: Observation
    reward: float
    terminated: bool
    """The task reached a terminal state (no bootstrapping past it)."""
    truncated: bool
    """The episode hit its step limit (bootstrapping continues)."""
    info: dict[str, Any] = field(default_factory=dict)


class Task(Protocol):
    """A move-effect task: reset, step an SE(2) pick/place, solve from ground truth."""

    name: str
    lattice: Lattice
    """The actions a policy for this task scores."""
    crop_size: int
    """Side in pixels of the deictic patch the task is designed for."""
    max_steps: int
    sections: Sections
    """Where a step's time goes (``observe``), when a profiler turned it on."""

    def reset(self, seed: int | None = None) -> Observation: ...

    def step(self, action: Action) -> StepResult: ...

    def oracle(self) -> Action:
        """An optimal next action computed from the true scene state."""
        ...

    def close(self) -> None:
        """Release what the task holds (a physics client, for simulated tasks)."""
        ...


def check_finite_action(action: Action) -> None:
    """Raise ValueError for a NaN or infinite pose."""
    if not all(math.isfinite(v) for v in (action.x, action.y, action.theta)):
        raise ValueError(f"action pose must be finite, got {action}")
