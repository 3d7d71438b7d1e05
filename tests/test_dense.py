"""Dense evaluation of every action equals crop-and-batch on the same weights."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from shared.heightmap import HeightmapContract, centred_origin, world_to_pixel
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.dense import DenseDeicticQ, grid_of
from shared.learning.networks import DeicticQNet
from shared.learning.qmodels import DeicticQ, StateBatch

PS = 0.005
IMAGE = HeightmapContract((100, 100), PS, centred_origin((100, 100), PS))


def _models(
    n: int, step_px: int, n_o: int, k: int, crop: int, seed: int, height: float = 0.0, **conv
):  # type: ignore[no-untyped-def]
    torch.manual_seed(seed)
    lat = Lattice.rotated_grid(n, n, step_px * PS, n_o, center=(0.01, -0.02))
    net = DeicticQNet(crop, k, 2, ConvConfig(valid=True, **conv)).double()
    q = DeicticQ(net, lat, IMAGE, crop, height).double()
    return q, DenseDeicticQ(q).double()


def _states(k: int, crop: int, seed: int) -> StateBatch:
    g = torch.Generator().manual_seed(seed)
    img = torch.rand(3, 100, 100, generator=g, dtype=torch.float64) * 0.08
    img[0, :40] = 0.0  # an empty region, and one empty-ish map, for the heuristic
    held = torch.rand(3, crop, crop, generator=g, dtype=torch.float64) * 0.05 if k == 2 else None
    return StateBatch(img, torch.tensor([0.0, 1.0, 0.0], dtype=torch.float64), held)


@pytest.mark.parametrize(
    "n,step,n_o,k,crop",
    [
        pytest.param(29, 3, 16, 1, 26, marks=pytest.mark.slow),
        (5, 21, 2, 1, 26),
        pytest.param(17, 6, 8, 2, 26, marks=pytest.mark.slow),
        (9, 12, 4, 1, 26),
        (7, 9, 3, 2, 17),
    ],
)
def test_dense_equals_crop_and_batch(n: int, step: int, n_o: int, k: int, crop: int) -> None:
    q, dense = _models(n, step, n_o, k, crop, seed=n)
    states = _states(k, crop, seed=n)
    with torch.no_grad():
        ref, got = q.all_q(states), dense.all_q(states)
    assert got.shape == (3, 2 * n_o * n * n)
    rel = ((got - ref).abs() / ref.abs().clamp_min(1e-12)).max().item()
    assert rel <= 1e-5, rel


@pytest.mark.parametrize(
    "n,step,n_o,k,crop,m,sym",
    [
        # m divides the step: thinned to step 1
        pytest.param(15, 3, 8, 1, 26, 3, False, marks=pytest.mark.slow),
        # gcd 2: thinned by 2, dilated by 2
        pytest.param(17, 6, 8, 2, 26, 4, False, marks=pytest.mark.slow),
        (9, 5, 4, 1, 26, 2, True),  # coprime: dilated only; with gripper symmetry
        (7, 9, 3, 2, 17, 4, True),
    ],
)
def test_foveated_dense_equals_crop_and_batch(
    n: int, step: int, n_o: int, k: int, crop: int, m: int, sym: bool
) -> None:
    """A foveated Q' (m times the context at 1/m the resolution) stays exact densely."""
    q, dense = _models(n, step, n_o, k, crop, seed=n + m, fovea=m, symmetric=sym)
    states = _states(k, crop, seed=n)
    with torch.no_grad():
        ref, got = q.all_q(states), dense.all_q(states)
        plain = q.net.all_effectors(
            torch.zeros(1, crop, crop, dtype=torch.float64),
            torch.zeros(1, dtype=torch.float64),
            None if k == 1 else torch.zeros(1, crop, crop, dtype=torch.float64),
            torch.ones(1, crop, crop, dtype=torch.float64),
        )
    assert got.shape == (3, 2 * n_o * n * n) and torch.isfinite(plain).all()
    rel = ((got - ref).abs() / ref.abs().clamp_min(1e-12)).max().item()
    assert rel <= 1e-5, rel


@pytest.mark.parametrize(
    "n,step,n_o,k,sym",
    [
        (6, 6, 4, 1, False),  # the stride divides the step: the first layer runs at stride 2
        (5, 6, 3, 2, True),  # with the held patch and gripper symmetry
        (5, 5, 2, 1, False),  # an odd step: every position, the later layers dilated
    ],
)
def test_a_strided_first_convolution_stays_exact(
    n: int, step: int, n_o: int, k: int, sym: bool
) -> None:
    """ConvConfig.stem_stride on a 2.5 mm heightmap: dense equals crop-and-batch."""
    ps = 0.0025
    grid = HeightmapContract((120, 120), ps, centred_origin((120, 120), ps))
    torch.manual_seed(n + step)
    cfg = ConvConfig(valid=True, stem_stride=2, symmetric=sym)
    net = DeicticQNet(50, k, 2, cfg).double()
    q = DeicticQ(net, Lattice.rotated_grid(n, n, step * ps, n_o), grid, 50).double()
    dense = DenseDeicticQ(q).double()
    g = torch.Generator().manual_seed(step)
    held = torch.rand(2, 50, 50, generator=g, dtype=torch.float64) * 0.05 if k == 2 else None
    states = StateBatch(
        torch.rand(2, 120, 120, generator=g, dtype=torch.float64) * 0.08,
        torch.tensor([0.0, 1.0], dtype=torch.float64),
        held,
    )
    with torch.no_grad():
        ref, got = q.all_q(states), dense.all_q(states)
    assert got.shape == (2, 2 * n_o * n * n)
    rel = ((got - ref).abs() / ref.abs().clamp_min(1e-12)).max().item()
    assert rel <= 1e-5, rel


def test_the_fovea_sees_what_the_patch_does_not() -> None:
    """A height change outside the patch but inside the foveated patch moves Q'."""
    q, dense = _models(5, 10, 2, 1, 26, seed=3, fovea=3)
    states = _states(1, 26, seed=4)
    moved = StateBatch(states.image.clone(), states.hand, None)
    # Pose 0 (orientation 0) at its centre; 20 px to the right is off its 26 px patch
    # and inside its 3 x 26 px foveated patch.
    rc = world_to_pixel(q.lattice.positions[0, :1], IMAGE.origin, PS)[0]
    r, c = (int(v) for v in np.round(rc))
    moved.image[:, r, c + 20] += 0.3  # above every random height: a pooling maximum
    with torch.no_grad():
        pose0 = torch.zeros(3, dtype=torch.long)
        p0, p1 = q.patches(states.image, pose0), q.patches(moved.image, pose0)
        assert torch.equal(p0, p1)
        both = [0, q.lattice.n_poses]  # pick and place at pose 0
        a, b = dense.all_q(states)[:, both], dense.all_q(moved)[:, both]
    assert ((a - b).abs().amax(dim=1) > 0).all()


def test_dense_height_heuristic_matches_crops() -> None:
    q, dense = _models(9, 6, 4, 1, 26, seed=1, height=0.079)
    states = _states(1, 26, seed=2)
    with torch.no_grad():
        m_ref, m_dense = q.action_mask(states), dense.action_mask(states)
        assert m_ref is not None and m_dense is not None
        assert torch.equal(m_ref, m_dense) and not m_ref.all()
        torch.testing.assert_close(dense.all_q(states), q.all_q(states), rtol=1e-9, atol=0)


@pytest.mark.slow
def test_float32_agrees_too() -> None:
    torch.manual_seed(0)
    lat = Lattice.rotated_grid(29, 29, 3 * PS, 16)
    q = DeicticQ(DeicticQNet(26, 1, 2, ConvConfig(valid=True)), lat, IMAGE, 26)
    states = StateBatch(torch.rand(1, 100, 100) * 0.08, torch.zeros(1), None)
    with torch.no_grad():
        ref, got = q.all_q(states), DenseDeicticQ(q).all_q(states)
    assert ref.shape == (1, 26_912)
    np.testing.assert_allclose(got.numpy(), ref.numpy(), rtol=1e-4, atol=1e-6)


def test_what_dense_refuses() -> None:
    lat = Lattice.rotated_grid(5, 5, 3 * PS, 2)
    same = DeicticQ(DeicticQNet(24, 1, 2, ConvConfig()), lat, IMAGE, 24)
    with pytest.raises(ValueError, match="valid"):
        DenseDeicticQ(same)
    with pytest.raises(ValueError, match="sees rows 0-16 of a 24 px side"):
        DeicticQNet(24, 1, 2, ConvConfig(valid=True))
    net = DeicticQNet(26, 1, 2, ConvConfig(valid=True))
    with pytest.raises(ValueError, match="rotated_grid"):
        DenseDeicticQ(DeicticQ(net, Lattice.grid(5, 5, 3 * PS, 2), IMAGE, 26))
    with pytest.raises(ValueError, match="whole number"):
        DenseDeicticQ(DeicticQ(net, Lattice.rotated_grid(5, 5, 2.5 * PS, 2), IMAGE, 26))
    n, step, center = grid_of(lat, PS)
    assert (n, step) == (5, 3) and np.allclose(center, (0.0, 0.0), atol=1e-12)


def test_trainer_runs_dense_through_a_stage_switch(tmp_path: Path) -> None:
    from shared.abstraction import AbstractState
    from shared.learning.checkpoint import load_model
    from shared.learning.qmodels import state_batch
    from workers.config import TrainConfig
    from workers.curriculum import CurriculumConfig
    from workers.train import open_task, play_episode, start, train

    cfg = TrainConfig(
        task="block-align",
        episodes=2,
        out=tmp_path,
        device="cpu",
        progress=False,
        dense=True,
        curriculum=CurriculumConfig(),
        eval_episodes=1,
        eps_start=0.0,
        eps_end=0.0,
    )
    core, log = start(cfg)
    task = open_task(core)
    try:
        assert isinstance(core.dqn.online, DenseDeicticQ)
        play_episode(core, task, 0.0)  # greedy: every action chosen by the dense max
        core.advance(2)
        task.close()
        task = open_task(core)
        online = core.dqn.online
        assert isinstance(online, DenseDeicticQ) and online.lattice.size == 400
        obs = task.reset(seed=3)
        batch = state_batch([obs], [AbstractState(0.0, None)], torch.device("cpu"))
        with torch.no_grad():
            torch.testing.assert_close(
                online.all_q(batch), online.q.all_q(batch), rtol=1e-4, atol=1e-6
            )
    finally:
        task.close()
        log.close()
    res = train(cfg)
    assert res.checkpoint.is_file()
    model, meta = load_model(res.checkpoint)
    assert isinstance(model, DeicticQ) and meta.spec.network.valid
    assert meta.task_options["rotated_lattice"] is True
    assert meta.crop_size == meta.task_options["crop_size"] == 26 == model.crop_size
    DenseDeicticQ(model)  # the saved lattice still admits dense evaluation


def test_taken_q_reads_its_poses_without_building_the_lattices_taps() -> None:
    """Training's taken_q crops only the batch's poses, equal to the lattice-wide taps."""
    q, _ = _models(17, 6, 8, 2, 26, seed=4)
    states = _states(2, 26, seed=5)
    actions = torch.tensor([5, 2 * 17 * 17 * 8 - 1, 1000])
    with torch.no_grad():
        few = q.taken_q(states, actions)
        assert not q._taps  # noqa: SLF001 (what the test is about: no lattice-wide taps)
        poses = actions % q.lattice.n_poses
        small = q.patches(states.image, poses)
        q.taps()  # now the lattice's, as all_q builds them
        torch.testing.assert_close(q.patches(states.image, poses), small, rtol=0, atol=0)
        torch.testing.assert_close(q.taken_q(states, actions), few, rtol=0, atol=0)
