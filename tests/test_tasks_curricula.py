"""Curricula for every simulated task, and the off-lattice test condition.

Each stage must be solvable on its own lattice: the ground-truth oracle with every
action snapped to the nearest lattice action (``SimTask.lattice_action``) solves it,
on the plain and on the rotated lattice. Off the lattice (``off_lattice=True``)
objects spawn at continuous poses and the unsnapped oracle still solves the tasks.
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable, Iterator
from importlib import resources

import pytest

from shared.lattice import Action, action_to_index
from shared.tasks import TaskConfigError, make_task
from shared.tasks.curriculum import load_stages
from shared.tasks.sim_task import SimTask

TABLES = {
    "cubes-in-row": "cubes",
    "stack-3": "cubes",
    "stack-4": "cubes",
    "stack-rect": "stack_rect",
    "cube-in-mug": "cube_in_mug",
    "peg-in-hole": "peg_in_hole",
}
"""Each task given a curriculum here, and its table in shared/tasks/curricula/."""
EPISODES = {"stack-rect": 2, "stack-4": 4}
"""Seeded episodes per stage (stack-rect: ten steps, five stacking attempts each)."""
SIM_TASKS = ["block-align", *TABLES]
Build = Callable[..., SimTask]


@pytest.fixture
def build() -> Iterator[Build]:
    """Build simulated tasks by name; every one is closed at the end of the test."""
    made: list[SimTask] = []

    def make(name: str, **options: object) -> SimTask:
        task = make_task(name, **options)
        assert isinstance(task, SimTask)
        made.append(task)
        return task

    yield make
    for t in made:
        t.close()


def _stage_cases() -> list[tuple[str, int, bool]]:
    return [
        (name, s.stage, rotated)
        for name, table in TABLES.items()
        for s in load_stages(table)
        for rotated in (False, True)
    ]


def _oracle_rate(task: SimTask, seeds: range, snap: bool) -> float:
    """Episodes solved (stack-rect: stacking attempts that stacked) by the oracle."""
    solved = tried = 0
    for seed in seeds:
        task.reset(seed=seed)
        for _ in range(task.max_steps):
            action = task.lattice_action(task.oracle()) if snap else task.oracle()
            res = task.step(action)
            if task.name == "stack-rect" and action.effector == "place":
                tried += 1
                solved += res.reward > 0
            if res.terminated:
                break
        if task.name != "stack-rect":
            tried += 1
            solved += bool(res.info["success"])
    return solved / tried


# -- the tables ---------------------------------------------------------------------


@pytest.mark.parametrize("table", sorted(set(TABLES.values())))
def test_tables_are_data_with_a_source(table: str) -> None:
    text = resources.files("shared.tasks").joinpath("curricula", f"{table}.json").read_text()
    data = json.loads(text)
    assert data["source"].startswith(("Platt, Kohler, Gualtieri", "ours"))
    assert len(load_stages(table)) == len(data["stages"])


def test_tables_follow_the_paper_where_it_says_how() -> None:
    cubes = load_stages("cubes")  # §5.2: four stages, 10 cm down to 1 cm, one orientation
    assert [s.step for s in cubes] == [0.1, 0.05, 0.025, 0.01]
    assert all(s.orientations == 1 for s in cubes)
    rect = load_stages("stack_rect")  # §5.2: seven stages to 16 orientations, 51.2k actions
    assert len(rect) == 7 and rect[-1].orientations == 16 and rect[-1].actions == 51_200
    for s in rect[1:]:
        assert s.actions > rect[s.stage - 2].actions  # every stage refines the last


@pytest.mark.parametrize("name", SIM_TASKS)
def test_default_stage_is_the_last_and_stages_are_exposed(build: Build, name: str) -> None:
    task = build(name)
    stages = task.stages  # type: ignore[attr-defined]  # what the trainer advances through
    assert task.stage == stages[-1]  # type: ignore[attr-defined]
    assert task.lattice.size == stages[-1].actions
    with pytest.raises(TaskConfigError):
        make_task(name, stage=len(stages) + 1)
    with pytest.raises(TaskConfigError):
        make_task(name, stage=-1)
    last = make_task(name, stage=0)  # 0 names the last stage, the full task
    try:
        assert last.stage == stages[-1]  # type: ignore[attr-defined]
    finally:
        last.close()


@pytest.mark.parametrize("name", list(TABLES))
def test_each_stage_builds_its_lattice(build: Build, name: str) -> None:
    for s in load_stages(TABLES[name]):
        start = time.perf_counter()
        task = build(name, stage=s.stage)
        assert time.perf_counter() - start < 5.0
        assert task.lattice.size == s.actions
        assert task.lattice.n_orientations == s.orientations
        if s.step is not None:
            assert task.lattice_step == pytest.approx(s.step)


def test_the_nearest_lattice_action_is_quick_on_51k_actions(build: Build) -> None:
    task = build("stack-rect", rotated_lattice=True)
    assert task.lattice.size == 51_200
    start = time.perf_counter()
    for i in range(200):
        a = task.lattice_action(Action("place", 0.001 * i - 0.1, 0.05, 0.01 * i))
    assert (time.perf_counter() - start) / 200 < 0.02
    assert task.lattice_action(a) == a  # a lattice action snaps to itself
    action_to_index(task.lattice, a)


# -- every stage solvable on its own lattice ----------------------------------------------


def _lattice_poses(task: SimTask) -> list[Action]:
    """Actions at the spawned poses that a lattice policy must be able to take."""
    poses = task.initial_poses
    if task.name == "cube-in-mug":  # the mug lies on the cube's grid (module docstring)
        (xc, yc, yaw), (xm, ym, _) = poses
        return [Action("pick", xc, yc, yaw), Action("place", xm, ym, yaw)]
    return [Action("pick", x, y, yaw) for x, y, yaw in poses]


@pytest.mark.parametrize("name,stage,rotated", _stage_cases())
def test_objects_spawn_at_lattice_poses_of_the_stage(
    build: Build, name: str, stage: int, rotated: bool
) -> None:
    task = build(name, stage=stage, rotated_lattice=rotated)
    for seed in range(3):
        task.reset(seed=seed)
        for a in _lattice_poses(task):
            action_to_index(task.lattice, a, tol=1e-6)
            assert task.cfg.workspace.contains(a.x, a.y)


@pytest.mark.parametrize("name,stage,rotated", _stage_cases())
def test_oracle_restricted_to_the_stage_lattice_solves_it(
    build: Build, name: str, stage: int, rotated: bool
) -> None:
    task = build(name, stage=stage, rotated_lattice=rotated)
    assert _oracle_rate(task, range(EPISODES.get(name, 5)), snap=True) >= 0.9


# -- off the lattice ----------------------------------------------------------------


@pytest.mark.parametrize("name", SIM_TASKS)
def test_off_lattice_spawns_off_the_lattice_and_is_seeded(build: Build, name: str) -> None:
    on = build(name)
    off = build(name, off_lattice=True)
    again = build(name, off_lattice=True)
    step, turn = off.lattice_step, math.pi / off.lattice.n_orientations
    for seed in range(3):
        on.reset(seed=seed)
        off.reset(seed=seed)
        again.reset(seed=seed)
        assert off.scene_hash == again.scene_hash != on.scene_hash
        for x, y, yaw in off.initial_poses:
            with pytest.raises(ValueError):
                action_to_index(off.lattice, Action("pick", x, y, yaw), tol=1e-4)
            assert off.cfg.workspace.contains(x, y)
            # Within half a step and half an orientation step of a lattice pose.
            near = off.lattice_action(Action("pick", x, y, yaw))
            assert max(abs(near.x - x), abs(near.y - y)) <= step / 2 + 1e-9
            assert abs((yaw - near.theta + math.pi / 2) % math.pi - math.pi / 2) <= turn / 2 + 1e-9


@pytest.mark.parametrize("name", SIM_TASKS)
def test_off_lattice_oracle_still_solves(build: Build, name: str) -> None:
    task = build(name, off_lattice=True)
    assert _oracle_rate(task, range(EPISODES.get(name, 6)), snap=False) >= 0.8


@pytest.mark.parametrize("split", ["pose-train", "pose-test"])
@pytest.mark.parametrize("name", SIM_TASKS)
def test_off_lattice_poses_keep_their_split(build: Build, name: str, split: str) -> None:
    task = build(name, off_lattice=True, split=split)
    task.reset(seed=1)
    for x, y, yaw in task.initial_poses:
        assert task.accepts_pose(x, y, yaw)


@pytest.mark.parametrize("name", list(TABLES))
def test_off_lattice_on_the_coarsest_stage_stays_on_the_table(build: Build, name: str) -> None:
    """Half a 10 cm step is 5 cm: the moved poses must still pass each task's limits."""
    task = build(name, stage=1, off_lattice=True)
    for seed in range(6):
        task.reset(seed=seed)
        for x, y, _ in task.initial_poses:
            assert task.cfg.workspace.contains(x, y)
    assert _oracle_rate(task, range(EPISODES.get(name, 4)), snap=False) >= 0.8
