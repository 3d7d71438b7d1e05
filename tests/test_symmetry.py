"""Gripper symmetry (ConvConfig.symmetric): Q' is exactly invariant to a half turn of
its patch, dense evaluation stays exact, and the policy is equivariant to scene turns
by multiples of the orientation step, past pi included."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from test_dense import IMAGE, PS, _states

from shared.geometry import crop
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.networks import DeicticQNet, half_turn
from shared.learning.qmodels import DeicticQ, StateBatch
from shared.learning.spec import ModelSpec


def test_half_turn_is_the_crop_at_theta_plus_pi() -> None:
    img = np.random.default_rng(0).random((40, 40))
    for size in (9, 10):
        p = crop(img, (19.3, 20.5), 0.7, size)
        turned = crop(img, (19.3, 20.5), 0.7 + math.pi, size)
        np.testing.assert_allclose(half_turn(torch.from_numpy(p)).numpy(), turned, atol=1e-6)


@pytest.mark.parametrize("k,crop_size,valid", [(1, 9, False), (2, 10, False), (2, 17, True)])
def test_q_is_invariant_to_the_half_turn(k: int, crop_size: int, valid: bool) -> None:
    torch.manual_seed(k)
    net = DeicticQNet(crop_size, k, 2, ConvConfig(valid=valid, symmetric=True)).double()
    g = torch.Generator().manual_seed(1)
    patch = torch.rand(6, crop_size, crop_size, generator=g, dtype=torch.float64) * 0.08
    held = torch.rand(6, crop_size, crop_size, generator=g, dtype=torch.float64) * 0.05
    held_or_none = held if k == 2 else None
    held_turned = half_turn(held) if k == 2 else None
    hand = torch.tensor([0.0, 1.0] * 3, dtype=torch.float64)
    with torch.no_grad():
        q = net.all_effectors(patch, hand, held_or_none)
        q_turned = net.all_effectors(half_turn(patch), hand, held_turned)
        plain = DeicticQNet(crop_size, k, 2, ConvConfig(valid=valid)).double()
        plain.load_state_dict(net.state_dict())
        q_plain = plain.all_effectors(patch, hand, held_or_none)
    torch.testing.assert_close(q_turned, q, rtol=1e-12, atol=0)
    assert (q - q_plain).abs().max() > 1e-4  # the option changes Q'


@pytest.mark.parametrize(
    "n,step,n_o,k,crop", [(5, 21, 2, 1, 26), (7, 9, 3, 2, 17), (5, 4, 4, 2, 26)]
)
def test_dense_equals_crop_and_batch_with_symmetry(
    n: int, step: int, n_o: int, k: int, crop: int
) -> None:
    torch.manual_seed(n)
    lat = Lattice.rotated_grid(n, n, step * PS, n_o, center=(0.01, -0.02))
    net = DeicticQNet(crop, k, 2, ConvConfig(valid=True, symmetric=True)).double()
    q = DeicticQ(net, lat, IMAGE, crop).double()
    dense = DenseDeicticQ(q).double()
    states = _states(k, crop, seed=n)
    with torch.no_grad():
        ref, got = q.all_q(states), dense.all_q(states)
    rel = ((got - ref).abs() / ref.abs().clamp_min(1e-12)).max().item()
    assert rel <= 1e-5, rel


def _turn_permutation(lat: Lattice, quarter_turns: int) -> tuple[np.ndarray, np.ndarray]:
    """For each pose, the pose it becomes when the scene turns by quarter_turns x 90 deg
    about the lattice centre, and whether its orientation wrapped past pi an odd number
    of times (the new patch is then the old one half-turned)."""
    phi = quarter_turns * math.pi / 2
    c, s = math.cos(phi), math.sin(phi)
    n_o, n_p = lat.n_orientations, lat.n_positions
    target, wrapped = np.empty(n_o * n_p, dtype=np.int64), np.empty(n_o * n_p, dtype=bool)
    for o in range(n_o):
        turned = lat.thetas[o] + phi
        o_new = round((turned % math.pi) / (math.pi / n_o)) % n_o
        assert math.isclose(lat.thetas[o_new], turned % math.pi, abs_tol=1e-9)
        for p in range(n_p):
            x, y = lat.positions[o, p]
            d = np.linalg.norm(lat.positions[o_new] - [c * x - s * y, s * x + c * y], axis=1)
            assert d.min() < 1e-9
            target[o * n_p + p] = o_new * n_p + int(d.argmin())
            wrapped[o * n_p + p] = int(turned // math.pi) % 2 == 1
    return target, wrapped


@pytest.mark.parametrize("n_o,quarter_turns", [(4, 1), (4, 2), (8, 1), (8, 3)])
def test_policy_is_equivariant_to_scene_turns(n_o: int, quarter_turns: int) -> None:
    # A square map turned by 90 deg about its centre, where the lattice is centred: the
    # turn maps the pixel grid onto itself, so bilinear crops turn exactly too.
    lat = Lattice.rotated_grid(5, 5, 6 * PS, n_o)
    g = torch.Generator().manual_seed(n_o)
    image = torch.rand(1, 100, 100, generator=g, dtype=torch.float64) * 0.08
    turned = torch.rot90(image, quarter_turns, dims=(1, 2))  # counter-clockwise in x, y
    hand = torch.zeros(1, dtype=torch.float64)
    target, wrapped = _turn_permutation(lat, quarter_turns)
    target = np.concatenate([target + e * lat.n_poses for e in range(2)])
    wrapped = np.concatenate([wrapped, wrapped])
    assert wrapped.any()
    for symmetric in (True, False):
        torch.manual_seed(0)
        net = DeicticQNet(10, 1, 2, ConvConfig(symmetric=symmetric)).double()
        q = DeicticQ(net, lat, IMAGE, 10).double()
        with torch.no_grad():
            before = q.all_q(StateBatch(image, hand, None))[0].numpy()
            after = q.all_q(StateBatch(turned, hand, None))[0].numpy()
        rel = np.abs(after[target] - before) / np.abs(before).clip(1e-12)
        if symmetric:
            assert rel.max() <= 1e-9, rel.max()
        else:
            assert (rel[~wrapped] <= 1e-9).all()
            assert rel[wrapped].max() > 1e-3  # the plain Q' breaks at the wrap


def test_spec_carries_the_option_and_flat_refuses_it() -> None:
    lat = Lattice.rotated_grid(3, 3, 4 * PS, 2)
    spec = ModelSpec("deictic", lat, IMAGE, 10, 1, ConvConfig(symmetric=True))
    assert ModelSpec.from_dict(spec.to_dict()).network.symmetric
    old = spec.to_dict()
    del old["network"]["symmetric"]  # checkpoints written before the option
    assert not ModelSpec.from_dict(old).network.symmetric
    with pytest.raises(ValueError, match="flat DQN"):
        ModelSpec("dqn", lat, IMAGE, 10, 1, ConvConfig(symmetric=True)).check()
