"""Curriculum stage tables, stored as data next to the tasks (paper §4, Table 1)."""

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

    @property
    def side(self) -> int:
        """Positions per side of the square grid."""
        return math.isqrt(self.positions)


def load_stages(name: str) -> tuple[Stage, ...]:
    """The stage table ``curricula/<name>.json``, checked for consistency."""
    text = resources.files("shared.tasks").joinpath("curricula", f"{name}.json").read_text()
    stages = tuple(Stage(**s) for s in json.loads(text)["stages"])
    for s in stages:
        if s.side**2 != s.positions or s.positions * s.orientations * 2 != s.actions:
            raise ValueError(f"curriculum {name} stage {s.stage} is inconsistent: {s}")
    return stages
