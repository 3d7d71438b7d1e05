"""Q' sees the whole patch, centred on the pose (Eq. 2's crop(I, a_m)), in every
network the CLI can build; measured with input gradients over random inputs."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from shared.learning.dense import dense_network
from shared.learning.networks import (
    ConvConfig,
    DeicticQNet,
    FlatDuelingQNet,
    conv_trunk,
    covering_size,
    seen_pixels,
)
from shared.learning.value import ValueNet
from shared.sim.scene import WorkspaceConfig
from shared.tasks.grid_disk import GridDiskConfig
from shared.tasks.sim_task import SimTaskConfig

GRID_DISK_CROP = 3 * GridDiskConfig().cell_px
SIM_CROP = SimTaskConfig().crop_size


def _cli_networks() -> list[tuple[str, ConvConfig, int]]:
    """(name, network, patch side) of every deictic run ``deictic train`` can make: the
    default ConvConfig with the task's crop, or, with --dense, what dense_network picks."""
    out = []
    for task, crop in (("grid-disk", GRID_DISK_CROP), ("sim", SIM_CROP)):
        out.append((f"{task}-padded-{crop}", ConvConfig(), crop))
        cfg, side = dense_network(ConvConfig(), crop)
        out.append((f"{task}-dense-{side}", cfg, side))
        # --fovea M: the foveated patch has the patch's side and its own trunk.
        out.append((f"{task}-dense-{side}-fovea3", replace(cfg, fovea=3), side))
    out.append((f"sim-padded-{SIM_CROP}-fovea2", ConvConfig(fovea=2), SIM_CROP))
    return out


NETWORKS = _cli_networks()


def _influence(fn: Callable[[Tensor], Tensor], shape: tuple[int, ...], seed: int = 0) -> Tensor:
    """(H, W) True where some input pixel moves the output, over 32 random inputs."""
    g = torch.Generator().manual_seed(seed)
    x = (torch.rand(32, *shape, generator=g, dtype=torch.float64) * 0.08).requires_grad_()
    fn(x).sum().backward()
    assert x.grad is not None
    return (x.grad.abs() > 0).any(dim=0)


def _assert_whole_and_centred(seen: Tensor) -> None:
    rows = torch.nonzero(seen.any(dim=1)).flatten().tolist()
    cols = torch.nonzero(seen.any(dim=0)).flatten().tolist()
    h, w = seen.shape
    blind = (~seen).nonzero().tolist()
    assert not blind, f"{len(blind)} of {h * w} pixels never reach Q', e.g. {blind[:4]}"
    # shared.geometry puts a crop's pose at ((size - 1) / 2, (size - 1) / 2).
    assert (rows[0] + rows[-1]) / 2 == (h - 1) / 2 and (cols[0] + cols[-1]) / 2 == (w - 1) / 2


@pytest.mark.parametrize("name,cfg,side", NETWORKS, ids=[n for n, _, _ in NETWORKS])
@pytest.mark.parametrize("k", [1, 2])
def test_q_sees_every_patch_pixel_centred(name: str, cfg: ConvConfig, side: int, k: int) -> None:
    torch.manual_seed(side + k)
    net = DeicticQNet(side, k, 2, cfg).double()
    held = torch.rand(32, side, side, dtype=torch.float64) * 0.05 if k == 2 else None
    hand = torch.zeros(32, dtype=torch.float64)
    fovea = torch.rand(32, side, side, dtype=torch.float64) * 0.08 if cfg.fovea else None
    _assert_whole_and_centred(
        _influence(lambda p: net.all_effectors(p, hand, held, fovea), (side, side))
    )
    if cfg.fovea:
        patch = torch.rand(32, side, side, dtype=torch.float64) * 0.08
        _assert_whole_and_centred(
            _influence(lambda f: net.all_effectors(patch, hand, held, f), (side, side), seed=3)
        )
    if k == 2:
        patch = torch.rand(32, side, side, dtype=torch.float64) * 0.08
        _assert_whole_and_centred(
            _influence(lambda h: net.all_effectors(patch, hand, h, fovea), (side, side), seed=1)
        )
        value = ValueNet(k, side, cfg).double()
        _assert_whole_and_centred(_influence(lambda h: value(hand, h), (side, side), seed=2))


@pytest.mark.parametrize(
    "shape", [(n * GridDiskConfig().cell_px,) * 2 for n in (3, 4, 5)] + [WorkspaceConfig().shape]
)
def test_flat_dqn_sees_the_whole_image(shape: tuple[int, int]) -> None:
    torch.manual_seed(0)
    net = FlatDuelingQNet(shape, 8, ConvConfig()).double()
    hand = torch.zeros(32, dtype=torch.float64)
    _assert_whole_and_centred(_influence(lambda im: net(im, hand), shape))


@pytest.mark.parametrize("side", [9, 17, 18, 24, 26, 27, 35])
@pytest.mark.parametrize("valid", [False, True])
def test_seen_pixels_is_what_gradients_measure(side: int, valid: bool) -> None:
    """The layer arithmetic that refuses blind networks agrees with input gradients,
    including the old dense network (valid on 24 px: rows 0-16, 3.5 px off the pose)."""
    cfg = ConvConfig(valid=valid)
    torch.manual_seed(side)
    trunk = conv_trunk(1, cfg).double()
    if not seen_pixels(side, cfg):
        return
    seen = _influence(lambda p: trunk(p.unsqueeze(1)), (side, side))
    expect = np.zeros((side, side), bool)
    idx = seen_pixels(side, cfg)
    expect[np.ix_(idx, idx)] = True
    np.testing.assert_array_equal(seen.numpy(), expect)
    if valid and side == 24:
        assert idx == list(range(17))


@pytest.mark.parametrize("side", [44, 49, 50, 56])
def test_a_strided_first_convolution_sees_what_the_arithmetic_says(side: int) -> None:
    """ConvConfig.stem_stride: the first convolution at stride 2 with a 4 px kernel."""
    cfg = ConvConfig(valid=True, stem_stride=2)
    torch.manual_seed(side)
    trunk = conv_trunk(1, cfg).double()
    seen = _influence(lambda p: trunk(p.unsqueeze(1)), (side, side))
    expect = np.zeros((side, side), bool)
    idx = seen_pixels(side, cfg)
    expect[np.ix_(idx, idx)] = True
    np.testing.assert_array_equal(seen.numpy(), expect)
    assert (len(idx) == side) == (side == 50)  # 50 -> 24 -> 8 -> 6 -> 2 tiles; the others not
    assert covering_size(44, cfg) == 50


def test_blind_networks_are_refused() -> None:
    with pytest.raises(ValueError, match="sees rows 0-16 of a 24 px side.*26"):
        DeicticQNet(24, 1, 2, ConvConfig(valid=True))
    with pytest.raises(ValueError, match="sees rows 0-97 of a 100 px side"):
        FlatDuelingQNet((100, 100), 4, ConvConfig(valid=True))
    assert isinstance(DeicticQNet(26, 2, 2, ConvConfig(valid=True)).trunk, nn.Sequential)
