"""The DQN update shared by the flat baseline and deictic DQN (paper §2.2, §3.3).

For deictic DQN the target is r + gamma * max_a Q'(f(s'), g_{s'}(a)): the max
runs over every lattice action of s', each seen through its own crop.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from shared.learning.qmodels import DeicticQ, FlatQ, StateBatch
from shared.learning.replay import TransitionBatch


@dataclass(frozen=True)
class DQNConfig:
    """Hyperparameters of the DQN update (defaults: the paper's §2.2 settings)."""

    gamma: float = 0.9
    """Discount factor."""
    lr: float = 3e-4
    """Adam learning rate."""
    batch_size: int = 10
    """Transitions per update."""
    buffer_size: int = 10_000
    """Replay capacity."""
    learning_starts: int = 100
    """Transitions collected before the first update."""
    target_update_every: int = 100
    """Updates between hard copies into the target network."""
    double: bool = False
    """Double DQN: the online network picks the target action."""
    grad_clip: float = 10.0
    """Max gradient norm."""
    prioritized: bool = False
    """Prioritized replay (the paper's deictic runs in §5.1 use it)."""
    per_alpha: float = 0.6
    """Priority exponent."""
    per_beta: float = 0.4
    """Importance-sampling exponent."""
    per_eps: float = 1e-6
    """Added to |TD error| so no transition's priority is zero."""


class UpdateResult(NamedTuple):
    """What one gradient step reports."""

    loss: float
    """Weighted Huber TD loss of the batch."""
    td_error: NDArray[np.float32]
    """(B,) TD errors, for new replay priorities."""


def linear_epsilon(start: float, end: float, progress: float) -> float:
    """Linear decay from ``start`` to ``end`` as progress goes from 0 to 1."""
    p = min(max(progress, 0.0), 1.0)
    return start + (end - start) * p


class DQN:
    """Online and target Q-functions, an Adam optimiser and the TD update."""

    def __init__(self, model: FlatQ | DeicticQ, cfg: DQNConfig, device: torch.device) -> None:
        self.cfg = cfg
        self.device = device
        self.online = model.to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr)
        self.updates = 0

    @torch.no_grad()
    def q_values(self, states: StateBatch) -> Tensor:
        """Online Q-values of every lattice action, (B, n_actions)."""
        return self.online.all_q(states)

    def act(self, states: StateBatch, epsilon: float, rng: np.random.Generator) -> int:
        """epsilon-greedy action index for a batch of one state.

        Exploration draws among the actions the model allows (all of them unless
        the height heuristic is on).
        """
        if rng.random() < epsilon:
            mask = self.online.action_mask(states)
            if mask is None:
                return int(rng.integers(self.online.lattice.size))
            allowed = np.flatnonzero(mask[0].cpu().numpy())
            return int(rng.choice(allowed))
        return int(self.q_values(states)[0].argmax())

    def _states(self, b: TransitionBatch, nxt: bool) -> StateBatch:
        image, hand, held = (
            (b.next_image, b.next_hand, b.next_held) if nxt else (b.image, b.hand, b.held)
        )
        return StateBatch(
            torch.from_numpy(image).to(self.device),
            torch.from_numpy(hand).to(self.device),
            None if held is None else torch.from_numpy(held).to(self.device),
        )

    def update(self, b: TransitionBatch, weight: NDArray[np.float32] | None = None) -> UpdateResult:
        """One gradient step on a batch, each sample's loss scaled by ``weight`` if given."""
        s, s2 = self._states(b, False), self._states(b, True)
        actions = torch.from_numpy(b.action).to(self.device)
        reward = torch.from_numpy(b.reward).to(self.device)
        not_done = 1.0 - torch.from_numpy(b.terminated).to(self.device)
        with torch.no_grad():
            q_next = self.target.all_q(s2)
            if self.cfg.double:
                best = self.online.all_q(s2).argmax(dim=1, keepdim=True)
                v_next = q_next.gather(1, best).squeeze(1)
            else:
                v_next = q_next.max(dim=1).values
            target = reward + self.cfg.gamma * not_done * v_next
        q = self.online.taken_q(s, actions)
        per_sample = nn.functional.smooth_l1_loss(q, target, reduction="none")
        if weight is not None:
            per_sample = per_sample * torch.from_numpy(weight).to(self.device)
        loss = per_sample.mean()
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.grad_clip)
        self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.target_update_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        td = (target - q).detach().cpu().numpy().astype(np.float32)
        return UpdateResult(float(loss.item()), td)
