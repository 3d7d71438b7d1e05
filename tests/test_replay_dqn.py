"""Replay buffer and the DQN update."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from shared.heightmap import HeightmapContract
from shared.learning.configs import ConvConfig, DQNConfig
from shared.learning.dqn import DQN, linear_epsilon
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import ModelSpec
from shared.tasks.grid_disk import GridDisk, GridDiskConfig


def _t(i: int, held: bool = False) -> Transitions:
    """One transition, as a column of one row."""
    img = np.full((1, 9, 9), i, np.float32)
    h = np.full((1, 9, 9), i, np.float32) if held else None
    one = np.ones(1, np.float32)
    return Transitions(img, 0 * one, h, np.array([i]), i * one, img + 1, one, h, (i % 2 == 0) * one)


def test_ring_buffer_overwrites_oldest() -> None:
    buf = ReplayBuffer(3, (9, 9), None)
    for i in range(5):
        buf.add(_t(i))
    assert len(buf) == 3
    b = buf.sample(200, np.random.default_rng(0)).batch
    assert set(b.action.tolist()) == {2, 3, 4}
    np.testing.assert_array_equal(b.image[:, 0, 0], b.action.astype(np.float32))
    np.testing.assert_array_equal(b.terminated, (b.action % 2 == 0).astype(np.float32))


def test_k2_buffer_needs_held_patches() -> None:
    buf = ReplayBuffer(4, (9, 9), (9, 9))
    buf.add(_t(1, held=True))
    assert buf.sample(2, np.random.default_rng(0)).batch.held.shape == (2, 9, 9)  # type: ignore[union-attr]
    with pytest.raises(ValueError, match="held"):
        buf.add(_t(1))
    with pytest.raises(ValueError, match="empty"):
        ReplayBuffer(2, (9, 9), None).sample(1, np.random.default_rng(0))


def test_a_half_precision_replay_keeps_heights_to_a_fraction_of_a_pixel() -> None:
    from shared.learning.prioritized import PrioritizedReplay

    rng = np.random.default_rng(0)
    heights = (rng.random((4, 100, 100)) * 0.3).astype(np.float32)  # 0-30 cm
    one = np.ones(4, np.float32)
    patches = heights[:, :26, :26].copy()
    t = Transitions(heights, one, patches, np.arange(4), one, heights[::-1], one, patches, one)
    for buf in (
        ReplayBuffer(8, (100, 100), (26, 26), maps="float16"),
        PrioritizedReplay(8, (100, 100), (26, 26), maps="float16"),
    ):
        buf.add(t, np.ones(4))
        full = ReplayBuffer(8, (100, 100), (26, 26))
        assert buf.row_nbytes < 0.51 * full.row_nbytes  # the maps are all but every byte
        back = buf.gather(np.arange(4))
        for got, want in ((back.image, heights), (back.held, patches)):
            assert got is not None and got.dtype == np.float32
            assert np.abs(got - want).max() <= 2.0**-11 * 0.3  # 0.15 mm against 3 mm pixels
        np.testing.assert_array_equal(back.action, np.arange(4))  # the rest is exact
    with pytest.raises(ValueError, match="maps"):
        ReplayBuffer(2, (9, 9), None, maps="int8")


def test_linear_epsilon() -> None:
    assert linear_epsilon(1.0, 0.1, 0.0) == 1.0
    assert linear_epsilon(1.0, 0.1, 1.0) == pytest.approx(0.1)
    assert linear_epsilon(1.0, 0.1, 0.5) == pytest.approx(0.55)
    assert linear_epsilon(0.5, 0.1, 7.0) == pytest.approx(0.1)


@pytest.mark.parametrize("algo,double", [("deictic", False), ("deictic", True), ("dqn", False)])
def test_updates_fit_a_fixed_batch_and_sync_the_target(algo: str, double: bool) -> None:
    torch.manual_seed(0)
    env = GridDisk(GridDiskConfig(size=3))
    obs = env.reset(seed=0)
    hm = obs.heightmap
    model = ModelSpec(algo, env.lattice, HeightmapContract.of(hm), 9, 1, ConvConfig()).build()
    dqn = DQN(model, DQNConfig(target_update_every=5, double=double, lr=1e-3), torch.device("cpu"))
    img = np.stack([hm.data] * 4)
    batch = Transitions(
        img,
        np.zeros(4, np.float32),
        None,
        np.array([0, 3, 10, 17]),
        np.array([1, 0, 1, 0], np.float32),
        img,
        np.ones(4, np.float32),
        None,
        np.ones(4, np.float32),
    )
    first = dqn.update(batch).loss
    for _ in range(200):
        last = dqn.update(batch).loss
    assert last < first * 0.1
    assert dqn.updates == 201

    def same() -> bool:
        pairs = zip(dqn.online.parameters(), dqn.target.parameters(), strict=True)
        return all(torch.equal(p, q) for p, q in pairs)

    assert not same()  # last copied at update 200
    for _ in range(4):
        dqn.update(batch)
    assert same()  # copied at update 205
    assert not any(q.requires_grad for q in dqn.target.parameters())
    # Terminal targets are the rewards themselves.
    states = dqn._states(batch, nxt=False)
    q = dqn.online.taken_q(states, torch.from_numpy(batch.action)).detach().numpy()
    np.testing.assert_allclose(q, batch.reward, atol=0.05)


@pytest.mark.parametrize("double", [False, True])
def test_targets_skip_the_pass_over_every_action_only_at_terminal_rows(double: bool) -> None:
    """The max over next actions is computed for the rows that bootstrap alone; those
    rows get exactly what the whole batch's pass gives them, terminal rows 0."""
    torch.manual_seed(1)
    env = GridDisk(GridDiskConfig(size=3))
    hms = [env.reset(seed=s).heightmap.data for s in range(5)]
    contract = HeightmapContract.of(env.reset(seed=0).heightmap)
    model = ModelSpec("deictic", env.lattice, contract, 9, 1, ConvConfig()).build()
    dqn = DQN(model, DQNConfig(double=double), torch.device("cpu"))
    img = np.stack(hms).astype(np.float32)
    hand = np.array([0, 1, 0, 1, 1], np.float32)
    s2 = dqn._states(
        Transitions(img, hand, None, np.zeros(5, np.int64), np.zeros(5, np.float32), img,
                    hand, None, np.zeros(5, np.float32)),
        nxt=True,
    )  # fmt: skip
    not_done = torch.tensor([1.0, 0.0, 1.0, 0.0, 1.0])
    with torch.no_grad():
        whole = dqn._max_next(s2)
        live = dqn._max_next_live(s2, not_done)
        none = dqn._max_next_live(s2, torch.zeros(5))
        every = dqn._max_next_live(s2, torch.ones(5))
    torch.testing.assert_close(live, whole * not_done, rtol=1e-6, atol=1e-6)
    assert torch.equal(none, torch.zeros(5)) and torch.equal(every, whole)
