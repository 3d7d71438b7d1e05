"""Abstract actions g_s(a) and abstract states f_k(s)."""

from __future__ import annotations

import numpy as np
import pytest

from shared.abstraction import HistoryTracker, action_patch, action_patches
from shared.geometry import crop
from shared.lattice import index_to_action
from shared.tasks.grid_disk import GridDisk, GridDiskConfig, GridState


def test_action_patches_match_single_crops_in_lattice_order() -> None:
    env = GridDisk(GridDiskConfig(size=4))
    obs = env.set_state(GridState(((0, 1), (2, 3)), False))
    patches = action_patches(obs.heightmap, env.lattice, env.crop_size)
    assert patches.shape == (16, 9, 9)
    for i in range(env.lattice.size):
        a = index_to_action(env.lattice, i)
        np.testing.assert_array_equal(
            patches[i % env.lattice.n_poses], action_patch(obs.heightmap, a, env.crop_size)
        )
    # The patch of cell (0, 1) is the window around pixel (1, 4), padded at the top.
    np.testing.assert_array_equal(patches[1], crop(obs.heightmap.data, (1, 4), 0.0, 9))
    assert patches[1][:3].sum() == 0


def test_k1_keeps_only_the_gripper_state() -> None:
    env = GridDisk(GridDiskConfig(size=3))
    obs = env.set_state(GridState(((0, 0), (2, 2)), False))
    tr = HistoryTracker(1, env.crop_size)
    s = tr.reset(obs.hand)
    assert s.hand == 0.0 and s.held is None
    pick = env.oracle()
    res = env.step(pick)
    s = tr.step(obs.heightmap, pick, res.observation.hand)
    assert s.hand == 1.0 and s.held is None


def test_k2_remembers_the_patch_of_the_successful_pick() -> None:
    env = GridDisk(GridDiskConfig(size=5))
    obs = env.set_state(GridState(((1, 1), (3, 3)), False))
    tr = HistoryTracker(2, env.crop_size)
    s = tr.reset(obs.hand)
    assert s.held is not None and not s.held.any()
    pick = env.oracle()
    expected = action_patch(obs.heightmap, pick, env.crop_size)
    res = env.step(pick)
    s = tr.step(obs.heightmap, pick, res.observation.hand)
    np.testing.assert_array_equal(s.held, expected)
    assert expected.any()
    # A failed pick while holding does not overwrite what is in the hand.
    obs = res.observation
    other = env.oracle()._replace(effector="pick")
    res = env.step(other)
    s = tr.step(obs.heightmap, other, res.observation.hand)
    np.testing.assert_array_equal(s.held, expected)
    # A successful place empties it.
    obs = res.observation
    place = env.oracle()
    res = env.step(place)
    s = tr.step(obs.heightmap, place, res.observation.hand)
    assert s.hand == 0.0 and s.held is not None and not s.held.any()


def test_unsupported_k() -> None:
    with pytest.raises(ValueError):
        HistoryTracker(3, 9)
