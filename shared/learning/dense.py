"""Exact dense evaluation of Q' for every action of a rotated-grid lattice.

For a lattice whose positions at orientation theta are a square grid rotated
by theta about a centre (``Lattice.rotated_grid``) with a whole number of
pixels between positions, every crop of that orientation is a window of one
image: the crop, taken at the centre with angle theta, large enough to hold
all of them. So, once per orientation, we sample that rotated image (the same
bilinear taps as the crops) and run the action-patch network as a fully
convolutional network. Pooling, and a strided first convolution
(``ConvConfig.stem_stride``), keep their stride while it divides the lattice
step; after that they run at stride 1 and later layers are dilated instead, so
each output is exactly the patch network on one window. The fully connected
layer becomes a (dilated) convolution over the last feature map, plus a
per-state offset from the abstract state.

Why valid convolutions on a patch they tile. Eq. 2's crop(I, a_m) is centred
on and aligned with a_m, and Q' must see all of it. Padded ("same")
convolutions see a whole patch, but a crop's zero padding is not what the
fully convolutional pass reads there (the neighbouring pixels of the rotated
image), so dense evaluation would be exact only away from window borders.
Valid convolutions read real pixels only, so each dense output equals the
crop-and-batch one; with floor pooling they see every pixel only when each
pool tiles its map exactly. :func:`dense_network` therefore takes the
smallest patch side at least the task's crop that the valid trunk sees whole:
24 px would leave rows and columns 17-23 unseen (24 -> 22 -> 7 -> 5 -> 1, the
seen part 3.5 px off the pose); 26 px gives 26 -> 24 -> 8 -> 6 -> 2, every
pixel seen and the seen region centred on the pose (between pixels 12 and 13,
where shared.geometry puts a 26 px crop's centre). The fully connected layer
then reads a 2 x 2 map, a 2 x 2 convolution with the last dilation here. A
larger crop keeps the exact path and costs only the extra 2 x 2 taps of that
layer; shrinking it to 17 px would narrow the context below the documented
12 cm, and padded layers would give up exactness.

How it is kept fast (profiled with torch.profiler: neither the bilinear reads
nor arithmetic were the limit, but ops with poor CPU kernels): all orientations
are sampled by one float64 ``grid_sample`` (as exact as the crops' taps, one
kernel instead of gather, multiply and sum); the first convolution reads the k
row shifts of the one-channel map as k channels, which oneDNN runs several times
faster than a one-channel k x k convolution; maps stay channels-last; relu
follows each max-pool (they commute) on 9x fewer pixels; stride-1 pooling is
two passes of elementwise maxima; the fully connected layer's stride picks only
the lattice positions, with the per-state offset as its bias for one state.

With gripper symmetry (``ConvConfig.symmetric``) the pass runs twice, on the
rotated images and on their half turns (flipped in both axes, no new
sampling), and the second's output grid is flipped back: still exact.

A foveated patch (``ConvConfig.fovea`` = m) is a window too: of a second rotated
image, sampled at unit spacing from the max-filtered heightmap
(``networks.fovea_source``), m (S - 1) + 1 + step (n - 1) pixels on a side, in
which window (i, j) reads every m-th sample from (step i, step j). The image is
first thinned to every g-th sample, g = gcd(m, step); the fovea trunk then runs
on it as on the patch, with its convolutions and pools dilated by m / g from the
start, and its fully connected columns add a second convolution to the same
output grid.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.geometry import sample_points
from shared.heightmap import HeightmapContract, world_to_pixel
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.networks import covering_size, fovea_source, half_turn
from shared.learning.qmodels import (
    DeicticQ,
    StateBatch,
    both,
    height_keep,
)


def grid_of(lattice: Lattice, pixel_size: float) -> tuple[int, int, tuple[float, float]]:
    """(side, step in pixels, centre) of a square rotated-grid lattice; ValueError otherwise."""
    n = math.isqrt(lattice.n_positions)
    if n * n != lattice.n_positions:
        raise ValueError("dense evaluation needs a square grid of positions")
    pos = lattice.positions
    cx, cy = (float(v) for v in pos[0].mean(axis=0))
    center = (cx, cy)
    step = float(np.linalg.norm(pos[0, 1] - pos[0, 0])) if n > 1 else pixel_size
    step_px = round(step / pixel_size)
    rebuilt = Lattice.rotated_grid(
        n, n, step_px * pixel_size, lattice.n_orientations, center, effectors=lattice.effectors
    )
    if (
        step_px < 1
        or not rebuilt.same_as(lattice, atol=1e-7)
        or not np.allclose(rebuilt.thetas, lattice.thetas)
    ):
        raise ValueError(
            "dense evaluation needs Lattice.rotated_grid positions a whole number of pixels apart"
        )
    return n, step_px, center


def dense_network(cfg: ConvConfig, crop_size: int) -> tuple[ConvConfig, int]:
    """The Q' network shape and patch side a dense run uses, given the task's crop:
    valid convolutions, on the smallest side >= ``crop_size`` they see whole."""
    valid = replace(cfg, valid=True)
    return valid, covering_size(crop_size, valid)


def _conv(z: Tensor, weight: Tensor, bias: Tensor | None, dil: int, stride: int = 1) -> Tensor:
    """A valid convolution of an (N, C, H, W) map, channels-last in and out.

    With one input channel (the rotated heightmaps) oneDNN's direct convolution is
    several times slower than with a few: the k row shifts of the map become k
    channels (every ``stride``-th row of each) and the k x k kernel a 1 x k one over
    them, the same sums.
    """
    o, c, k, _ = weight.shape
    step: int | tuple[int, int] = stride
    if c == 1 and dil == 1 and k > 1:
        rows = (z.shape[2] - k) // stride + 1
        span = stride * (rows - 1) + 1
        z = torch.stack([z[:, 0, i : i + span : stride] for i in range(k)], dim=-1)
        z = z.permute(0, 3, 1, 2)
        weight = weight.permute(0, 2, 1, 3)  # (O, k rows as channels, 1, k)
        step = (1, stride)
    cl = torch.channels_last
    return F.conv2d(
        z.contiguous(memory_format=cl),
        weight.contiguous(memory_format=cl),
        bias,
        stride=step,
        dilation=dil,
    )


def _side(value: int | tuple[int, ...]) -> int:
    """A square kernel's or stride's side, however torch holds it (int or tuple)."""
    return int(value) if isinstance(value, int) else int(value[0])


def _sliding_max(z: Tensor, k: int, dil: int) -> Tensor:
    """Stride-1 max-pooling of window k and dilation dil, one axis after the other."""
    for dim in (2, 3):
        n = z.shape[dim] - dil * (k - 1)
        out = z.narrow(dim, 0, n)
        for i in range(1, k):
            out = torch.maximum(out, z.narrow(dim, i * dil, n))
        z = out
    return z


class DenseDeicticQ(nn.Module):
    """A :class:`DeicticQ` whose ``all_q`` runs convolutionally over rotated images."""

    def __init__(self, q: DeicticQ) -> None:
        super().__init__()
        if not q.net.cfg.valid:
            raise ValueError("dense evaluation needs ConvConfig(valid=True)")
        self.q = q
        self.lattice = q.lattice
        self.image = q.image
        self.crop_size = q.crop_size
        n, step, center = grid_of(q.lattice, q.image.pixel_size)
        self.side, self.step = n, step
        self.big = q.crop_size + step * (n - 1)
        rc = world_to_pixel(np.asarray([center]), q.image.origin, q.image.pixel_size)
        self._centers = np.repeat(rc, q.lattice.n_orientations, axis=0)
        self._grids = {False: self._sampling_grid(self.big)}
        """grid_sample grids of the patch (False) and the foveated patch (True) windows."""
        self._plan, self._real, self._dil = self._layer_plan(q.net.trunk, step, 1)
        self.fovea = q.fovea
        if self.fovea:
            m = self.fovea
            self.big_f = m * (q.crop_size - 1) + 1 + step * (n - 1)
            self._thin = math.gcd(m, step)
            self._grids[True] = self._sampling_grid(self.big_f)
            trunk = q.net.fovea_trunk
            assert trunk is not None
            self._fplan, self._freal, self._fdil = self._layer_plan(
                trunk, step // self._thin, m // self._thin
            )

    def _sampling_grid(self, side: int) -> Tensor:
        """The crops' own sample points (shared.geometry) of a ``side`` window about the
        grid's centre, as a grid_sample grid per orientation. Kept in float64 and
        out of the module's buffers so that .float() cannot round it: float32 coordinates
        would move samples by up to 1e-5 px."""
        pts = sample_points(self._centers, self.lattice.thetas, side)  # (O, L, L, (row, col))
        h, w = (max(s - 1, 1) for s in self.image.shape)
        xy = np.stack([pts[..., 1] * (2 / w) - 1, pts[..., 0] * (2 / h) - 1], axis=-1)
        return torch.from_numpy(xy.reshape(-1, side, side, 2))

    @staticmethod
    def applies(q: DeicticQ) -> bool:
        """Whether dense evaluation of ``q`` is exact: valid convolutions on a rotated grid."""
        if not q.net.cfg.valid:
            return False
        try:
            grid_of(q.lattice, q.image.pixel_size)
        except ValueError:
            return False
        return True

    @property
    def net(self) -> nn.Module:
        return self.q.net

    @staticmethod
    def _layer_plan(
        trunk: nn.Sequential, step: int, dil: int
    ) -> tuple[list[tuple[str, nn.Module, int, int, int]], int, int]:
        """(kind, module, kernel, stride, dilation) for each layer of ``trunk``, run densely
        over windows ``step`` px apart whose samples lie ``dil`` px apart; with the
        resolution (real) and dilation the last layer leaves."""
        plan: list[tuple[str, nn.Module, int, int, int]] = []
        real = 1
        for m in trunk:
            if isinstance(m, nn.Conv2d):
                s = _side(m.stride)
                if s == 1 or (dil == 1 and step % (real * s) == 0):
                    plan.append(("conv", m, 0, s, dil))
                    real *= s
                else:  # every position, the later layers dilated to skip between windows
                    plan.append(("conv", m, 0, 1, dil))
                    dil *= s
            elif isinstance(m, nn.ReLU):
                plan.append(("relu", m, 0, 1, 1))
            elif isinstance(m, nn.MaxPool2d):
                k = _side(m.kernel_size)
                if dil == 1 and step % (real * k) == 0:
                    plan.append(("pool", m, k, k, 1))
                    real *= k
                else:
                    plan.append(("pool", m, k, 1, dil))
                    dil *= k
        return plan, real, dil

    def rotated_images(self, image: Tensor, fovea: bool = False) -> Tensor:
        """(B, O, L, L): for each orientation, the big crop holding all its windows (with
        ``fovea``, of the foveated patches, from the max-filtered heights).

        One bilinear grid_sample for every orientation, zero outside the image, with
        the same sample points and taps as the crops (shared.geometry), in float64.
        grid_sample's CPU kernel shares its threads out by batch row, so one state's
        orientations are rows of their own; a batch of states is a row per state,
        its grid a view of the one grid (rows per orientation would copy it b times).
        """
        side = self.big_f if fovea else self.big
        grid = self._grids[fovea]
        if grid.device != image.device:
            grid = self._grids[fovea] = grid.to(image.device)
        if fovea:
            image = fovea_source(image, self.fovea)
        b, o_n = image.shape[0], self.lattice.n_orientations
        source = image.unsqueeze(1).double()
        if b == 1:
            source = source.expand(o_n, -1, -1, -1)
        else:
            grid = grid.reshape(1, -1, side, 2).expand(b, -1, -1, -1)
        x = F.grid_sample(source, grid, mode="bilinear", padding_mode="zeros", align_corners=True)
        return x.to(image.dtype).reshape(b, o_n, side, side)

    def all_q(self, states: StateBatch) -> Tensor:
        b, o_n, n = states.image.shape[0], self.lattice.n_orientations, self.side
        x = self.rotated_images(states.image).reshape(b * o_n, 1, self.big, self.big)
        mask = self._mask(x, b, states.hand)
        xf = None
        if self.fovea:
            t = self._thin
            xf = self.rotated_images(states.image, fovea=True)[..., ::t, ::t]
            xf = xf.reshape(b * o_n, 1, *xf.shape[-2:])
        q = self._window_q(x, xf, states.hand, states.held, b)
        if self.q.net.cfg.symmetric:
            # Gripper symmetry (shared.learning.networks): the half turn of the big crop,
            # centred on the grid's centre (grid_of checks the grid is symmetric about
            # it), is the big crop at theta + pi, and it takes window (i, j) to window
            # (n-1-i, n-1-j) half-turned. So the half-turned patches' Q' are the dense
            # pass on the flipped images, flipped back; the held and foveated patches
            # turn with them (the thinned fovea image spans its windows end to end too).
            held = None if states.held is None else half_turn(states.held)
            turned_f = None if xf is None else half_turn(xf)
            turned = self._window_q(half_turn(x), turned_f, states.hand, held, b)
            q = (q + turned.flip(1, 2)) / 2
        e_n = q.shape[-1]
        # Lattice order: index = e * (O * P) + o * P + p, with p row-major.
        q = q.reshape(b, o_n, n * n, e_n).permute(0, 3, 1, 2).reshape(b, -1)
        return q if mask is None else q.masked_fill(~mask, float("-inf"))

    def _window_q(
        self, x: Tensor, xf: Tensor | None, hand: Tensor, held: Tensor | None, b: int
    ) -> Tensor:
        """(B*O, n, n, E): the plain Q' of every window of (B*O, 1, L, L) rotated images
        (and of the thinned foveated ones)."""
        net = self.q.net
        o_n = self.lattice.n_orientations
        fa = net.action_features
        z = self._trunk_map(x, self._plan)
        # The fully connected layer over each window's C x f x f features, as a conv whose
        # stride picks the lattice positions, plus the per-state offset.
        h = self._fc_map(z, net.fc.weight[:, :fa], self.step // self._real, self._dil)
        if xf is not None:
            zf = self._trunk_map(xf, self._fplan)
            w_f = net.fc.weight[:, fa : fa + net.fovea_features]
            h = h + self._fc_map(zf, w_f, self.step // self._thin // self._freal, self._fdil)
        state = net.state_features(hand, held)
        w_state = net.fc.weight[:, fa + net.fovea_features :]
        offset = state @ w_state.T + net.fc.bias  # (B, hidden)
        h = (h.reshape(b, o_n, *h.shape[1:]) + offset[:, None, :, None, None]).flatten(0, 1)
        # (B*O, n, n, hidden) @ (hidden, E): channels-last h makes this one matmul.
        h = h.contiguous(memory_format=torch.channels_last)
        return torch.relu(h).permute(0, 2, 3, 1) @ net.out.weight.T + net.out.bias

    def _trunk_map(self, x: Tensor, plan: list[tuple[str, nn.Module, int, int, int]]) -> Tensor:
        """A trunk run densely over (N, 1, L, L) images by ``plan`` (:meth:`_layer_plan`)."""
        z = x
        scale = self.q.net.cfg.height_scale
        relu_due = False
        for kind, m, k, stride, dil in plan:
            if kind == "conv":
                assert isinstance(m, nn.Conv2d)
                z = _conv(z, m.weight * scale, m.bias, dil, stride)
                scale = 1.0
            elif kind == "relu":
                relu_due = True  # max-pooling commutes with relu: pool first, on fewer pixels
            else:
                z = F.max_pool2d(z, k, stride) if stride > 1 else _sliding_max(z, k, dil)
                if relu_due:
                    z, relu_due = torch.relu(z), False
        if relu_due:
            z = torch.relu(z)
        return z

    def _fc_map(self, z: Tensor, w: Tensor, stride: int, dil: int) -> Tensor:
        """(N, hidden, n, n): the fully connected columns ``w`` over every window's
        C x f x f features of map ``z``, a (dilated) convolution, no bias."""
        n, c = self.side, z.shape[1]
        f = math.isqrt(w.shape[1] // c)
        z = z.contiguous(memory_format=torch.channels_last)
        h = F.conv2d(z, w.reshape(-1, c, f, f), stride=stride, dilation=dil)
        # The windows must span the map end to end, so the half turn maps windows onto windows.
        span = dil * (f - 1) + 1 + stride * (n - 1)
        if h.shape[-2:] != (n, n) or z.shape[-2:] != (span, span):
            raise RuntimeError(f"dense output grid {tuple(h.shape[-2:])} does not cover {n}x{n}")
        return h

    def action_mask(self, states: StateBatch) -> Tensor | None:
        """The height heuristic from window maxima of the rotated images (as exact as crops)."""
        if self.q.min_patch_height <= 0:
            return self.q.hand_keep(states.hand)
        b, o_n = states.image.shape[0], self.lattice.n_orientations
        x = self.rotated_images(states.image).reshape(b * o_n, 1, self.big, self.big)
        return self._mask(x, b, states.hand)

    def _mask(self, rotated: Tensor, b: int, hand: Tensor) -> Tensor | None:
        """Height-heuristic mask from already sampled (B*O, 1, L, L) rotated images, and
        the hand mask."""
        height = None
        if self.q.min_patch_height > 0:
            s, c = self.step, self.crop_size
            peak = rotated[:, 0].unfold(2, c, s).amax(-1).unfold(1, c, s).amax(-1).reshape(b, -1)
            height = height_keep(peak, self.q.min_patch_height, len(self.lattice.effectors))
        return both(height, self.q.hand_keep(hand))

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        return self.q.taken_q(states, actions, offsets)

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        return None

    def on_lattice(self, lattice: Lattice, image: HeightmapContract) -> DenseDeicticQ:
        return DenseDeicticQ(self.q.on_lattice(lattice, image))
