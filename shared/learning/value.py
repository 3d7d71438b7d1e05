"""V'(f(s)): the state-value estimate of paper §4, trained on action-selection maxima.

V' is trained on the maxima max_a Q'(f(s), g_s(a)) computed at action
selection, so DQN targets become r + gamma V'(f(s')) instead of a second max
over every action of s'. It sees what Q' sees of the state: the gripper state
and, for k = 2, the held-object patch.
"""

from __future__ import annotations

from collections import deque

import numpy as np
import torch
from torch import Tensor, nn

from shared.learning.configs import ConvConfig
from shared.learning.networks import conv_trunk, trunk_features


class ValueNet(nn.Module):
    """V'(f(s)): hand state (and held patch for k = 2) in, one value out."""

    def __init__(self, k: int, crop_size: int, cfg: ConvConfig) -> None:
        super().__init__()
        self.k = k
        self.cfg = cfg
        feats = 0
        if k == 2:
            self.trunk = conv_trunk(1, cfg)
            feats = trunk_features(1, (crop_size, crop_size), cfg)
        self.head = nn.Sequential(
            nn.Linear(feats + 1, cfg.hidden), nn.ReLU(), nn.Linear(cfg.hidden, 1)
        )

    def forward(self, hand: Tensor, held: Tensor | None) -> Tensor:
        x = hand.unsqueeze(1)
        if self.k == 2:
            if held is None:
                raise ValueError("k = 2 needs the held-object patch")
            z = self.trunk(held.unsqueeze(1) * self.cfg.height_scale)
            x = torch.cat([z, x], dim=1)
        return self.head(x).squeeze(1)


class ValueLearner:
    """V' with its own optimiser, trained at each action selection (§4).

    Each selection's max joins a short buffer of the most recent ones, and V'
    takes a step on a batch of them: Q' keeps changing, so old maxima are stale.
    """

    def __init__(
        self, net: ValueNet, lr: float, capacity: int, batch_size: int, device: torch.device
    ) -> None:
        self.net = net.to(device)
        self.device = device
        self.optimizer = torch.optim.Adam(self.net.parameters(), lr=lr)
        self.batch_size = batch_size
        self._hand: deque[float] = deque(maxlen=capacity)
        self._held: deque[np.ndarray] = deque(maxlen=capacity)
        self._target: deque[float] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._target)

    def record(self, hand: float, held: np.ndarray | None, max_q: float) -> None:
        """Store one action-selection maximum as a training target for V'."""
        self._hand.append(hand)
        self._held.append(np.zeros((0, 0), np.float32) if held is None else held)
        self._target.append(max_q)

    @torch.no_grad()
    def value(self, hand: Tensor, held: Tensor | None) -> Tensor:
        return self.net(hand, held)

    def update(self, rng: np.random.Generator) -> float:
        """One regression step on a random batch of recorded maxima; returns the MSE."""
        idx = rng.integers(0, len(self), size=self.batch_size)
        hand = torch.tensor([self._hand[i] for i in idx], dtype=torch.float32, device=self.device)
        held = None
        if self.net.k == 2:
            held = torch.from_numpy(np.stack([self._held[i] for i in idx])).to(self.device)
        target = torch.tensor(
            [self._target[i] for i in idx], dtype=torch.float32, device=self.device
        )
        loss = nn.functional.mse_loss(self.net(hand, held), target)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        self.optimizer.step()
        return float(loss.item())
