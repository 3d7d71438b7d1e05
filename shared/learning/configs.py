"""The learning configs, torch-free: what the command line reads to build its flags.

``DQNConfig`` (with ``DemoLoss``) is the DQN update's hyperparameters and
``ConvConfig`` the networks' shape; ``shared.learning.dqn`` and
``shared.learning.networks`` use them, and ``RefineConfig`` the local search
between lattice poses of ``shared.learning.refine``. They live apart from those modules so
that ``deictic --help`` and the robot client never import torch.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

from shared.learning.replay import MAP_PRECISIONS
from shared.settings import setting

POSITIVE = math.nextafter(0.0, 1.0)
"""The smallest positive float: a bound for settings that must be > 0."""


@dataclass(frozen=True)
class ConvConfig:
    """Shape of the convolutional Q-networks."""

    channels: tuple[int, ...] = (16, 32)
    """Output channels of each conv+relu+pool layer."""
    kernel: int = 3
    """Convolution kernel side (same padding)."""
    pool: int = 3
    """Max-pool window and stride after each convolution."""
    hidden: int = 48
    """Units of the fully connected layer."""
    height_scale: float = 20.0
    """Multiplies heights in metres before the first layer (1 / 5 cm)."""
    valid: bool = False
    """Unpadded convolutions and floor pooling: what exact dense evaluation of every
    action needs (shared.learning.dense), on a patch side they tile exactly
    (:func:`covering_size`). Same padding suits tiny patches (grid-disk)."""
    symmetric: bool = False
    """Q' of a deictic patch averaged with that of its half turn (the same grasp of a
    parallel-jaw gripper): exactly invariant to it (see the module docstring)."""
    fovea: int = 0
    """m >= 2: Q' also sees a foveated patch, the same side with samples m px apart (see
    the module docstring); 0: the patch alone."""
    stem_stride: int = 1
    """s >= 2: the first convolution runs at stride s with a kernel of ``kernel + s - 1``,
    so the trunk reads a patch at s times the resolution for about the cost of one at
    today's (a finer heightmap: shared.learning.networks); 1: as the paper."""

    def __post_init__(self) -> None:
        if self.fovea == 1 or self.fovea < 0:
            raise ValueError(f"fovea is 0 (off) or a spacing >= 2, got {self.fovea}")
        if self.stem_stride < 1:
            raise ValueError(f"stem_stride is 1 (off) or a stride >= 2, got {self.stem_stride}")
        if self.stem_stride > 1 and self.fovea:
            raise ValueError("a strided first convolution with a foveated patch is not supported")

    @property
    def stem_kernel(self) -> int:
        """Kernel side of the first convolution."""
        return self.kernel + self.stem_stride - 1

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["channels"] = list(self.channels)
        return d

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> ConvConfig:
        return cls(**{**d, "channels": tuple(d["channels"])})


@dataclass(frozen=True)
class DemoLoss:
    """Learning from demonstrations, as DQfD (Hester et al. 2018) does it.

    ``batch`` demonstration transitions join each update's batch while there are any
    (ours: 5); each gets the large-margin loss max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E),
    l = ``margin`` for every action but the demonstrated one (DQfD's 0.8), weighted
    by ``weight`` (DQfD's lambda_2 = 1; 0 keeps the demonstrations in replay, no margin).
    """

    batch: int = 5
    """Demonstration transitions in each update's batch (ours)."""
    margin: float = setting(0.8, flag="--demo-margin", low=0.0)
    """The large-margin loss's margin l (DQfD's 0.8)."""
    weight: float = setting(1.0, flag="--demo-weight", low=0.0)
    """The large-margin loss's weight (DQfD's lambda_2 = 1); 0 keeps demonstrations in
    replay without it."""
    neighbours: int = setting(0, flag="--demo-neighbours", low=0)
    """N (odd): a demonstration executed between lattice poses (``exact_demos``) is also
    to outscore the N x N x N poses spanning half a lattice step and half an orientation
    step about its lattice action, each by the margin times its distance from the
    demonstrated pose in those half steps (at most 1), so Q' peaks at the pose itself;
    0: the lattice's actions only (shared.learning.dqn.large_margin_loss)."""

    def __post_init__(self) -> None:
        if self.neighbours and self.neighbours % 2 == 0:
            raise ValueError(f"demo neighbours is 0 or odd, got {self.neighbours}")


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of the DQN update.

    The paper gives the learning rate, batch size and buffer size (§2.2) and the
    prioritized-replay constants (§5.1); the other defaults are ours. Huber loss
    is ours too. Recipes (workers/recipes/) record the source of every value.
    """

    gamma: float = 0.9
    """Discount factor (ours: the paper gives none)."""
    lr: float = setting(3e-4, flag="--lr", low=POSITIVE, source="paper §2.2 (Adam, 3e-4)")
    """Adam learning rate (paper §2.2)."""
    batch_size: int = setting(10, flag="--batch-size", low=1, source="paper §2.2 (10)")
    """Transitions per update (paper §2.2)."""
    buffer_size: int = setting(10_000, source="paper §2.2 (10k)")
    """Replay capacity (paper §2.2)."""
    replay_maps: str = setting("float32", flag="--replay-maps", choices=tuple(MAP_PRECISIONS))
    """Precision replay stores heightmaps and held patches at: 'float32', or 'float16'
    for half the bytes (shared.learning.replay.MAP_PRECISIONS; docs/notebook/benchmarks.md has
    what it did to learning)."""
    learning_starts: int = setting(100, flag="--learning-starts", low=0)
    """Transitions collected before the first update (ours)."""
    target_update_every: int = 100
    """Updates between hard copies into the target network (ours)."""
    double: bool = setting(False, flag="--double")
    """Double DQN: the online network picks the target action."""
    grad_clip: float = 10.0
    """Max gradient norm (ours)."""
    prioritized: bool = setting(False, flag="--prioritized")
    """Prioritized replay (the paper's deictic runs in §5.1 use it)."""
    per_alpha: float = setting(0.6, source="paper §5.1 (0.6)")
    """Priority exponent."""
    per_beta: float = setting(0.4, source="paper §5.1 (0.4)")
    """Importance-sampling exponent."""
    per_eps: float = setting(1e-6, source="paper §5.1 (1e-6)")
    """Added to |TD error| so no transition's priority is zero."""
    value_target: bool = setting(False, flag="--value-target")
    """Targets r + gamma V'(f(s')) from a V' net trained on action-selection maxima (§4)."""
    value_buffer: int = 200
    """Most recent action-selection maxima V' trains on (older ones are stale)."""
    demo: DemoLoss = field(default_factory=lambda: DemoLoss())
    """How demonstrations enter the update (when there are any)."""


@dataclass(frozen=True)
class RefineConfig:
    """The local search of :func:`refine`."""

    candidates: int = 3
    """Best lattice actions searched around (distinct lattice actions, best first)."""
    offsets: int = 5
    """Positions per axis about each candidate (odd), evenly spanning half a lattice
    step either side."""
    turns: int = 5
    """Orientations about each candidate (odd), evenly spanning half an orientation step
    either side."""

    def __post_init__(self) -> None:
        for name in ("offsets", "turns"):
            n = getattr(self, name)
            if n < 1 or n % 2 == 0:
                raise ValueError(
                    f"refine {name} must be odd and >= 1 (the pose itself at the centre), got {n}"
                )
        if self.candidates < 1:
            raise ValueError(f"refine candidates must be >= 1, got {self.candidates}")

    @property
    def poses_per_candidate(self) -> int:
        return self.offsets * self.offsets * self.turns

    @classmethod
    def parse(cls, text: str) -> RefineConfig | None:
        """``"off"`` (None) or ``"CxOxT"``: candidates, offsets and turns (e.g. ``3x5x5``),
        the spelling of the ``--refine`` flags; ValueError naming the form otherwise."""
        if text == "off":
            return None
        parts = text.split("x")
        if len(parts) != 3 or not all(p.isdigit() for p in parts):
            raise ValueError(
                f"refine wants 'off' or CANDIDATESxOFFSETSxTURNS such as 3x5x5, not {text!r}"
            )
        c, o, t = (int(p) for p in parts)
        return cls(candidates=c, offsets=o, turns=t)

    @classmethod
    def spelled(cls, text: str) -> str:
        """``text`` itself when :meth:`parse` reads it (ValueError naming the form
        otherwise): the check of every setting that holds the spelling."""
        cls.parse(text)
        return text

    def spec(self) -> str:
        """The ``CxOxT`` spelling :meth:`parse` reads."""
        return f"{self.candidates}x{self.offsets}x{self.turns}"
