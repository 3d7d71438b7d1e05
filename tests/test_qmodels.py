"""Q-networks: batched evaluation of every action, pose invariance, retargeting."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.abstraction import AbstractState, action_patches
from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.networks import FlatDuelingQNet
from shared.learning.qmodels import (
    ContractError,
    DeicticQ,
    FlatQ,
    retarget,
    state_batch,
)
from shared.learning.spec import ModelSpec
from shared.tasks.grid_disk import GridDisk, GridDiskConfig, GridState

CPU = torch.device("cpu")


def _setup(k: int, size: int = 4) -> tuple[GridDisk, DeicticQ, list, list]:
    torch.manual_seed(0)
    env = GridDisk(GridDiskConfig(size=size))
    hm = env.reset(seed=0).heightmap
    image = HeightmapContract.of(hm)
    model = ModelSpec("deictic", env.lattice, image, env.crop_size, k, ConvConfig()).build()
    assert isinstance(model, DeicticQ)
    obs, states = [], []
    rng = np.random.default_rng(0)
    for seed in range(3):
        o = env.reset(seed=seed)
        held = rng.random((9, 9)).astype(np.float32) * 0.05 if k == 2 else None
        obs.append(o)
        states.append(AbstractState(float(seed % 2), held))
    return env, model, obs, states


@pytest.mark.parametrize("k", [1, 2])
def test_batched_all_actions_equal_one_by_one(k: int) -> None:
    env, model, obs, states = _setup(k)
    batch = state_batch(obs, states, CPU)
    with torch.no_grad():
        q_all = model.all_q(batch)
        assert q_all.shape == (3, env.lattice.size)
        for a in range(env.lattice.size):
            acts = torch.full((3,), a)
            torch.testing.assert_close(
                model.taken_q(batch, acts), q_all[:, a], rtol=1e-5, atol=1e-6
            )


def test_torch_patches_equal_numpy_crops() -> None:
    env, model, obs, states = _setup(1)
    batch = state_batch(obs, states, CPU)
    patches = model.patches(batch.image).numpy()
    for i, o in enumerate(obs):
        np.testing.assert_allclose(
            patches[i], action_patches(o.heightmap, env.lattice, 9), atol=1e-7
        )


def test_deictic_q_is_invariant_to_where_the_disks_are() -> None:
    """Moving both disks by one cell moves the Q-map with them (the paper's point)."""
    env, model, _, _ = _setup(1, size=5)
    a = env.set_state(GridState(((1, 1), (1, 2)), True))
    q1 = model.all_q(state_batch([a], [AbstractState(1.0, None)], CPU)).detach().numpy()
    b = env.set_state(GridState(((3, 2), (3, 3)), True))
    q2 = model.all_q(state_batch([b], [AbstractState(1.0, None)], CPU)).detach().numpy()
    qa, qb = q1.reshape(2, 5, 5), q2.reshape(2, 5, 5)
    # Cells whose 3x3 neighbourhood lies inside the grid in both scenes.
    np.testing.assert_allclose(qa[:, 1:3, 1:3], qb[:, 3:5, 2:4][:, :2, :2], atol=1e-6)


def test_flat_dueling_head() -> None:
    net = FlatDuelingQNet((15, 15), 50, ConvConfig())
    x = torch.rand(4, 15, 15)
    q = net(x, torch.zeros(4))
    assert q.shape == (4, 50)
    h = net.fc(torch.cat([net.trunk(x.unsqueeze(1) * net.cfg.height_scale), torch.zeros(4, 1)], 1))
    torch.testing.assert_close(q.mean(1), net.value(h).squeeze(1))


def test_retarget_moves_deictic_but_not_flat_models() -> None:
    env, model, _, _ = _setup(1, size=3)
    big = GridDisk(GridDiskConfig(size=5))
    hm = big.reset(seed=0).heightmap
    image = HeightmapContract.of(hm)
    moved = retarget(model, big.lattice, image)
    assert moved.lattice.size == 50 and moved.net is model.net
    flat = ModelSpec("dqn", env.lattice, model.image, 9, 1, ConvConfig()).build()
    assert isinstance(flat, FlatQ)
    assert retarget(flat, env.lattice, model.image) is flat
    with pytest.raises(ContractError, match="cannot act"):
        retarget(flat, big.lattice, image)
    finer = HeightmapContract(hm.shape, hm.pixel_size / 2, hm.origin)
    with pytest.raises(ContractError, match="never resampled"):
        retarget(model, big.lattice, finer)


def test_flat_baseline_rejects_k2() -> None:
    lat = Lattice.grid(3, 3, 0.05)
    with pytest.raises(ValueError, match="k = 1"):
        ModelSpec(
            "dqn", lat, HeightmapContract((9, 9), 0.01, (0.0, 0.0)), 9, 2, ConvConfig()
        ).build()
