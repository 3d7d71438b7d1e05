"""The paper's §5.2 cube and block tasks: reward rules, oracles, seeds and pose splits."""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from shared.abstraction import HistoryTracker
from shared.episode import Decision, run_episode
from shared.learning.action_selection import OraclePolicy
from shared.sim.scene import WorkspaceConfig
from shared.tasks import cubes_in_row, stack_cubes, stack_rect
from shared.tasks.cubes_in_row import CubesInRow, CubeTask, CubeTaskConfig, in_row
from shared.tasks.sim_task import SimTask
from shared.tasks.stack_cubes import StackCubes
from shared.tasks.stack_rect import Rect, StackRect, StackRectConfig
from workers.evaluate import rollout

FACTORIES: dict[str, Callable[..., SimTask]] = {
    "cubes-in-row": cubes_in_row.make,
    "stack-3": lambda **o: stack_cubes.make(n_cubes=3, **o),
    "stack-4": lambda **o: stack_cubes.make(n_cubes=4, **o),
    "stack-rect": stack_rect.make,
}


@pytest.fixture
def make() -> Iterator[Callable[..., SimTask]]:
    """Build tasks by name; every one is closed at the end of the test."""
    made: list[SimTask] = []

    def build(name: str, **options: object) -> SimTask:
        made.append(FACTORIES[name](**options))
        return made[-1]

    yield build
    for t in made:
        t.close()


CORNERS = [(-0.2, -0.2), (-0.2, 0.2), (0.2, 0.2), (0.2, -0.2)]


def _put(task: SimTask, body: int, x: float, y: float, z: float, yaw: float = 0.0) -> None:
    c = task.scene.client
    c.resetBasePositionAndOrientation(body, [x, y, z], c.getQuaternionFromEuler([0, 0, yaw]))
    c.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0])


def _settle(task: SimTask) -> None:
    task.scene.settle(task.objects, max_steps=480)


# -- oracles ----------------------------------------------------------------------------


@pytest.mark.parametrize(
    "name,episodes,steps", [("cubes-in-row", 20, 4.0), ("stack-3", 15, 4.0), ("stack-4", 10, 6.0)]
)
def test_cube_oracles_solve(
    make: Callable[..., SimTask], name: str, episodes: int, steps: float
) -> None:
    task = make(name)
    res = rollout(OraclePolicy(task), task, HistoryTracker(1, task.crop_size), episodes, seed=1)
    assert res.success_rate >= 0.95
    assert res.mean_steps <= steps
    assert isinstance(task, CubeTask) and task.feasible


def test_stack_rect_oracle_stacks_with_every_pick_place(make: Callable[..., SimTask]) -> None:
    task = make("stack-rect")
    for seed in range(4):
        task.reset(seed=seed)
        rewards, successes = [], []
        for _ in range(task.max_steps):
            res = task.step(task.oracle())
            rewards.append(res.reward)
            successes.append(res.info["success"])
            assert not res.terminated
        assert res.truncated
        assert rewards == [0.0, 1.0] * 5 and successes == [r > 0 for r in rewards]
        assert len(task.objects) == 3  # five tops were taken away


class EveryOtherPlaceAside:
    """The oracle, but every second place goes to the table's far corner: no stack."""

    def __init__(self, task: SimTask) -> None:
        self.task, self.places = task, 0

    def begin(self, observation: object) -> None:
        self.places = 0

    def select(self, observation: object, state: object) -> Decision:
        a = self.task.oracle()
        if a.effector == "place":
            self.places += 1
            if self.places % 2 == 0:
                a = a._replace(x=0.17, y=0.17)
        return Decision(a)

    def after(self, step: object) -> None:
        return None


def test_stack_rect_is_scored_per_stacking_attempt(make: Callable[..., SimTask]) -> None:
    """Validation, early stop and curriculum count stacks per place on stack-rect: an
    episode that made any stack is not a success of 1 (issue 31.3)."""
    task = make("stack-rect")
    summary = run_episode(
        task, EveryOtherPlaceAside(task), HistoryTracker(1, task.crop_size), seed=3
    )
    assert summary.per_attempt and summary.success
    assert summary.attempts == 5 and summary.hits == summary.reward < 5  # one +1 a stack
    assert summary.score == summary.hits / 5
    res = rollout(EveryOtherPlaceAside(task), task, HistoryTracker(1, task.crop_size), 3, seed=3)
    hits = [r.hits for r in res.records]
    assert [r.attempts for r in res.records] == [5, 5, 5] and all(0 < h < 5 for h in hits)
    assert res.success_rate == sum(hits) / 15  # pooled over the places of all episodes
    assert all(r.success for r in res.records)  # "made a stack" would say 1.0
    cubes = make("stack-3")  # scored per episode: one attempt, solved or not
    summary = run_episode(cubes, OraclePolicy(cubes), HistoryTracker(1, cubes.crop_size), seed=1)
    assert not summary.per_attempt and (summary.hits, summary.attempts) == (1, 1)
    assert summary.score == 1.0


# -- reward rules -----------------------------------------------------------------------


@pytest.mark.parametrize(
    "centres,expected",
    [
        ([(0, 0), (0.045, 0), (0.09, 0)], True),  # along x
        ([(0.1, 0.09), (0.1, 0.0), (0.1, 0.045)], True),  # along y, any order
        ([(0, 0), (0.036, 0.01), (0.095, -0.004)], True),  # slack in spacing and lateral
        ([(0, 0), (0.034, 0), (0.08, 0)], False),  # too close: cubes would overlap
        ([(0, 0), (0.045, 0), (0.115, 0)], False),  # a 3 cm gap
        ([(0, 0), (0.045, 0), (0.09, 0.016)], False),  # off the line
        ([(0, 0), (0.045, 0), (0.045, 0.045)], False),  # an L
    ],
)
def test_in_row(centres: list[tuple[float, float]], expected: bool) -> None:
    assert in_row(np.array(centres, dtype=np.float64), 0.04) is expected


def test_cubes_in_row_reward(make: Callable[..., SimTask]) -> None:
    task = make("cubes-in-row")
    task.reset(seed=0)
    a, b, c = task.objects
    assert task.reward() == (0.0, False)  # spawn keeps cubes 9 cm apart
    for body, x in zip((a, b, c), (-0.05, -0.005, 0.04), strict=True):
        _put(task, body, x, 0.1, 0.02)
    _settle(task)
    assert task.reward() == (1.0, True)
    _put(task, c, 0.06, 0.1, 0.02)  # a 2.5 cm gap
    _settle(task)
    assert task.reward() == (0.0, False)
    _put(task, c, -0.005, 0.1, 0.06)  # stacked, not in the row
    _settle(task)
    assert task.reward() == (0.0, False)


def test_cubes_in_row_fallback_makes_room(make: Callable[..., SimTask]) -> None:
    task = make("cubes-in-row")
    assert isinstance(task, CubesInRow)
    task.reset(seed=3)
    pick = task.make_room()
    assert pick.effector == "pick" and task.cfg.workspace.contains(pick.x, pick.y)
    task.step(pick)
    assert task.held is not None
    place = task.make_room()
    others = [task.xy(b) for b in task.objects if b != task.held]
    assert place.effector == "place"
    assert task.place_clear(np.array([place.x, place.y]), others)


@pytest.mark.parametrize("n", [3, 4])
def test_stack_reward(make: Callable[..., SimTask], n: int) -> None:
    task = make(f"stack-{n}")
    assert isinstance(task, StackCubes) and task.name == f"stack-{n}"
    task.reset(seed=0)
    for body, (x, y) in zip(task.objects, CORNERS, strict=False):
        _put(task, body, x, y, 0.02)  # out of the way of the tower
    for i, body in enumerate(task.objects):
        _put(task, body, 0.003 * i, 0.0, 0.02 + 0.04 * i + 0.001)
        _settle(task)
    assert task.reward() == (1.0, True)
    _put(task, task.objects[-1], -0.2, 0.2, 0.02)  # the top one aside: two towers
    _settle(task)
    assert task.reward() == (0.0, False)
    assert sorted(len(t) for t in task.towers()) == [1, n - 1]


def _rect_task(make: Callable[..., SimTask], *blocks: tuple[float, float, float]) -> StackRect:
    task = make("stack-rect", blocks=blocks)
    assert isinstance(task, StackRect)
    task.reset(seed=0)
    return task


def test_stack_rect_rewards_and_removes_a_balanced_long_block(
    make: Callable[..., SimTask],
) -> None:
    task = _rect_task(make, (0.03, 0.03, 0.03), (0.025, 0.1, 0.025), (0.025, 0.05, 0.025))
    cube, long, short = task.objects
    _put(task, cube, 0.0, 0.0, 0.015)
    _put(task, long, 0.0, 0.0, 0.03 + 0.0125 + 0.001, yaw=0.3)  # 10 cm on a 3 cm cube
    _put(task, short, 0.15, 0.15, 0.0125)
    _settle(task)
    assert task.reward() == (1.0, False)
    assert task.objects == [cube, short]  # the top block was taken away
    assert task.reward() == (0.0, False)
    _put(task, short, 0.0, 0.0, 0.03 + 0.0125 + 0.001, yaw=1.0)
    _settle(task)
    assert task.reward() == (1.0, True)  # fewer than two blocks left


def test_stack_rect_leaning_or_side_by_side_is_not_stacked(make: Callable[..., SimTask]) -> None:
    task = _rect_task(make, (0.03, 0.03, 0.03), (0.025, 0.1, 0.025))
    cube, long = task.objects
    _put(task, cube, 0.0, 0.0, 0.015)
    _put(task, long, 0.0, 0.055, 0.045)  # one end over the cube: it tips onto the table
    _settle(task)
    assert task.scene.tilt(long) > 0.15
    assert task.reward() == (0.0, False) and len(task.objects) == 2
    _put(task, long, 0.05, 0.0, 0.0125)
    _settle(task)
    assert task.reward() == (0.0, False)


def test_rect_overlap() -> None:
    square = Rect(0.0, 0.0, 0.0, 0.01, 0.01)
    assert square.overlaps(Rect(0.015, 0.0, 0.0, 0.01, 0.01))
    assert not square.overlaps(Rect(0.025, 0.0, 0.0, 0.01, 0.01))
    # A diamond whose corner points at the square's corner: the bounding boxes overlap,
    # the shapes do not.
    d = 0.01 + 0.01 * math.sqrt(2) + 0.001
    diamond = Rect(d / math.sqrt(2), d / math.sqrt(2), math.pi / 4, 0.01, 0.01)
    assert not square.overlaps(diamond) and not diamond.overlaps(square)
    long = Rect(0.0, 0.0, math.pi / 2, 0.005, 0.05)  # 10 cm along x
    assert long.overlaps(Rect(0.045, 0.0, 0.0, 0.001, 0.001))


def test_config_checks() -> None:
    with pytest.raises(ValueError, match="short side"):
        StackRectConfig(blocks=((0.09, 0.1, 0.02),) * 2)
    with pytest.raises(ValueError, match="n_cubes"):
        CubesInRow(CubeTaskConfig(n_cubes=1))


# -- scenes ----------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(FACTORIES))
def test_same_seed_same_scene(make: Callable[..., SimTask], name: str) -> None:
    a, b = make(name), make(name)
    np.testing.assert_array_equal(a.reset(seed=7).heightmap.data, b.reset(seed=7).heightmap.data)
    assert a.scene_hash == b.scene_hash and a.initial_poses == b.initial_poses
    a.reset(seed=8)
    assert a.scene_hash != b.scene_hash


def test_spawned_blocks_are_apart_inside_and_graspable(make: Callable[..., SimTask]) -> None:
    task = make("stack-rect")
    assert isinstance(task, StackRect)
    assert task.lattice.size == 51_200  # the paper's 51.2k actions
    half = WorkspaceConfig().size / 2
    for seed in range(3):
        task.reset(seed=seed)
        rects = [task.rect(b) for b in task.objects]
        assert all(np.abs(r.corners).max() < half for r in rects)
        for i, r in enumerate(rects):
            assert not any(r.overlaps(o) for o in rects[i + 1 :])
        assert all(task.graspable(b) for b in task.objects)


@pytest.mark.parametrize("name", list(FACTORIES))
@pytest.mark.parametrize("split", ["pose-train", "pose-test"])
def test_pose_splits_partition_initial_poses(
    make: Callable[..., SimTask], name: str, split: str
) -> None:
    task = make(name, split=split)
    for seed in range(3):
        task.reset(seed=seed)
        assert len(task.initial_poses) == len(task.objects)
        for x, y, yaw in task.initial_poses:
            inside = x < 0 and (yaw % math.pi) < math.pi / 4
            assert inside == (split == "pose-train")
            assert task.cfg.workspace.contains(x, y)
