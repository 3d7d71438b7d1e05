"""Curriculum stage tables, stored as data next to the tasks (paper §4, Table 1).

Each ``curricula/<name>.json`` holds a ``source`` line (the paper's table or
section it follows, or "ours" where the paper gives no table) and a list of
stages. A task exposes its table as ``task.stages`` and takes ``stage=N``
(1-based; its default is the last stage, the full task); the trainer advances
through the table from there (workers/train.py).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from importlib import resources


@dataclass(frozen=True)
class Stage:
    """One curriculum stage: which objects, and the action lattice's resolution."""

    stage: int
    objects: str
    positions: int
    """Lattice positions in total (a square grid)."""
    orientations: int
    """Lattice orientations over [0, pi)."""
    actions: int
    """positions x orientations x 2 effectors."""
    step: float | None = None
    """Metres between neighbouring positions (the paper's step size, cube tasks); None:
    the task spreads the positions over its lattice region."""

    @property
    def side(self) -> int:
        """Positions per side of the square grid."""
        return math.isqrt(self.positions)


def load_stages(name: str) -> tuple[Stage, ...]:
    """The stage table ``curricula/<name>.json``, checked for consistency."""
    text = resources.files("shared.tasks").joinpath("curricula", f"{name}.json").read_text()
    stages = tuple(Stage(**s) for s in json.loads(text)["stages"])
    for i, s in enumerate(stages, 1):
        if (
            s.stage != i
            or s.side**2 != s.positions
            or s.positions * s.orientations * 2 != s.actions
            or (s.step is not None and not s.step > 0)
        ):
            raise ValueError(f"curriculum {name} stage {s.stage} is inconsistent: {s}")
    return stages
