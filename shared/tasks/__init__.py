"""The task registry: names from docs/contracts.md mapped to task factories.

A new task is one new module plus one entry here.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import partial
from types import MappingProxyType

from shared.tasks import grid_disk
from shared.tasks.base import Observation, StepResult, Task


@dataclass(frozen=True)
class TaskSpec:
    """A registered task."""

    name: str
    summary: str
    factory: Callable[..., Task]


class UnknownTaskError(ValueError):
    """Raised for a task name that is not registered."""


TASKS: Mapping[str, TaskSpec] = MappingProxyType(
    {
        f"grid-disk-{n}": TaskSpec(
            f"grid-disk-{n}",
            f"paper §2.2: place one disk beside the other on a {n}x{n} grid",
            partial(grid_disk.make, n),
        )
        for n in (3, 4, 5)
    }
)


def make_task(name: str, **options: object) -> Task:
    """Build the task registered as ``name``; options override its config."""
    spec = TASKS.get(name)
    if spec is None:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    return spec.factory(**options)


__all__ = [
    "TASKS",
    "Observation",
    "StepResult",
    "Task",
    "TaskSpec",
    "UnknownTaskError",
    "make_task",
]
