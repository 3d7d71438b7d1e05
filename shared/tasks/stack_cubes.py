"""stack-3 and stack-4 (paper §5.2, Figure 5b): stack all the cubes into one tower.

"The same as three-in-a-row except that the agent now received +1 reward for
stacking the three cubes": the scene and lattice are cubes-in-row's
(:class:`~shared.tasks.cubes_in_row.CubeTask`, cubes at yaw 0, one jaw
orientation, 1 cm step) with ``n_cubes`` cubes.

The episode succeeds (+1, ends) when, after a step, nothing is held and the n
cubes form one level tower: sorted by height, cube i (from 0) has its centre
within 8 mm of (i + 1/2) s above the table (s the cube side), each centre is
within s / 2 of the centre of the cube below in x and y, and none tilts by
0.2 rad or more. Episodes are cut at 10 steps; a tower of n cubes takes
n - 1 pick/place pairs, so stack-4 needs 6 of them.

The oracle keeps the tallest tower (ties: the one on the largest base, then the
first spawned) and moves the top of another tower onto it: the largest such top
(ties: the nearest), so that cuboids of differing sizes (``objects="unseen"``,
``size_jitter``: shared.tasks.families, docs/robustness.md) stack narrowing
upwards. Every scene is feasible: spawn leaves each cube graspable and a tower
grows in place. With cuboids of differing sizes, "s" above is each pair's mean
height, and "within s / 2" is within half the narrowest side of the pair.
"""

from __future__ import annotations

import numpy as np

from shared.lattice import Action
from shared.tasks.cubes_in_row import LEVEL_TILT, CubeTask, CubeTaskConfig

LEVEL_Z = 0.008
"""Metres a cube's centre may sit off its level's height in a tower."""


class StackCubes(CubeTask):
    """``n_cubes`` cubes to be stacked into one tower."""

    name = "stack-cubes"

    def __init__(self, cfg: CubeTaskConfig | None = None) -> None:
        cfg = cfg or CubeTaskConfig()
        self.name = f"stack-{cfg.n_cubes}"
        super().__init__(cfg)

    def towers(self) -> list[list[int]]:
        """Cubes not held, grouped into towers from the table up (a lone cube is a tower)."""
        size = self.sizes
        free = [b for b in self.objects if b != self.held]
        # Stacked on b, a cube's centre is their mean height above b's, inside both footprints.
        lift = {(a, b): (size[a][2] + size[b][2]) / 2 for a in free for b in free}
        inset = {(a, b): min(*size[a][:2], *size[b][:2]) / 2 for a in free for b in free}
        pos = {b: self.scene.pose(b)[0] for b in free}
        out: list[list[int]] = []
        for base in free:
            if not self.on_table(base):
                continue
            tower = [base]
            while True:
                top = pos[tower[-1]]
                above = [
                    b
                    for b in free
                    if b not in tower
                    and abs(pos[b][2] - top[2] - lift[b, tower[-1]]) < LEVEL_Z
                    and np.abs(pos[b][:2] - top[:2]).max() < inset[b, tower[-1]]
                    and self.scene.tilt(b) < LEVEL_TILT
                ]
                if not above:
                    break
                tower.append(above[0])
            out.append(tower)
        return out

    def reward(self) -> tuple[float, bool]:
        if self.held is None and any(len(t) == len(self.objects) for t in self.towers()):
            return 1.0, True
        return 0.0, False

    def oracle(self) -> Action:
        if self.held in self.distractors:
            return self.put_down()
        towers = self.towers()
        if not towers:  # everything tipped over or held: put down what is held
            return Action("place" if self.held is not None else "pick", 0.0, 0.0, 0.0)
        area = {b: self.sizes[b][0] * self.sizes[b][1] for b in self.objects}
        main = max(towers, key=lambda t: (len(t), area[t[0]]))  # max keeps the first of equals
        top = self.xy(main[-1])
        if self.held is not None:
            return Action("place", float(top[0]), float(top[1]), 0.0)
        rest = [t[-1] for t in towers if t is not main]
        if not rest:  # a cube lies off every tower (tipped): pick it from where it is
            rest = [b for b in self.objects if not any(b in t for t in towers)]
        body = min(rest, key=lambda b: (-area[b], float(np.linalg.norm(self.xy(b) - top))))
        return self.pick_action(body)


def make(**options: object) -> StackCubes:
    """stack-n with :class:`CubeTaskConfig` overrides (``n_cubes=4`` for stack-4)."""
    return StackCubes(CubeTaskConfig(**options))  # type: ignore[arg-type]
