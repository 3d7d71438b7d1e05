"""The paper's Q-networks (§2.2, §3.3).

Both use "two convolutional+relu+pooling layers of 16 and 32 units respectively
with a stride of 3 followed by one fully connected layer with 48 units". We read
the stride as the pooling window and stride (3 x 3 convolutions with same
padding, then 3 x 3 max-pooling of stride 3), which on grid-disk pools exactly
one cell per output.

Eq. 2's crop(I, a_m) is centred on and aligned with a_m, so Q' must see the
whole patch: a pixel that reaches no output, or a seen region off the pose,
breaks the abstraction (and the rotation equivariance it buys). Padded
convolutions with ceil pooling reach every pixel of any patch. Valid
convolutions with floor pooling (what exact dense evaluation needs,
shared.learning.dense) reach every pixel only when each pooling window tiles its
map with nothing left over: with 3 x 3 kernels and pools that is a patch side of
17, 26, 35, ... (26 -> 24 -> 8 -> 6 -> 2), never 24 (24 -> 22 -> 7 -> 5 -> 1
sees rows 0-16 only). :func:`check_sees_whole` refuses any other size, and
:func:`covering_size` picks the smallest one at least as large as a task's crop.

Gripper symmetry (``ConvConfig.symmetric``). A parallel-jaw gripper at theta and
at theta + pi is the same physical grasp, and the lattice's orientations span
[0, pi) only, so a scene turned by a multiple of the orientation step past pi
shows the policy each patch half-turned. With the option, Q' is symmetrised,
Q'_sym(p) = (Q'(p) + Q'(rot180(p))) / 2, and so exactly invariant to the half
turn: shared.geometry's crops are centred on the pose with offsets symmetric
about it, so rot180 of a patch (both axes flipped) is the crop at theta + pi,
and the policy is exactly equivariant to scene rotations by any multiple of the
orientation step. For k = 2 the held-object patch, taken in the jaws' frame,
turns with the jaws: the half turn flips it too, Q'_sym(p, h) = (Q'(p, h) +
Q'(rot180(p), rot180(h))) / 2 (the same grasp holding the same object; flipping
the action patch alone would place the object turned by pi). The option lives in
ConvConfig, so it travels in a model spec's ``network`` (checkpoints, the wire)
with no new field; dense evaluation (shared.learning.dense) keeps it exact.

Foveated patch (``ConvConfig.fovea`` = m >= 2; the paper's §7 proposal). Beside
the patch, Q' sees a second one of the same side, centred on and aligned with
the same pose, whose samples lie m pixels apart: m times the context at 1/m the
resolution. It samples the heightmap after a centred max filter of side
2 (m // 2) + 1 (:func:`fovea_source`), so a thin wall or rim between two samples
still shows. It has a trunk of its own (the same shape) whose features join the
patch's before the fully connected layer; it half-turns with the patch under
gripper symmetry; dense evaluation stays exact.

Strided first convolution (``ConvConfig.stem_stride`` = s >= 2). On a heightmap
s times finer (peg-in-hole's yaw is ambiguous by 4.4 degrees at 5 mm, 0.7 at 2.5:
benchmarks/yaw_resolution.py), a patch of the same extent has s times the side,
and the paper's trunk would cost s^2 times more at every layer. The first
convolution then runs at stride s, its kernel widened to kernel + s - 1 so its
windows overlap as a 3 x 3 one's do, and the rest of the trunk runs at today's
resolution: the fine detail reaches the features through learned filters instead
of being pooled away first. Valid patch sides follow from the same tiling rule
(50 px at s = 2: 50 -> 24 -> 8 -> 6 -> 2).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from shared.learning.configs import ConvConfig


def fovea_source(image: Tensor, m: int) -> Tensor:
    """The (B, H, W) heights a foveated patch of spacing ``m`` samples: each pixel the
    maximum of the centred (2 (m // 2) + 1)-pixel square around it (inside the image)."""
    r = m // 2
    return F.max_pool2d(image.unsqueeze(1), 2 * r + 1, stride=1, padding=r).squeeze(1)


def half_turn(patch: Tensor) -> Tensor:
    """rot180 of (..., S, S) patches about their centre: the crop at theta + pi."""
    return patch.flip(-2, -1)


def _conv_shapes(cfg: ConvConfig) -> list[tuple[int, int, int]]:
    """(kernel, stride, padding) of each convolution of :func:`conv_trunk`: the first at
    ``cfg.stem_stride`` with its wider kernel, the others at stride 1."""
    out = []
    for i in range(len(cfg.channels)):
        k, s = (cfg.stem_kernel, cfg.stem_stride) if i == 0 else (cfg.kernel, 1)
        out.append((k, s, 0 if cfg.valid else k // 2))
    return out


def _layers(cfg: ConvConfig) -> list[tuple[int, int, int, bool]]:
    """(kernel, stride, padding, ceil) of each spatial layer of :func:`conv_trunk`."""
    out: list[tuple[int, int, int, bool]] = []
    for k, s, pad in _conv_shapes(cfg):
        out += [(k, s, pad, False), (cfg.pool, cfg.pool, 0, not cfg.valid)]
    return out


def seen_pixels(size: int, cfg: ConvConfig) -> list[int]:
    """Indices along one side of a ``size`` input that reach the trunk's output.

    What a pixel can influence, from the layer arithmetic (tests/test_coverage.py
    checks it against input gradients). Empty if the output map is empty.
    """
    sizes = [size]
    for k, s, p, ceil in _layers(cfg):
        n = sizes[-1] + 2 * p - k
        out = (-(-n // s) if ceil else n // s) + 1 if n >= 0 else 0
        if ceil and out > 0 and (out - 1) * s >= sizes[-1] + p:
            out -= 1  # torch drops a last window that starts in the padding
        sizes.append(max(out, 0))
    seen = set(range(sizes[-1]))
    for (k, s, p, _), n_in in zip(reversed(_layers(cfg)), reversed(sizes[:-1]), strict=True):
        seen = {j for i in seen for j in range(i * s - p, i * s - p + k) if 0 <= j < n_in}
    return sorted(seen)


def check_sees_whole(size: int, cfg: ConvConfig) -> None:
    """ValueError unless every pixel of a ``size`` side reaches the trunk's output."""
    seen = seen_pixels(size, cfg)
    if len(seen) != size:
        got = f"rows {seen[0]}-{seen[-1]}" if seen else "nothing"
        mode = "valid" if cfg.valid else "padded"
        raise ValueError(
            f"a {mode}-convolution trunk {cfg.to_dict()} sees {got} of a {size} px side "
            f"(0-{size - 1}); the smallest side it sees whole from {size} up is "
            f"{covering_size(size, cfg)}"
        )


def covering_size(min_size: int, cfg: ConvConfig) -> int:
    """The smallest side >= ``min_size`` whose every pixel reaches the trunk's output."""
    for size in range(max(min_size, 1), max(min_size, 1) + 10_000):
        if len(seen_pixels(size, cfg)) == size:
            return size
    raise ValueError(f"no side from {min_size} up is seen whole by {cfg.to_dict()}")


def conv_trunk(in_channels: int, cfg: ConvConfig) -> nn.Sequential:
    """conv -> relu -> pool, once per entry of ``cfg.channels``, then flatten."""
    layers: list[nn.Module] = []
    c = in_channels
    for out, (k, stride, pad) in zip(cfg.channels, _conv_shapes(cfg), strict=True):
        layers += [
            nn.Conv2d(c, out, k, stride=stride, padding=pad),
            nn.ReLU(),
            nn.MaxPool2d(cfg.pool, stride=cfg.pool, ceil_mode=not cfg.valid),
        ]
        c = out
    layers.append(nn.Flatten())
    return nn.Sequential(*layers)


def trunk_features(in_channels: int, shape: tuple[int, int], cfg: ConvConfig) -> int:
    """Flattened feature count of :func:`conv_trunk` for an input of ``shape``.

    ValueError if the trunk would leave any row or column of that input unseen.
    """
    for side in shape:
        check_sees_whole(side, cfg)
    with torch.no_grad():
        out = conv_trunk(in_channels, cfg)(torch.zeros(1, in_channels, *shape))
    return int(out.shape[1])


class FlatDuelingQNet(nn.Module):
    """Flat DQN baseline: the whole image and the hand bit in, Q of every action out.

    A dueling head (Wang et al. 2015): Q = V + A - mean(A).
    """

    def __init__(self, image_shape: tuple[int, int], n_actions: int, cfg: ConvConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.trunk = conv_trunk(1, cfg)
        feats = trunk_features(1, image_shape, cfg)
        self.fc = nn.Sequential(nn.Linear(feats + 1, cfg.hidden), nn.ReLU())
        self.value = nn.Linear(cfg.hidden, 1)
        self.advantage = nn.Linear(cfg.hidden, n_actions)

    def forward(self, image: Tensor, hand: Tensor) -> Tensor:
        """(B, H, W) heights and (B,) hand bits -> (B, n_actions)."""
        x = self.trunk(image.unsqueeze(1) * self.cfg.height_scale)
        h = self.fc(torch.cat([x, hand.unsqueeze(1)], dim=1))
        adv = self.advantage(h)
        return self.value(h) + adv - adv.mean(dim=1, keepdim=True)


class DeicticQNet(nn.Module):
    """Q'(f(s), g_s(a)): abstract state + abstract action in, one value out.

    The action patch goes through the conv trunk; the abstract state (the
    gripper state and, for k = 2, the held-object patch through a trunk of its
    own) joins before the fully connected layer. The state enters only there,
    as a per-state offset, which keeps the action path fully convolutional for
    dense evaluation. One linear output per effector shares the trunk, so
    :meth:`forward` returns the value of the given effector and
    :meth:`all_effectors` scores pick and place of a patch in one pass.
    """

    def __init__(self, crop_size: int, k: int, n_effectors: int, cfg: ConvConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.k = k
        self.trunk = conv_trunk(1, cfg)
        feats = trunk_features(1, (crop_size, crop_size), cfg)
        self.held_trunk = conv_trunk(1, cfg) if k == 2 else None
        self.fovea_trunk = conv_trunk(1, cfg) if cfg.fovea else None
        self.action_features = feats
        """Features of the action patch: the first columns of ``fc``."""
        self.fovea_features = feats if cfg.fovea else 0
        """Features of the foveated patch (0 without one): the next columns of ``fc``."""
        state = (feats if k == 2 else 0) + 1
        self.fc = nn.Linear(feats + self.fovea_features + state, cfg.hidden)
        self.out = nn.Linear(cfg.hidden, n_effectors)

    def state_features(self, hand: Tensor, held: Tensor | None) -> Tensor:
        """(B, F_state): the held patch's features (k = 2) and the gripper state. One held
        patch for B > 1 rows (one state's many poses) goes through its trunk once."""
        parts = [hand.unsqueeze(1)]
        if self.held_trunk is not None:
            if held is None:
                raise ValueError("k = 2 needs the held-object patch")
            feats = self.held_trunk(held.unsqueeze(1) * self.cfg.height_scale)
            parts.insert(0, feats.expand(hand.shape[0], -1))
        return torch.cat(parts, dim=1)

    def all_effectors(
        self, patch: Tensor, hand: Tensor, held: Tensor | None, fovea: Tensor | None = None
    ) -> Tensor:
        """(B, S, S) action patches, (B,) hand, (B, S, S) held (or (1, S, S): one for every
        row), (B, S, S) foveated patches (with ``cfg.fovea``) -> (B, n_effectors).

        With ``cfg.symmetric``, the mean over the patch and its half turn (the held and
        foveated patches turned with it), both in one batch.
        """
        if (fovea is None) != (self.fovea_trunk is None):
            raise ValueError("a foveated Q' needs the foveated patch, and only it does")
        if not self.cfg.symmetric:
            return self._all_effectors(patch, hand, held, fovea)
        b = patch.shape[0]
        if held is not None and held.shape[0] == 1 < b:  # one state's poses: its held patch once
            turned = half_turn(fovea) if fovea is not None else None
            q = self._all_effectors(patch, hand, held, fovea)
            return (q + self._all_effectors(half_turn(patch), hand, half_turn(held), turned)) / 2
        held2, fovea2 = (None if t is None else torch.cat([t, half_turn(t)]) for t in (held, fovea))
        q = self._all_effectors(torch.cat([patch, half_turn(patch)]), hand.repeat(2), held2, fovea2)
        return (q[:b] + q[b:]) / 2

    def _all_effectors(
        self, patch: Tensor, hand: Tensor, held: Tensor | None, fovea: Tensor | None
    ) -> Tensor:
        parts = [self.trunk(patch.unsqueeze(1) * self.cfg.height_scale)]
        if self.fovea_trunk is not None and fovea is not None:
            parts.append(self.fovea_trunk(fovea.unsqueeze(1) * self.cfg.height_scale))
        parts.append(self.state_features(hand, held))
        return self.out(torch.relu(self.fc(torch.cat(parts, dim=1))))

    def forward(
        self,
        patch: Tensor,
        effector: Tensor,
        hand: Tensor,
        held: Tensor | None,
        fovea: Tensor | None = None,
    ) -> Tensor:
        """Q' of each (patch, effector) row: (B,)."""
        q = self.all_effectors(patch, hand, held, fovea)
        return q.gather(1, effector.long().unsqueeze(1)).squeeze(1)
