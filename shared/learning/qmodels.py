"""Q-functions over the lattice: what the DQN update and every policy call.

A :class:`QModel` maps a batch of states to the Q-values of every lattice
action (``all_q``) or of given actions (``taken_q``). :class:`FlatQ` is the
flat dueling baseline; :class:`DeicticQ` evaluates Q'(f(s), g_s(a)) for all
candidate actions of a state in one batched forward pass (paper §4, "passing
multiple actions as a batch").
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple, Protocol

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn
from torch.nn import functional as F

from shared.abstraction import AbstractState, lattice_taps
from shared.geometry import crop_taps, patch_offsets
from shared.heightmap import HeightmapContract, world_to_pixel
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.networks import DeicticQNet, FlatDuelingQNet, fovea_source
from shared.tasks.base import Observation

ALGOS = ("deictic", "dqn")


class StateBatch(NamedTuple):
    """A batch of abstract states with their images."""

    image: Tensor
    """(B, H, W) heightmaps in metres."""
    hand: Tensor
    """(B,) gripper state theta."""
    held: Tensor | None
    """(B, S, S) held-object patches (k = 2) or None."""


POSE_TAPS_MAX = 4096
"""Up to this many poses per call, :meth:`DeicticQ.patches` builds their taps on the spot
instead of the lattice's (whose cost is paid once, then kept)."""


def sample_crops(
    image: Tensor,
    centers_rc: NDArray[np.floating],
    thetas: NDArray[np.floating],
    size: int,
    spacing: float = 1.0,
    dtype: torch.dtype | None = None,
) -> Tensor:
    """(B, N, S, S): every image of a (B, H, W) batch cropped at every pose, as
    :func:`shared.geometry.crop_taps` describes them, by one bilinear ``grid_sample`` in
    float64, zero outside the image. For the hundreds of poses found at run time
    (refinement), where building taps in numpy cost more than the network that scores
    the crops. The taps' numbers to 1e-9 of a height: the taps snap points within
    ``SNAP`` px of a pixel centre onto it, and here such a point keeps that much of a
    neighbour. ``dtype``: of the crops (default the image's).

    Each pose's sample points are an affine map of the patch's offsets (u, v, 1), so
    the grid_sample grid of every pose is one batched matmul."""
    b, (h, w) = image.shape[0], image.shape[-2:]
    kx, ky = 2 / max(w - 1, 1), 2 / max(h - 1, 1)  # pixels to grid_sample's [-1, 1]
    uv = patch_offsets(size).reshape(-1, 2) * spacing
    basis = torch.from_numpy(np.concatenate([uv, np.ones((len(uv), 1))], axis=1))
    th = np.asarray(thetas, np.float64)
    c, s_ = np.cos(th), np.sin(th)
    rows, cols = np.asarray(centers_rc, np.float64).reshape(-1, 2).T
    # x = kx (col + c u - s v) - 1 and y = ky (row - s u - c v) - 1, per pose.
    affine = np.stack(
        [np.stack([kx * c, -ky * s_], -1), np.stack([-kx * s_, -ky * c], -1),
         np.stack([kx * cols - 1, ky * rows - 1], -1)],
        axis=1,
    )  # fmt: skip
    n = len(th)
    grid = (basis.to(image.device) @ torch.from_numpy(affine).to(image.device)).reshape(
        1, n * size, size, 2
    )
    out = F.grid_sample(
        image.unsqueeze(1).double(), grid.expand(b, -1, -1, -1), "bilinear", "zeros",
        align_corners=True,
    )  # fmt: skip
    return out[:, 0].reshape(b, n, size, size).to(image.dtype if dtype is None else dtype)


def read_taps(image: Tensor, index: Tensor, weight: Tensor, batched: bool = False) -> Tensor:
    """Bilinear reads of a (B, H, W) batch through precomputed taps (shared.geometry).

    ``index``/``weight`` are (..., 4) taps shared by the batch, or, with
    ``batched``, (B, ..., 4) taps of each image's own. The extra zero after each
    flattened image is what out-of-image taps read.
    """
    b = image.shape[0]
    flat = torch.cat([image.reshape(b, -1), image.new_zeros(b, 1)], dim=1)
    idx = index.reshape(b, -1) if batched else index.reshape(1, -1).expand(b, -1)
    shape = index.shape if batched else (b, *index.shape)
    return (flat.gather(1, idx).reshape(shape) * weight).sum(-1)


def height_keep(peak: Tensor, threshold: float, n_effectors: int) -> Tensor:
    """§4's height heuristic from each pose's highest patch point (B, P) -> (B, E * P).

    A state whose every patch is empty keeps all its actions.
    """
    keep = peak > threshold
    keep = keep | ~keep.any(dim=1, keepdim=True)
    return keep.repeat(1, n_effectors)


def hand_keep(hand: Tensor, effectors: Sequence[str], n_poses: int) -> Tensor:
    """Effectors the gripper state allows, (B,) hand -> (B, E * P): a pick only with an
    empty hand, a place only holding; any other effector always. A pick with a full hand
    or a place with an empty one changes nothing, and a greedy policy that rates such a
    no-op highest repeats it for the rest of the episode."""
    holding = hand >= 0.5
    cols = []
    for name in effectors:
        ok = ~holding if name == "pick" else holding if name == "place" else holding | ~holding
        cols.append(ok.unsqueeze(1).expand(-1, n_poses))
    return torch.cat(cols, dim=1)


def both(a: Tensor | None, b: Tensor | None) -> Tensor | None:
    """The intersection of two optional action masks."""
    if a is None:
        return b
    return a if b is None else a & b


class ContractError(ValueError):
    """A lattice or heightmap grid that a model cannot act on."""


class QModel(Protocol):
    """What the DQN update and the policies need from a Q-function."""

    lattice: Lattice

    def all_q(self, states: StateBatch) -> Tensor:
        """(B, lattice.size) Q-values of every action."""
        ...

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        """(B,) Q-values of the given action indices, each at its lattice pose moved by its
        row of ``offsets`` ((B, 3) dx, dy, dtheta: where it was executed) when given."""
        ...

    def action_mask(self, states: StateBatch) -> Tensor | None:
        """(B, n_actions) allowed actions, or None when every action is allowed."""
        ...

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        """(B,) loss of any auxiliary network trained on the same TD targets, or None."""
        ...

    def parameters(self) -> Any: ...

    def state_dict(self) -> dict[str, Any]: ...


class FlatQ(nn.Module):
    """The flat DQN baseline over a fixed lattice."""

    def __init__(
        self, lattice: Lattice, image: HeightmapContract, cfg: ConvConfig, hand_mask: bool = False
    ) -> None:
        super().__init__()
        self.lattice = lattice
        self.image = image
        self.hand_mask = hand_mask
        self.net = FlatDuelingQNet(image.shape, lattice.size, cfg)

    def all_q(self, states: StateBatch) -> Tensor:
        q = self.net(states.image, states.hand)
        mask = self.action_mask(states)
        return q if mask is None else q.masked_fill(~mask, float("-inf"))

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        """The flat head scores lattice indices only: ``offsets`` cannot move them."""
        return self.all_q(states).gather(1, actions.long().unsqueeze(1)).squeeze(1)

    def action_mask(self, states: StateBatch) -> Tensor | None:
        """The hand mask (:func:`hand_keep`) if on; the flat baseline has no patches."""
        if not self.hand_mask:
            return None
        return hand_keep(states.hand, self.lattice.effectors, self.lattice.n_poses)

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        """No auxiliary network to train."""
        return None

    def with_new_head(self, lattice: Lattice) -> FlatQ:
        """The same trunk and value stream with a fresh advantage head for ``lattice``.

        A flat Q-network's outputs are its lattice, so moving to a curriculum's
        next stage keeps what can carry over and starts the advantages anew.
        """
        moved = FlatQ(lattice, self.image, self.net.cfg, self.hand_mask)
        own = {k: v for k, v in self.net.state_dict().items() if not k.startswith("advantage.")}
        moved.net.load_state_dict(own, strict=False)
        return moved.to(next(self.parameters()).device)


class DeicticQ(nn.Module):
    """Q'(f(s), g_s(a)) over a lattice, cropping patches from the state's image.

    The crop taps depend only on the lattice and the heightmap grid, so they
    are computed once, on first use (not saved: the weights of ``net`` are
    lattice-free and can be moved to another lattice or grid with
    :meth:`on_lattice`). Dense evaluation never reads them, and on the stage-8
    lattice they take about 370 MB.
    """

    def __init__(
        self,
        net: DeicticQNet,
        lattice: Lattice,
        image: HeightmapContract,
        crop_size: int,
        min_patch_height: float = 0.0,
        hand_mask: bool = False,
    ) -> None:
        super().__init__()
        self.net = net
        self.lattice = lattice
        self.image = image
        self.crop_size = crop_size
        self.min_patch_height = min_patch_height
        self.hand_mask = hand_mask
        """Allow only the effectors the gripper state makes sense of (:func:`hand_keep`)."""
        self._taps: dict[int, tuple[Tensor, Tensor]] = {}
        """Lattice-wide taps by sample spacing (1: the patch; ``fovea``: its context)."""
        self.fovea = net.cfg.fovea
        """Sample spacing of the foveated patch (networks.ConvConfig.fovea); 0: none."""

    def _apply(self, fn: Any, recurse: bool = True) -> DeicticQ:
        # .to()/.cuda(): built taps would stay behind; rebuild them where the net now is.
        self._taps = {}
        return super()._apply(fn, recurse)

    def taps(self, spacing: int = 1) -> tuple[Tensor, Tensor]:
        """(pixel index, bilinear weight) of every pose's crop with samples ``spacing`` px
        apart, built on first use."""
        if spacing not in self._taps:
            im = self.image
            taps = lattice_taps(
                self.lattice, im.shape, im.pixel_size, im.origin, self.crop_size, spacing
            )
            param = next(self.net.parameters())
            # Weights in the network's precision: a float64 Q' reads float64 taps, as
            # dense evaluation's float64 sampling does (shared.learning.dense).
            self._taps[spacing] = (
                torch.from_numpy(taps.pixel).to(param.device),
                torch.from_numpy(taps.weight).to(param.device, param.dtype),
            )
        return self._taps[spacing]

    def on_lattice(self, lattice: Lattice, image: HeightmapContract) -> DeicticQ:
        """The same Q' network acting over another lattice or heightmap grid."""
        return DeicticQ(
            self.net, lattice, image, self.crop_size, self.min_patch_height, self.hand_mask
        )

    def patches(self, image: Tensor, poses: Tensor | None = None, spacing: int = 1) -> Tensor:
        """Crops of a (B, H, W) batch: all poses (B, P, S, S), or the given (B,) or (B, M)
        poses; with ``spacing`` > 1 the foveated patches (of :func:`fovea_source`).

        A few given poses (a training batch's taken actions) get taps of their own
        (:func:`shared.abstraction.lattice_taps` of those poses), so training never builds the whole
        lattice's (about 370 MB at stage 8); the same numbers either way.
        """
        if spacing > 1:
            image = fovea_source(image, spacing)
        if poses is not None and spacing not in self._taps and poses.numel() <= POSE_TAPS_MAX:
            im, at = self.image, poses.cpu().numpy()
            taps = lattice_taps(
                self.lattice, im.shape, im.pixel_size, im.origin, self.crop_size, spacing, at
            )
            param = next(self.net.parameters())
            index = torch.from_numpy(taps.pixel).to(param.device)
            weight = torch.from_numpy(taps.weight).to(param.device, param.dtype)
            return read_taps(image, index, weight, batched=True)
        index, weight = self.taps(spacing)
        if poses is None:
            return read_taps(image, index, weight)
        return read_taps(image, index[poses], weight[poses], batched=True)

    def patches_at(
        self,
        image: Tensor,
        xy: NDArray[np.floating],
        theta: NDArray[np.floating],
        spacing: int = 1,
        batched: bool = False,
    ) -> Tensor:
        """Crops of a (B, H, W) batch at workspace poses ``xy`` (N, 2), ``theta`` (N,):
        every image at every pose (B, N, S, S), or with ``batched`` (N = B) image b at
        pose b (B, S, S). Many poses of each image are read by :func:`sample_crops`;
        batched ones by taps, so that a lattice pose gives the numbers :meth:`patches`
        gives, bit for bit."""
        if spacing > 1:
            image = fovea_source(image, spacing)
        im = self.image
        centers = world_to_pixel(np.asarray(xy, np.float64), im.origin, im.pixel_size)
        theta = np.asarray(theta, np.float64)
        param = next(self.net.parameters())
        if not batched:  # many poses of a state (refinement): one grid_sample
            # A float64 Q' reads float64 crops, as from taps in its precision.
            dtype = torch.promote_types(image.dtype, param.dtype)
            return sample_crops(image, centers, theta, self.crop_size, spacing, dtype)
        # A training batch's few moved poses: taps, the lattice's own numbers at offset 0.
        taps = crop_taps(centers, theta, self.crop_size, im.shape, spacing)
        index = torch.from_numpy(taps.pixel).to(param.device)
        weight = torch.from_numpy(taps.weight).to(param.device, param.dtype)
        return read_taps(image, index, weight, batched)

    def moved_patches(
        self, image: Tensor, poses: Tensor, offsets: Tensor, spacing: int = 1
    ) -> Tensor:
        """(B, S, S) crops of a (B, H, W) batch, row b at lattice pose ``poses[b]`` moved by
        ``offsets[b]`` (dx, dy, dtheta)."""
        lat = self.lattice
        at = poses.cpu().numpy()
        off = offsets.detach().cpu().numpy().astype(np.float64)
        xy = lat.positions.reshape(-1, 2)[at] + off[:, :2]
        theta = lat.thetas[at // lat.n_positions] + off[:, 2]
        return self.patches_at(image, xy, theta, spacing, batched=True)

    def fovea_patches(self, image: Tensor, poses: Tensor | None = None) -> Tensor | None:
        """The foveated patches of :meth:`patches`' poses, or None without a fovea."""
        return self.patches(image, poses, self.fovea) if self.fovea else None

    def all_q(self, states: StateBatch) -> Tensor:
        b = states.image.shape[0]
        p = self.lattice.n_poses
        patches = self.patches(states.image)
        hand = states.hand.repeat_interleave(p)
        held = None if states.held is None else states.held.repeat_interleave(p, dim=0)
        flat = patches.reshape(b * p, self.crop_size, self.crop_size)
        fov = self.fovea_patches(states.image)
        fovea = None if fov is None else fov.reshape(b * p, self.crop_size, self.crop_size)
        q = self.net.all_effectors(flat, hand, held, fovea)  # (B*P, E)
        # Lattice order is effector-major: index = e * P + pose.
        q = q.reshape(b, p, -1).transpose(1, 2).reshape(b, -1)
        mask = self._mask(patches, states.hand)
        return q if mask is None else q.masked_fill(~mask, float("-inf"))

    def action_mask(self, states: StateBatch) -> Tensor | None:
        """(B, n_actions) True for the actions the height heuristic and the hand mask keep,
        or None if both are off."""
        if self.min_patch_height <= 0 and not self.hand_mask:
            return None
        return self._mask(self.patches(states.image), states.hand)

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        """No auxiliary network to train."""
        return None

    def _mask(self, patches: Tensor, hand: Tensor) -> Tensor | None:
        """§4's heuristic: drop poses whose patch shows nothing above ``min_patch_height``
        (a state whose every patch is empty keeps all its actions); and the hand mask."""
        height = None
        if self.min_patch_height > 0:
            peak = patches.flatten(2).amax(dim=2)  # (B, P)
            height = height_keep(peak, self.min_patch_height, len(self.lattice.effectors))
        return both(height, self.hand_keep(hand))

    def hand_keep(self, hand: Tensor) -> Tensor | None:
        """The hand mask of a (B,) hand batch, or None if off."""
        if not self.hand_mask:
            return None
        return hand_keep(hand, self.lattice.effectors, self.lattice.n_poses)

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        effector, pose = (
            torch.div(actions, self.lattice.n_poses, rounding_mode="floor"),
            (actions % self.lattice.n_poses),
        )
        if offsets is None:
            patch = self.patches(states.image, pose)
            fovea = self.fovea_patches(states.image, pose)
        else:
            patch = self.moved_patches(states.image, pose, offsets)
            fovea = (
                self.moved_patches(states.image, pose, offsets, self.fovea) if self.fovea else None
            )
        return self.net(patch, effector, states.hand, states.held, fovea)


class HierarchicalQ(nn.Module):
    """The Q1'/Q2' value hierarchy (paper §4).

    Q1' scores every position with the orientation fixed (Fix(a): same
    position, theta = the lattice's first orientation); Q2' is then evaluated
    only at the top ``eta`` fraction of (position, effector) pairs, over all
    their orientations. Actions outside that set read -inf, so the DQN's max
    and argmax run over the hierarchy's choice. Q1' trains on the same TD
    targets as Q2' (:meth:`aux_loss`).
    """

    def __init__(self, q2: DeicticQ, q1_net: DeicticQNet, eta: float) -> None:
        super().__init__()
        if not 0 < eta <= 1:
            raise ValueError(f"eta must be in (0, 1], got {eta}")
        lat = q2.lattice
        if not np.allclose(lat.positions, lat.positions[:1]):
            raise ValueError("the hierarchy needs the same positions for every orientation")
        self.q2 = q2
        self.lattice = lat
        self.image = q2.image
        self.crop_size = q2.crop_size
        self.eta = eta
        fixed = Lattice(lat.positions[:1], lat.thetas[:1], lat.effectors)
        self.q1 = DeicticQ(q1_net, fixed, q2.image, q2.crop_size, q2.min_patch_height, q2.hand_mask)

    @property
    def net(self) -> DeicticQNet:
        return self.q2.net

    def on_lattice(self, lattice: Lattice, image: HeightmapContract) -> HierarchicalQ:
        return HierarchicalQ(self.q2.on_lattice(lattice, image), self.q1.net, self.eta)

    def top_k(self) -> int:
        """How many (position, effector) pairs Q2' examines."""
        return max(1, math.ceil(self.eta * self.q1.lattice.size))

    def all_q(self, states: StateBatch) -> Tensor:
        b = states.image.shape[0]
        lat = self.lattice
        n_pos, n_o = lat.n_positions, lat.n_orientations
        top = self.q1.all_q(states).topk(self.top_k(), dim=1).indices  # (B, K) = e * P + p
        eff = torch.div(top, n_pos, rounding_mode="floor")
        pos = top % n_pos
        orient = torch.arange(n_o, device=top.device)
        poses = (orient.view(1, 1, -1) * n_pos + pos.unsqueeze(2)).reshape(b, -1)  # (B, K*O)
        eff = eff.repeat_interleave(n_o, dim=1)
        m = poses.shape[1]
        patches = self.q2.patches(states.image, poses).reshape(
            b * m, self.crop_size, self.crop_size
        )
        hand = states.hand.repeat_interleave(m)
        held = None if states.held is None else states.held.repeat_interleave(m, dim=0)
        vals = self.q2.net.all_effectors(patches, hand, held).reshape(b, m, -1)
        vals = vals.gather(2, eff.unsqueeze(2)).squeeze(2)
        out = vals.new_full((b, lat.size), float("-inf"))
        out = out.scatter(1, eff * lat.n_poses + poses, vals)
        # Q1's top K can reach past the actions its masks keep; Q2' must not revive them.
        mask = self.action_mask(states)
        return out if mask is None else out.masked_fill(~mask, float("-inf"))

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        return self.q2.taken_q(states, actions, offsets)

    def action_mask(self, states: StateBatch) -> Tensor | None:
        return self.q2.action_mask(states)

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        """Q1'(f(s), g_s(Fix(a))) regressed on the same targets."""
        n_poses, n_pos = self.lattice.n_poses, self.lattice.n_positions
        eff = torch.div(actions, n_poses, rounding_mode="floor")
        fixed = eff * n_pos + (actions % n_poses) % n_pos
        q1 = self.q1.taken_q(states, fixed)
        return nn.functional.smooth_l1_loss(q1, target, reduction="none")


class CellQ(nn.Module):
    """Q' at exact poses, and a cell value Q'_c that guides the search for them (ours,
    after §4's value hierarchy).

    Where a task's tolerance is finer than its lattice, Q' learned at the executed poses
    (``Transitions.offset``) grows a peak narrower than a lattice step. Its values at
    the lattice poses then say nothing about the cells between: the lattice pose nearest
    a hole is a place on its rim, worth less than one on the open table, and a search
    about the lattice's best never reaches the hole (docs/notebook/benchmarks.md). Q'_c,
    a network of its own, scores each lattice action with the targets of every action
    executed in its cell (:meth:`aux_loss`): an average over the cell, as §4's Q1' is one
    over orientations, smooth where Q' is sharp. :meth:`all_q` is Q'_c (what the lattice
    pass, dense where it applies, ranks); :meth:`taken_q` and the refinement
    (``shared.learning.refine``) read Q' at poses.
    """

    search: QModel
    """What scores the lattice with Q'_c: the cell's Q' or its dense evaluation
    (:meth:`search_with`)."""

    def __init__(self, fine: DeicticQ, cell_net: DeicticQNet) -> None:
        super().__init__()
        self.fine = fine
        self.cell = DeicticQ(
            cell_net,
            fine.lattice,
            fine.image,
            fine.crop_size,
            fine.min_patch_height,
            fine.hand_mask,
        )
        self.lattice = fine.lattice
        self.image = fine.image
        self.crop_size = fine.crop_size
        self.search_with(self.cell)

    def search_with(self, evaluator: QModel) -> None:
        """Score the lattice with ``evaluator``, an exact evaluation of :attr:`cell` (the
        dense one; ``shared.learning.spec.evaluator``). It is kept outside the module's
        registry: the weights are the cell's, saved once."""
        self.__dict__["search"] = evaluator

    @property
    def net(self) -> DeicticQNet:
        return self.fine.net

    def on_lattice(self, lattice: Lattice, image: HeightmapContract) -> CellQ:
        return CellQ(self.fine.on_lattice(lattice, image), self.cell.net)

    def all_q(self, states: StateBatch) -> Tensor:
        """Q'_c of every lattice action (the fine Q''s masks)."""
        return self.search.all_q(states)

    def taken_q(self, states: StateBatch, actions: Tensor, offsets: Tensor | None = None) -> Tensor:
        return self.fine.taken_q(states, actions, offsets)

    def action_mask(self, states: StateBatch) -> Tensor | None:
        return self.fine.action_mask(states)

    def aux_loss(self, states: StateBatch, actions: Tensor, target: Tensor) -> Tensor | None:
        """Q'_c at each row's lattice pose (its offset left out) regressed on its target."""
        q_c = self.cell.taken_q(states, actions)
        return nn.functional.smooth_l1_loss(q_c, target, reduction="none")


QFunction = FlatQ | DeicticQ | HierarchicalQ | CellQ
"""Every Q-function a DQN, a policy or a checkpoint can hold."""


def retarget(model: QFunction, lattice: Lattice, image: HeightmapContract) -> QFunction:
    """The same weights acting on another lattice or heightmap grid, where possible.

    Deictic Q' sees only patches, so it moves to any lattice and grid of the
    same pixel size; heightmaps are never resampled. The flat baseline's
    outputs are tied to the lattice and image it was trained on.
    """
    if model.lattice.same_as(lattice) and model.image == image:
        return model
    if isinstance(model, DeicticQ | HierarchicalQ | CellQ):
        if abs(model.image.pixel_size - image.pixel_size) > 1e-12:
            raise ContractError(
                f"model pixel size {model.image.pixel_size} m differs from the input's "
                f"{image.pixel_size} m; heightmaps are never resampled"
            )
        return model.on_lattice(lattice, image)
    raise ContractError(
        f"a flat DQN model with {model.lattice.size} actions on a {model.image.shape} image "
        f"cannot act on {lattice.size} actions on a {image.shape} image"
    )


def state_batch(
    observations: list[Observation], states: list[AbstractState], device: torch.device
) -> StateBatch:
    """Stack observations and their abstract states into a :class:`StateBatch`."""
    image = torch.from_numpy(np.stack([o.heightmap.data for o in observations])).to(device)
    hand = torch.tensor([s.hand for s in states], dtype=torch.float32, device=device)
    held = None
    if states and states[0].held is not None:
        held = torch.from_numpy(np.stack([s.held for s in states])).to(device)  # type: ignore[misc]
    return StateBatch(image, hand, held)
