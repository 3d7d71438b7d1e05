"""The task registry: names from docs/contracts.md mapped to task factories.

A new task is one new module plus one entry here. Factories are named as
``module:function`` and imported on first use, so listing the tasks (or using
grid-disk) never imports pybullet.
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from dataclasses import dataclass
from types import MappingProxyType
from typing import Any

from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.tasks.base import Observation, StepResult, Task


@dataclass(frozen=True)
class TaskSpec:
    """A registered task."""

    name: str
    summary: str
    factory: str
    """``module:function`` returning the task; keyword options override its config."""
    defaults: tuple[tuple[str, Any], ...] = ()
    """Options this name fixes (e.g. the grid size)."""
    simulated: bool = False
    """Runs in pybullet (takes ``split``, ``stage`` and other sim options)."""

    def make(self, **options: Any) -> Task:
        module, func = self.factory.split(":")
        return getattr(importlib.import_module(module), func)(**dict(self.defaults), **options)


class TaskConfigError(ValueError):
    """A task name or option that cannot build a task."""


class UnknownTaskError(TaskConfigError):
    """Raised for a task name that is not registered."""


_SPECS = [
    *(
        TaskSpec(
            f"grid-disk-{n}",
            f"paper §2.2: place one disk beside the other on a {n}x{n} grid",
            "shared.tasks.grid_disk:make",
            (("size", n),),
        )
        for n in (3, 4, 5)
    ),
    TaskSpec(
        "block-align",
        "paper §5.1: pick one block, place it in line with the other (Table 1 stages 1-8)",
        "shared.tasks.block_align:make",
        simulated=True,
    ),
    TaskSpec(
        "cubes-in-row",
        "paper §5.2: arrange three cubes at a fixed orientation in a row",
        "shared.tasks.cubes_in_row:make",
        simulated=True,
    ),
    *(
        TaskSpec(
            f"stack-{n}",
            f"paper §5.2: stack {n} cubes",
            "shared.tasks.stack_cubes:make",
            (("n_cubes", n),),
            simulated=True,
        )
        for n in (3, 4)
    ),
    TaskSpec(
        "stack-rect",
        "paper §5.2: stack rectangular blocks (16 orientations); each stack scores, then clears",
        "shared.tasks.stack_rect:make",
        simulated=True,
    ),
    TaskSpec(
        "cube-in-mug",
        "paper §5.2: drop a cube into a mug; test split uses 8 unseen mug shapes",
        "shared.tasks.cube_in_mug:make",
        simulated=True,
    ),
    TaskSpec(
        "peg-in-hole",
        "paper Figure 1: insert a square peg; train with the hole at pose A, test at B",
        "shared.tasks.peg_in_hole:make",
        simulated=True,
    ),
]

TASKS: Mapping[str, TaskSpec] = MappingProxyType({s.name: s for s in _SPECS})


@dataclass(frozen=True, eq=False)
class TaskLayout:
    """What a model for a task is built on, without a simulator: its action lattice,
    patch side, episode length, heightmap grid and curriculum stages."""

    lattice: Lattice
    crop_size: int
    max_steps: int
    heightmap: HeightmapContract
    stages: tuple[Any, ...] | None
    """The task's curriculum stage table, or None for a task without one."""


def task_layout(name: str, **options: object) -> TaskLayout:
    """The layout of task ``name`` with ``options``, without opening a simulator.

    The Zenoh learner builds its model from this: its episodes come from the
    workers, so it needs the lattice, not a scene.
    """
    spec = TASKS.get(name)
    if spec is None:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    try:
        task = spec.make(**options, **({"physics": False} if spec.simulated else {}))
    except (TypeError, ValueError) as err:
        raise TaskConfigError(f"{name}: {err}") from err
    try:
        cfg = getattr(task, "cfg", None)
        if spec.simulated and cfg is not None:
            ws = cfg.workspace
            grid = HeightmapContract(ws.shape, ws.pixel_size, ws.origin)
        else:
            grid = HeightmapContract.of(task.reset(seed=0).heightmap)
        stages = getattr(task, "stages", None)
        return TaskLayout(task.lattice, task.crop_size, task.max_steps, grid, stages)
    finally:
        task.close()


def make_task(name: str, **options: object) -> Task:
    """Build the task registered as ``name``; options override its config."""
    spec = TASKS.get(name)
    if spec is None:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(TASKS)}")
    try:
        return spec.make(**options)
    except (TypeError, ValueError) as err:  # bad option names or values
        raise TaskConfigError(f"{name}: {err}") from err


__all__ = [
    "TASKS",
    "Observation",
    "StepResult",
    "Task",
    "TaskLayout",
    "TaskSpec",
    "UnknownTaskError",
    "make_task",
    "task_layout",
]
