"""The cell's success check from depth (``--label depth``): its rules on drawn heightmaps,
and on the UR5 twin against the simulator's own ground truth, step by step."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from robot_client.calibration import load_calibration
from robot_client.depth_judge import (
    DepthEpisodes,
    DepthJudgeError,
    cube_in_mug_judge,
    depth_rule,
    label_components,
    tower_judge,
)
from robot_client.loop import CellEnvironment, LoopConfig, StepOutcome, run_loop
from robot_client.sim_backend import SimEpisodes, make_sim_cell
from shared.api import ActionChoice, ActResponse, OutcomeReport
from shared.footprint import held_below, pick_height, place_height
from shared.heightmap import Heightmap
from shared.tasks.sim_task import SimTask

SIM = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"
PX = 0.004
CUBE = 0.04


def table() -> np.ndarray:
    return np.zeros((100, 100), np.float32)


def hm(data: np.ndarray) -> Heightmap:
    return Heightmap(data, PX, (-0.198, -0.198))


def square(d: np.ndarray, row: int, col: int, height: float, side: int = 10) -> None:
    d[row : row + side, col : col + side] = height


def mug(d: np.ndarray, floor: float, rim: float = 0.1, centre: int = 70) -> None:
    yy, xx = np.mgrid[:100, :100]
    r = np.hypot(yy - centre, xx - centre)
    d[r <= 10] = floor
    d[(r > 8) & (r <= 10)] = rim


def test_components_are_8_connected_and_numbered_densely() -> None:
    m = np.zeros((6, 6), bool)
    m[0, 0] = m[1, 1] = True  # touching at a corner: one
    m[4:6, 4:6] = True
    labels, n = label_components(m)
    assert n == 2 and labels[0, 0] == labels[1, 1] != labels[5, 5]
    assert set(np.unique(labels)) == {0, 1, 2}


def test_a_tower_is_solved_only_with_every_cube_and_an_empty_hand() -> None:
    first = table()
    for col in (5, 35, 65):
        square(first, 20, col, CUBE)
    two = table()
    square(two, 20, 5, 2 * CUBE)
    square(two, 20, 65, CUBE)
    three = table()
    square(three, 20, 5, 3 * CUBE - 0.006)  # levels settle a little into each other
    assert not tower_judge(hm(first), 3)(hm(first), False)
    assert not tower_judge(hm(first), 3)(hm(two), False)
    assert tower_judge(hm(first), 3)(hm(three), False)
    assert not tower_judge(hm(first), 3)(hm(three), True)
    with pytest.raises(DepthJudgeError, match="shows 3 objects, not 4 cubes"):
        tower_judge(hm(first), 4)(hm(three), False)


def test_a_cube_is_in_the_mug_only_when_it_stands_inside_it() -> None:
    first = table()
    mug(first, floor=0.009)
    square(first, 10, 10, CUBE)
    inside = table()
    mug(inside, floor=0.009)
    square(inside, 66, 64, 0.009 + CUBE, side=6)  # a third of the mug's inner half
    beside = table()
    mug(beside, floor=0.009)
    square(beside, 40, 10, CUBE)
    leaning = table()  # against the mug's side, outside: one blob with the mug
    mug(leaning, floor=0.009)
    square(leaning, 67, 81, CUBE, side=6)
    gone = table()  # off the table, say: the mug's inside is as it was
    mug(gone, floor=0.009)
    assert cube_in_mug_judge(hm(first))(hm(inside), False)
    assert not cube_in_mug_judge(hm(first))(hm(inside), True)
    assert not cube_in_mug_judge(hm(first))(hm(beside), False)
    assert not cube_in_mug_judge(hm(first))(hm(leaning), False)
    assert not cube_in_mug_judge(hm(first))(hm(gone), False)
    with pytest.raises(DepthJudgeError, match="not a mug and a cube apart"):
        cube_in_mug_judge(hm(gone))(hm(inside), False)


def test_tasks_that_depth_cannot_judge_are_named() -> None:
    with pytest.raises(ValueError, match="stack-3, stack-4, cube-in-mug"):
        depth_rule("block-align")


class OracleServer:
    """Answers what the task's oracle would do, posed on the client's heightmap as the
    policy server poses its answers."""

    def __init__(self, task: SimTask, miss: float = 0.0) -> None:
        """``miss``: metres each place lands off the oracle's, towards the workspace's
        centre line (beside the tower or the mug)."""
        self.task = task
        self.miss = miss
        self.below = 0.0

    def report_outcome(self, outcome: OutcomeReport) -> None:
        pass

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        *,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse:
        a, fp = self.task.oracle(), self.task.footprint
        if a.effector == "pick":
            z = pick_height(hm, a.x, a.y, a.theta, fp)
            self.below = held_below(hm, a.x, a.y, a.theta, z, fp)
        else:
            a = a._replace(y=a.y - np.sign(a.y) * self.miss) if self.miss else a
            z = place_height(hm, a.x, a.y, a.theta, self.below, fp)
        best = ActionChoice(
            action=a.effector, x=a.x, y=a.y, z=z, theta=a.theta, q=0.5, index=0, state_token="t"
        )
        return ActResponse(
            **best.model_dump(exclude={"state_token"}),
            policy_version="0123456789abcdef",
            state_token="t",
            top_k=[best],
        )


class Truth(SimEpisodes):
    """The twin's episodes, keeping the simulator's own verdict of each step."""

    def __init__(self, inner: SimEpisodes) -> None:
        super().__init__(inner.task, inner.gap)
        self.verdicts: list[bool] = []

    def after_step(self, executed: bool, holding: bool = False, look: object = None) -> StepOutcome:
        out = super().after_step(executed)
        self.verdicts.append(out.success)
        return out


@pytest.mark.parametrize("task", ["stack-3", "cube-in-mug"])
@pytest.mark.parametrize("miss", [0.0, 0.07])
def test_on_the_twin_depth_agrees_with_the_simulator_at_every_step(task: str, miss: float) -> None:
    """The oracle's episodes (solved) and ones whose places land 7 cm off (never solved)."""
    cal = load_calibration(SIM)
    cell = make_sim_cell(task, cal)
    try:
        truth = Truth(cell.episodes)
        judge = DepthEpisodes(task, truth)
        server = OracleServer(cell.episodes.task, miss)
        env = CellEnvironment(cell.robot, cell.camera, cal, judge, 6)
        out = run_loop(env, server, LoopConfig(episodes=2, seed=11))
    finally:
        cell.close()
    judged = [s.reward > 0 for s in out.steps]
    assert judged == truth.verdicts
    assert [e.success for e in out.episodes] == [not miss, not miss]
    assert len(judged) > 2  # unsolved steps were judged too


def test_a_scene_the_rule_cannot_judge_stops_the_run_before_its_first_step() -> None:
    """stack-4's rule on a stack-3 table: the episode's first look raises, at reset."""
    cal = load_calibration(SIM)
    cell = make_sim_cell("stack-3", cal)
    try:
        judge = DepthEpisodes("stack-4", cell.episodes)
        env = CellEnvironment(cell.robot, cell.camera, cal, judge, 6)
        with pytest.raises(DepthJudgeError, match="shows 3 objects, not 4 cubes"):
            env.reset(seed=3)
    finally:
        cell.close()
    assert judge.judge is None
