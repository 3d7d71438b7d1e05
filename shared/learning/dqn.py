"""The DQN update shared by the flat baseline and deictic DQN (paper §2.2, §3.3).

For deictic DQN the target is r + gamma * max_a Q'(f(s'), g_{s'}(a)): the max
runs over every lattice action of s', each seen through its own crop.
"""

from __future__ import annotations

import copy
from collections.abc import Callable
from typing import NamedTuple

import numpy as np
import torch
from numpy.typing import NDArray
from torch import Tensor, nn

from shared.lattice import moved_action
from shared.learning.configs import DQNConfig, RefineConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.qmodels import CellQ, QFunction, QModel, StateBatch
from shared.learning.refine import candidate_poses, deictic_of, pose_values
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.value import ValueLearner, ValueNet
from shared.profiling import OFF, Sections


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

    def __init__(
        self,
        model: QFunction | DenseDeicticQ,
        cfg: DQNConfig,
        device: torch.device,
        value: ValueNet | None = None,
        updates: int = 0,
    ) -> None:
        """``value`` is V' (required when ``cfg.value_target``); ``updates`` the count
        of gradient steps so far (a run that moves to a new lattice keeps counting)."""
        self.cfg = cfg
        self.device = device
        self.online = model.to(device)
        self.target = copy.deepcopy(self.online).requires_grad_(False)
        self.optimizer = torch.optim.Adam(self.online.parameters(), lr=cfg.lr)
        self.updates = updates
        self.sections: Sections = OFF
        """Times the parts of an update when a profile sets a live one."""
        self.value: ValueLearner | None = None
        if cfg.value_target:
            if value is None:
                raise ValueError("value_target needs a V' network")
            self.value = ValueLearner(value, cfg.lr, cfg.value_buffer, cfg.batch_size, device)

    @torch.no_grad()
    def q_values(self, states: StateBatch) -> Tensor:
        """Online Q-values of every lattice action, (B, n_actions)."""
        return self.online.all_q(states)

    def selection_hook(
        self, rng: np.random.Generator
    ) -> Callable[[StateBatch, float], None] | None:
        """What every action selection must report to the learner, or None.

        With V' targets (§4), V' learns from the max of each selection's Q-values
        (``shared.learning.action_selection.QHook``), greedy or not: the hook records it
        and trains V' once it has a batch.
        """
        if self.value is None:
            return None

        def record(states: StateBatch, q_max: float) -> None:
            held = None if states.held is None else states.held[0].cpu().numpy()
            self.observe_selection(float(states.hand[0]), held, q_max, rng)

        return record

    def observe_selection(
        self, hand: float, held: NDArray[np.float32] | None, q_max: float, rng: np.random.Generator
    ) -> None:
        """One action selection's max Q for V' (§4): recorded, then one V' step once
        there is a batch. Nothing without V' targets. The Zenoh learner feeds the
        maxima its actors computed."""
        if self.value is None:
            return
        self.value.record(hand, held, q_max)
        if len(self.value) >= self.cfg.batch_size:
            with self.sections("value"):
                self.value.update(rng)

    def observe_selections(
        self, t: Transitions, q_max: NDArray[np.float32], rng: np.random.Generator
    ) -> None:
        """:meth:`observe_selection` for each row of ``t``, whose selections (made
        elsewhere: the actors) had the maxima ``q_max``."""
        if self.value is None:
            return
        for i in range(len(t)):
            held = None if t.held is None else t.held[i]
            self.observe_selection(float(t.hand[i]), held, float(q_max[i]), rng)

    def _max_next(self, s2: StateBatch) -> Tensor:
        """max_a Q_target(f(s'), g_s'(a)) over every lattice action (§3.3), or double DQN's."""
        q_next = self.target.all_q(s2)
        if self.cfg.double:
            best = self.online.all_q(s2).argmax(dim=1, keepdim=True)
            return q_next.gather(1, best).squeeze(1)
        return q_next.max(dim=1).values

    def _max_next_live(self, s2: StateBatch, not_done: Tensor) -> Tensor:
        """:meth:`_max_next` of the rows that bootstrap, 0 at terminal ones (whose target
        is the reward alone): the same targets for a fraction of the passes over every
        action when episodes are short."""
        live = torch.nonzero(not_done > 0).squeeze(1)
        v_next = torch.zeros_like(not_done)
        if len(live) == len(not_done):
            return self._max_next(s2)
        if len(live):
            held = None if s2.held is None else s2.held[live]
            v_next[live] = self._max_next(StateBatch(s2.image[live], s2.hand[live], held))
        return v_next

    def _states(self, b: Transitions, nxt: bool) -> StateBatch:
        image, hand, held = (
            (b.next_image, b.next_hand, b.next_held) if nxt else (b.image, b.hand, b.held)
        )
        return StateBatch(
            torch.from_numpy(image).to(self.device),
            torch.from_numpy(hand).to(self.device),
            None if held is None else torch.from_numpy(held).to(self.device),
        )

    def update(
        self,
        b: Transitions,
        weight: NDArray[np.float32] | None = None,
        demo: NDArray[np.bool_] | None = None,
    ) -> UpdateResult:
        """One gradient step on a batch, each sample's loss scaled by ``weight`` if given.

        Rows where ``demo`` is true are demonstrations: they also get the large-margin
        loss of DQfD (Hester et al. 2018), max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), so the
        demonstrated action outscores every other by the margin.
        """
        timed = self.sections
        s, s2 = self._states(b, False), self._states(b, True)
        actions = torch.from_numpy(b.action).to(self.device)
        # Rows executed between lattice poses are learned where they were executed.
        offsets = torch.from_numpy(b.offset).to(self.device) if b.offset.any() else None
        reward = torch.from_numpy(b.reward).to(self.device)
        not_done = 1.0 - torch.from_numpy(b.terminated).to(self.device)
        with timed("target"), torch.no_grad():
            if self.value is not None:
                v_next = self.value.value(s2.hand, s2.held)
            else:
                v_next = self._max_next_live(s2, not_done)
            target = reward + self.cfg.gamma * not_done * v_next
        with timed("forward"):
            q = self.online.taken_q(s, actions, offsets)
            per_sample = nn.functional.smooth_l1_loss(q, target, reduction="none")
            aux = self.online.aux_loss(s, actions, target)  # Q1' of the hierarchy, if any
            if aux is not None:
                per_sample = per_sample + aux
            if weight is not None:
                per_sample = per_sample * torch.from_numpy(weight).to(self.device)
            loss = per_sample.mean()
            if demo is not None and demo.any() and self.cfg.demo.weight > 0:
                margin = self._margin_loss(s, actions, demo, offsets)
                loss = loss + self.cfg.demo.weight * margin
        with timed("backward"):
            self.optimizer.zero_grad(set_to_none=True)
            loss.backward()
        with timed("optimizer"):
            nn.utils.clip_grad_norm_(self.online.parameters(), self.cfg.grad_clip)
            self.optimizer.step()
        self.updates += 1
        if self.updates % self.cfg.target_update_every == 0:
            self.target.load_state_dict(self.online.state_dict())
        td = (target - q).detach().cpu().numpy().astype(np.float32)
        return UpdateResult(float(loss.item()), td)

    def _margin_loss(
        self, s: StateBatch, actions: Tensor, demo: NDArray[np.bool_], offsets: Tensor | None
    ) -> Tensor:
        rows = torch.from_numpy(np.flatnonzero(demo)).to(self.device)
        held = None if s.held is None else s.held[rows]
        states = StateBatch(s.image[rows], s.hand[rows], held)
        moved = None if offsets is None else offsets[rows]
        loss = self.cfg.demo
        margin = large_margin_loss(
            self.online, states, actions[rows], loss.margin, moved, loss.neighbours
        )
        if isinstance(self.online, CellQ):  # the demonstrated cell above every other
            margin = margin + large_margin_loss(
                self.online.search, states, actions[rows], loss.margin
            )
        return margin

    def learn(
        self,
        replay: ReplayBuffer,
        rng: np.random.Generator,
        demos: ReplayBuffer | None = None,
        cell: ReplayBuffer | None = None,
        cell_fraction: float = 0.0,
    ) -> UpdateResult:
        """One update on a batch from ``replay`` (and ``demo_batch`` rows of ``demos``).

        The one place prioritized replay is handled: importance weights from the
        sample, new priorities back into the buffer. Demonstrations are sampled
        uniformly and never overwritten. ``cell``: a robot cell's transitions, sampled
        uniformly for ``cell_fraction`` of the batch (all of it while ``replay`` is
        empty: a learner with no sim workers), TD rows like replay's.
        """
        parts, weights, flags = [], [], []
        n_cell = 0
        if cell is not None and len(cell):
            whole = self.cfg.batch_size
            n_cell = whole if len(replay) == 0 else min(whole, round(whole * cell_fraction))
        with self.sections("sample"):
            n_sim = self.cfg.batch_size - n_cell
            sample = replay.sample(n_sim, rng) if len(replay) and n_sim > 0 else None
            if sample is not None:
                parts.append(sample.batch)
                n = len(sample.batch)
                weights.append(np.ones(n, np.float32) if sample.weight is None else sample.weight)
                flags.append(np.zeros(n, np.bool_))
            if cell is not None and n_cell:
                c = cell.sample(n_cell, rng).batch
                parts.append(c)
                weights.append(np.ones(len(c), np.float32))
                flags.append(np.zeros(len(c), np.bool_))
            if demos is not None and len(demos):
                d = demos.sample(self.cfg.demo.batch, rng).batch
                parts.append(d)
                weights.append(np.ones(len(d), np.float32))
                flags.append(np.ones(len(d), np.bool_))
        if not parts:
            raise ValueError("nothing to learn from: replay, cell and demonstrations are empty")
        batch = parts[0] if len(parts) == 1 else Transitions.concat(parts)
        plain = sample is not None and sample.weight is None and len(parts) == 1
        res = self.update(batch, None if plain else np.concatenate(weights), np.concatenate(flags))
        if sample is not None:
            with self.sections("priorities"):
                replay.update_priorities(sample.slots, res.td_error[: len(sample.batch)])
        return res


def large_margin_loss(
    q: QModel,
    states: StateBatch,
    actions: Tensor,
    margin: float,
    offsets: Tensor | None = None,
    neighbours: int = 0,
) -> Tensor:
    """DQfD's max_a [Q(s, a) + l(a_E, a)] - Q(s, a_E), l = ``margin`` off a_E, averaged
    over the rows whose demonstrated action ``actions`` the model's masks allow.

    With ``offsets``, a_E is the pose the demonstration executed (its lattice action
    moved by its row), and the max runs over the lattice and a_E itself: the demonstrated
    pose is to outscore every other lattice action by the margin, and its own lattice
    pose too; once it does, the loss is 0 (never below, which would reward raising Q at
    a_E without bound). With ``neighbours`` N as well, the max also runs over the N x N x N
    poses about a_E's lattice action (:func:`neighbour_best`), each with l = ``margin``
    times its distance from a_E in half steps (at most 1): a continuous pose's margin
    grows with how far it is from the demonstrated one.

    The max's gradient is that of its argmax alone, so the argmax is found without a
    graph (one pass over every action) and only Q at it and at a_E are computed with
    one: the loss and gradient of differentiating through the max of every action's
    Q, without backpropagating through all of them (51,200 for stack-rect).
    """
    a_e = actions.long()
    with torch.no_grad():
        q_all = q.all_q(states)
        # A demonstrated action the masks drop (the height heuristic on an empty patch,
        # say) cannot be imitated: its -inf would make the loss infinite.
        ok = torch.isfinite(q_all.gather(1, a_e.unsqueeze(1)).squeeze(1))
        off = torch.full_like(q_all, margin).scatter_(1, a_e.unsqueeze(1), 0.0)
        best = (q_all + off).argmax(dim=1)  # masked actions stay at -inf
    if not bool(ok.any()):
        return q_all.new_zeros(())
    l_best = off.gather(1, best.unsqueeze(1)).squeeze(1)
    rival = q.taken_q(states, best) + l_best
    if offsets is not None and neighbours > 0:
        near = neighbour_best(q, states, a_e, offsets, margin, neighbours)
        rival = rival if near is None else torch.maximum(rival, near)
    gap = rival - q.taken_q(states, a_e, offsets)
    # The demonstrated pose is an action too (l = 0 there): at a lattice pose the gap is
    # never negative; a moved pose that outscores every lattice action has no more to gain.
    return gap.clamp(min=0.0)[ok].mean()


def neighbour_best(
    q: QModel,
    states: StateBatch,
    actions: Tensor,
    offsets: Tensor,
    margin: float,
    n: int,
) -> Tensor | None:
    """(B,) max_j [Q(s, p_j) + l_j] over the n x n x n poses p_j about each row's lattice
    action (shared.learning.refine.candidate_poses), l_j = ``margin`` times p_j's distance
    from the row's executed pose (its lattice pose moved by ``offsets``) in half lattice
    steps and half orientation steps, the largest of the three, at most 1; None for a
    model without a deictic Q'."""
    deictic = deictic_of(q)
    if deictic is None:
        return None
    lat = deictic.lattice
    half, turn = lat.half_cell
    grid = RefineConfig(candidates=1, offsets=n, turns=n)
    out = []
    for r, index in enumerate(actions.tolist()):
        effector, xy, theta = candidate_poses(lat, [int(index)], grid)
        a = moved_action(lat, int(index), tuple(offsets[r].tolist()))
        far = np.maximum.reduce([
            np.abs(xy[:, 0] - a.x) / half,
            np.abs(xy[:, 1] - a.y) / half,
            np.abs(theta - a.theta) / turn,
        ])  # fmt: skip
        held = None if states.held is None else states.held[r : r + 1]
        one = StateBatch(states.image[r : r + 1], states.hand[r : r + 1], held)
        values = pose_values(deictic, one, effector, xy, theta)
        l_j = torch.from_numpy(margin * np.minimum(far, 1.0)).to(values)
        out.append((values + l_j).max())
    return torch.stack(out)
