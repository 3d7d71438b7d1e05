"""grid-disk dynamics, reward, episode limits and oracle (paper §2.2)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shared.lattice import Action, index_to_action
from shared.tasks import TASKS, UnknownTaskError, make_task
from shared.tasks.grid_disk import GridDisk, GridDiskConfig, GridState, all_states, disk_stamp


def act(env: GridDisk, effector: str, cell: tuple[int, int]) -> Action:
    half = (env.cfg.size - 1) / 2
    return Action(
        effector, (cell[1] - half) * env.cfg.cell_size, (half - cell[0]) * env.cfg.cell_size, 0.0
    )


def test_registered_names() -> None:
    assert {"grid-disk-3", "grid-disk-4", "grid-disk-5"} <= set(TASKS)
    with pytest.raises(UnknownTaskError, match="known tasks"):
        make_task("grid-disk-7")


@pytest.mark.parametrize("n", [3, 4, 5])
def test_reset_two_distinct_disks_and_reproducible(n: int) -> None:
    env = make_task(f"grid-disk-{n}")
    assert isinstance(env, GridDisk)
    assert env.lattice.size == 2 * n * n
    o1 = env.reset(seed=7)
    s1 = env.state
    assert len(set(s1.disks)) == 2 and not s1.holding and o1.hand == 0.0
    assert o1.heightmap.shape == (3 * n, 3 * n)
    stamp = disk_stamp(3).sum() * env.cfg.disk_height
    assert math.isclose(float(o1.heightmap.data.sum()), 2 * stamp, rel_tol=1e-5)
    o2 = env.reset(seed=7)
    assert env.state == s1
    np.testing.assert_array_equal(o1.heightmap.data, o2.heightmap.data)


def test_lattice_positions_are_cell_centres_in_the_heightmap() -> None:
    env = GridDisk(GridDiskConfig(size=4))
    obs = env.set_state(GridState(((1, 2), (3, 0)), False))
    hm = obs.heightmap
    for p in range(env.lattice.n_positions):
        a = index_to_action(env.lattice, p)
        r = round((hm.origin[1] - a.y) / hm.pixel_size)
        c = round((a.x - hm.origin[0]) / hm.pixel_size)
        occupied = env.cell_of(a) in env.state.disks
        assert (hm.data[r, c] > 0) == occupied


def test_pick_and_place_rules() -> None:
    env = GridDisk(GridDiskConfig(size=5))
    env.set_state(GridState(((0, 0), (4, 4)), False))
    r = env.step(act(env, "pick", (2, 2)))  # empty cell: nothing happens
    assert env.state == GridState(((0, 0), (4, 4)), False) and r.reward == 0
    r = env.step(act(env, "place", (2, 2)))  # empty hand: nothing happens
    assert env.state == GridState(((0, 0), (4, 4)), False)
    r = env.step(act(env, "pick", (0, 0)))
    assert env.state == GridState(((4, 4),), True) and r.observation.hand == 1.0
    r = env.step(act(env, "pick", (4, 4)))  # full hand: nothing happens
    assert env.state == GridState(((4, 4),), True)
    r = env.step(act(env, "place", (4, 4)))  # occupied: nothing happens
    assert env.state == GridState(((4, 4),), True)
    r = env.step(act(env, "place", (3, 4)))  # vertical neighbour: no reward by default
    assert r.reward == 0 and not r.terminated and env.state == GridState(((3, 4), (4, 4)), False)
    env.step(act(env, "pick", (3, 4)))
    r = env.step(act(env, "place", (4, 3)))  # horizontal neighbour
    assert r.reward == 1.0 and r.terminated and r.info["success"]


def test_vertical_option() -> None:
    env = GridDisk(GridDiskConfig(size=3, vertical=True))
    env.set_state(GridState(((1, 1),), True))
    r = env.step(act(env, "place", (0, 1)))
    assert r.reward == 1.0 and r.terminated


def test_ten_step_limit_truncates() -> None:
    env = GridDisk(GridDiskConfig(size=3))
    env.set_state(GridState(((0, 0), (2, 2)), False))
    for t in range(1, 11):
        r = env.step(act(env, "place", (1, 1)))
        assert r.truncated == (t == 10) and not r.terminated


def test_bad_actions() -> None:
    env = make_task("grid-disk-3")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="finite"):
        env.step(Action("pick", math.nan, 0.0, 0.0))
    before = env.state
    r = env.step(Action("pick", 5.0, 0.0, 0.0))
    assert r.info["invalid_action"] and env.state == before


@pytest.mark.parametrize(
    "cfg", [GridDiskConfig(size=n) for n in (3, 4, 5)] + [GridDiskConfig(size=3, vertical=True)]
)
def test_oracle_solves_every_state_in_at_most_two_steps(cfg: GridDiskConfig) -> None:
    env = GridDisk(cfg)
    for s in all_states(cfg):
        env.set_state(s)
        for _ in range(2):
            r = env.step(env.oracle())
            if r.terminated:
                break
        assert r.reward == 1.0, s
