"""The paper's scaling tools (§4): prioritized replay and the height heuristic."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import quick_run

from shared.abstraction import AbstractState
from shared.heightmap import HeightmapContract
from shared.learning.action_selection import QPolicy
from shared.learning.configs import ConvConfig, DQNConfig
from shared.learning.dqn import DQN
from shared.learning.prioritized import PrioritizedReplay, SumTree
from shared.learning.qmodels import StateBatch, state_batch
from shared.learning.replay import Transitions
from shared.learning.spec import ModelSpec
from shared.tasks.grid_disk import GridDisk, GridDiskConfig, GridState
from workers.train import train

CPU = torch.device("cpu")


def test_sum_tree_sums_and_finds() -> None:
    t = SumTree(5)
    for i, v in enumerate([1.0, 0.0, 3.0, 2.0, 4.0]):
        t.set(i, v)
    assert t.total == 10.0
    assert [t.find(m) for m in (0.0, 0.99, 1.0, 3.99, 4.0, 5.99, 6.0, 9.99)] == [
        0,
        0,
        2,
        2,
        3,
        3,
        4,
        4,
    ]
    with pytest.raises(ValueError):
        t.set(0, -1.0)


def _t(i: int) -> Transitions:
    img = np.full((1, 9, 9), i, np.float32)
    zero = np.zeros(1, np.float32)
    return Transitions(img, zero, None, np.array([i]), zero, img, zero, None, zero)


def test_sampling_follows_priorities_with_is_weights() -> None:
    buf = PrioritizedReplay(8, (9, 9), None, alpha=1.0, beta=1.0, eps=0.0)
    for i in range(4):
        buf.add(_t(i), priority=np.array([i + 1.0]))  # priorities 1, 2, 3, 4
    rng = np.random.default_rng(0)
    counts = np.zeros(4)
    for _ in range(2000):
        s = buf.sample(4, rng)
        np.add.at(counts, s.batch.action, 1)
    np.testing.assert_allclose(counts / counts.sum(), [0.1, 0.2, 0.3, 0.4], atol=0.02)
    s = buf.sample(4, rng)
    # w_i = (N P(i))^-beta, normalised by the batch's largest weight.
    raw = 1.0 / (4 * (s.batch.action + 1) / 10.0)
    np.testing.assert_allclose(s.weight, raw / raw.max(), rtol=1e-5)


def test_new_transitions_get_the_max_priority_and_updates_apply() -> None:
    buf = PrioritizedReplay(4, (9, 9), None, alpha=0.6, beta=0.4, eps=1e-6)
    buf.add(_t(0), priority=np.array([5.0]))
    buf.add(_t(1))  # unseen: the largest priority so far
    rng = np.random.default_rng(1)
    buf.update_priorities(np.array([0]), np.array([0.0]))
    picks = [int(buf.sample(1, rng).batch.action[0]) for _ in range(200)]
    assert sum(picks) > 190  # transition 0 now has priority eps only


def _height_setup(threshold: float) -> tuple[GridDisk, DQN]:
    torch.manual_seed(0)
    env = GridDisk(GridDiskConfig(size=5))
    hm = env.reset(seed=0).heightmap
    image = HeightmapContract.of(hm)
    model = ModelSpec("deictic", env.lattice, image, 9, 1, ConvConfig(), threshold).build()
    return env, DQN(model, DQNConfig(), CPU)


def test_height_heuristic_keeps_only_poses_near_objects() -> None:
    env, dqn = _height_setup(0.01)
    obs = env.set_state(GridState(((0, 0), (4, 4)), False))
    batch = state_batch([obs], [AbstractState(0.0, None)], CPU)
    mask = dqn.online.action_mask(batch)
    assert mask is not None
    keep = mask[0, :25].reshape(5, 5).numpy()
    expected = np.zeros((5, 5), bool)
    expected[:2, :2] = True
    expected[3:, 3:] = True
    np.testing.assert_array_equal(keep, expected)  # 3x3 crops that see a disk
    q = dqn.q_values(batch)[0].numpy()
    assert np.isneginf(q[~mask[0].numpy()]).all() and np.isfinite(q[mask[0].numpy()]).all()
    rng = np.random.default_rng(0)
    explore = QPolicy(dqn.online, CPU, 1.0, rng)
    for _ in range(100):  # exploration stays within the kept actions
        assert mask[0, explore.select(obs, AbstractState(0.0, None)).index]
    empty = env.set_state(GridState((), True))
    assert dqn.online.action_mask(state_batch([empty], [AbstractState(1.0, None)], CPU)).all()  # type: ignore[union-attr]


def test_heuristic_off_and_flat_refuses_it() -> None:
    _, dqn = _height_setup(0.0)
    env = GridDisk(GridDiskConfig(size=5))
    obs = env.reset(seed=1)
    assert dqn.online.action_mask(state_batch([obs], [AbstractState(0.0, None)], CPU)) is None
    with pytest.raises(ValueError, match="height heuristic"):
        ModelSpec(
            "dqn",
            env.lattice,
            HeightmapContract(obs.heightmap.shape, 0.1, (0, 0)),
            9,
            1,
            ConvConfig(),
            0.01,
        ).build()


@pytest.mark.slow
def test_deictic_with_per_heuristic_and_eps_half_learns(tmp_path: Path) -> None:
    res = train(
        quick_run(
            tmp_path,
            "grid-disk-4",
            algo="deictic",
            # 400, not 250: at 250 seed 4 of 0-9 ends at 0.86; at 400 all ten end at 1.00.
            episodes=400,
            seed=0,
            eps_start=0.5,
            min_patch_height=0.01,
            dqn=DQNConfig(prioritized=True, double=True),
        )
    )
    assert res.final_eval.success_rate >= 0.9


@pytest.mark.parametrize("k", [1, 2])
@pytest.mark.slow
def test_value_target_learns_and_v_matches_the_optimal_values(tmp_path: Path, k: int) -> None:
    from workers.core import LearnerCore
    from workers.run_state import load_run_state

    cfg = quick_run(
        tmp_path,
        "grid-disk-3",
        algo="deictic",
        k=k,
        episodes=300,
        seed=3,
        dqn=DQNConfig(value_target=True),
    )
    res = train(cfg)
    assert res.final_eval.success_rate >= 0.9
    value = LearnerCore(cfg, load_run_state(cfg.out)).dqn.value  # as the run ended
    assert value is not None
    held = None if k == 1 else torch.zeros(2, 9, 9)
    v = value.value(torch.tensor([0.0, 1.0]), held).numpy()
    # V*(empty hand) = gamma (pick, then place); V*(holding) = 1. With k = 2 a
    # zero held patch only occurs with an empty hand, so check the empty case there.
    assert abs(v[0] - 0.9) < 0.15
    if k == 1:
        assert abs(v[1] - 1.0) < 0.15


def test_value_target_needs_a_value_net() -> None:
    env = GridDisk(GridDiskConfig(size=3))
    hm = env.reset(seed=0).heightmap
    model = ModelSpec("deictic", env.lattice, HeightmapContract.of(hm), 9, 1, ConvConfig()).build()
    with pytest.raises(ValueError, match="V'"):
        DQN(model, DQNConfig(value_target=True), CPU)


def _hier(eta: float, n_o: int = 4):  # type: ignore[no-untyped-def]
    from shared.lattice import Lattice
    from shared.learning.qmodels import HierarchicalQ

    torch.manual_seed(1)
    lat = Lattice.grid(5, 5, 0.05, n_orientations=n_o)
    image = HeightmapContract((15, 15), 1 / 60, (-7 / 60, 7 / 60))
    model = ModelSpec("deictic", lat, image, 9, 1, ConvConfig(), 0.0, eta).build()
    assert isinstance(model, HierarchicalQ)
    env = GridDisk(GridDiskConfig(size=5))
    obs = [env.reset(seed=s) for s in range(3)]
    batch = state_batch(obs, [AbstractState(float(s % 2), None) for s in range(3)], CPU)
    return model, batch


def test_hierarchy_examines_the_top_eta_positions_over_all_orientations() -> None:
    model, batch = _hier(0.2)
    with torch.no_grad():
        q = model.all_q(batch)
        full = model.q2.all_q(batch)  # Q2' over every action
        q1 = model.q1.all_q(batch)
    lat = model.lattice
    k = model.top_k()
    assert k == 10  # 20% of 25 positions x 2 effectors
    for b in range(3):
        finite = torch.isfinite(q[b])
        assert int(finite.sum()) == k * lat.n_orientations
        torch.testing.assert_close(q[b][finite], full[b][finite])
        chosen = set(q1[b].topk(k).indices.tolist())
        for a in torch.nonzero(finite).flatten().tolist():
            e, rest = divmod(a, lat.n_poses)
            assert e * lat.n_positions + rest % lat.n_positions in chosen


def test_hierarchy_with_eta_one_is_the_full_max() -> None:
    model, batch = _hier(1.0)
    with torch.no_grad():
        torch.testing.assert_close(model.all_q(batch), model.q2.all_q(batch))


def test_q1_is_trained_on_the_same_targets(tmp_path: Path) -> None:
    model, batch = _hier(0.3)
    dqn = DQN(model, DQNConfig(lr=3e-3), CPU)
    img = batch.image.numpy()
    b = Transitions(
        img,
        batch.hand.numpy(),
        None,
        np.array([3, 60, 140]),
        np.ones(3, np.float32),
        img,
        batch.hand.numpy(),
        None,
        np.ones(3, np.float32),
    )
    fixed = torch.tensor([3, 10, 40])  # Fix(a): same effector and position, orientation 0
    with torch.no_grad():
        before = model.q1.taken_q(batch, fixed)
    for _ in range(150):
        dqn.update(b)
    with torch.no_grad():
        after = model.q1.taken_q(batch, fixed)
    assert (after - 1).abs().max() < 0.1 < (before - 1).abs().max()


@pytest.mark.slow
def test_deictic_with_hierarchy_learns(tmp_path: Path) -> None:
    res = train(
        quick_run(tmp_path, "grid-disk-4", algo="deictic", episodes=300, seed=0, hierarchy_eta=0.2)
    )
    assert res.final_eval.success_rate >= 0.9


@pytest.mark.parametrize("kind", ["deictic", "dense", "hier", "dqn"])
def test_hand_mask_allows_picks_empty_and_places_holding(kind: str) -> None:
    from shared.heightmap import HeightmapContract, centred_origin
    from shared.lattice import Lattice
    from shared.learning.dense import DenseDeicticQ

    torch.manual_seed(0)
    ps = 0.01
    image = HeightmapContract((60, 60), ps, centred_origin((60, 60), ps))
    rotated = kind == "dense"
    lat = (Lattice.rotated_grid if rotated else Lattice.grid)(4, 4, 3 * ps, 2)
    algo = "dqn" if kind == "dqn" else "deictic"
    eta = 0.5 if kind == "hier" else 0.0
    crop = 26 if rotated else 24  # valid convolutions see 26 px whole
    model = ModelSpec(algo, lat, image, crop, 1, ConvConfig(valid=rotated), 0.0, eta, True).build()
    if kind == "dense":
        model = DenseDeicticQ(model)  # type: ignore[arg-type]
    g = torch.Generator().manual_seed(3)
    hand = torch.tensor([0.0, 1.0])
    batch = StateBatch(torch.rand(2, 60, 60, generator=g) * 0.05, hand, None)
    n = lat.n_poses
    with torch.no_grad():
        q = model.all_q(batch)
        mask = model.action_mask(batch)
    assert mask is not None
    assert mask[0, :n].all() and not mask[0, n:].any()  # empty hand: picks only
    assert mask[1, n:].all() and not mask[1, :n].any()  # holding: places only
    assert torch.isneginf(q[0, n:]).all() and torch.isneginf(q[1, :n]).all()
    assert torch.isfinite(q[0, :n]).any() and torch.isfinite(q[1, n:]).any()
    off = ModelSpec(algo, lat, image, crop, 1, ConvConfig(valid=rotated), 0.0, eta).build()
    assert off.action_mask(batch) is None
