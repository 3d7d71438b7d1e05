"""Policies over a Q-model, in the shape of :class:`shared.episode.Policy`.

:class:`QPolicy` is epsilon-greedy (greedy at epsilon 0) over the actions a
model allows (its height and hand masks): the trainer, the Zenoh actor,
evaluation and rendering all act through it. :class:`OraclePolicy` plays a
task's ground-truth solver.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import torch

from shared.abstraction import AbstractState
from shared.episode import Decision, Step
from shared.lattice import (
    ON_LATTICE,
    Lattice,
    Offset,
    action_to_index,
    index_to_action,
    moved_action,
    pose_offset,
)
from shared.learning.configs import RefineConfig
from shared.learning.qmodels import StateBatch, state_batch
from shared.learning.refine import refine
from shared.learning.spec import Evaluator
from shared.tasks.base import Observation, Task

QHook = Callable[[StateBatch, float], None]
"""Sees the states and the best value of every action selection where Q was computed:
the lattice's max, or with refinement the best of the poses searched (the value of
the action a greedy policy executes there)."""


class QPolicy:
    """Epsilon-greedy over the allowed actions of ``model``.

    With ``rng`` given, every selection draws one uniform number to decide between
    exploring and acting greedily (so the draw sequence does not depend on epsilon);
    exploration then draws among the allowed actions. Q is computed when acting
    greedily, or always with ``always_q`` (the actor's initial priorities, V').
    """

    def __init__(
        self,
        model: Evaluator,
        device: torch.device,
        epsilon: float = 0.0,
        rng: np.random.Generator | None = None,
        always_q: bool = False,
        on_q: QHook | None = None,
        refine: RefineConfig | None = None,
        explore_offsets: bool = False,
    ) -> None:
        if epsilon > 0 and rng is None:
            raise ValueError("exploration (epsilon > 0) needs an rng")
        self.model = model
        self.device = device
        self.epsilon = epsilon
        self.rng = rng
        self.always_q = always_q or on_q is not None
        self.on_q = on_q
        self.refine = refine
        """Greedy choices searched about the best lattice actions (shared.learning.refine):
        what is executed off the lattice; None answers the lattice action."""
        self.explore_offsets = explore_offsets
        """Exploratory actions are executed at a pose drawn uniformly within half a lattice
        step and half an orientation step of the drawn lattice action (:func:`jitter`)."""

    def begin(self, observation: Observation) -> None:
        return None

    def after(self, step: Step) -> None:
        return None

    @torch.no_grad()
    def q_values(self, observation: Observation, state: AbstractState) -> torch.Tensor:
        """Q of every lattice action (masked ones at -inf), shape (n_actions,)."""
        return self.model.all_q(state_batch([observation], [state], self.device))[0]

    def select(self, observation: Observation, state: AbstractState) -> Decision:
        states = state_batch([observation], [state], self.device)
        explore = self.rng is not None and self.rng.random() < self.epsilon
        q = found = q_best = None
        if self.always_q or not explore:
            with torch.no_grad():
                q = self.model.all_q(states)[0]
            # With refinement the greedy action is searched between the lattice's poses:
            # its value, not the lattice's max, is what the state is worth to this policy
            # (V' and the priorities learn it). Refine even when exploring, so that every
            # reported max means the same; a Q' peak sharper than the lattice would
            # otherwise drag V' and every target below what the policy achieves.
            if self.refine is not None:
                found = refine(self.model, states, q, self.refine)
            q_best = float(q.max()) if found is None else found.value
            if self.on_q is not None:
                self.on_q(states, q_best)  # may train (V'): outside no_grad
        if explore:
            assert self.rng is not None
            with torch.no_grad():
                mask = self.model.action_mask(states)
            if mask is None:
                index = int(self.rng.integers(self.model.lattice.size))
            else:
                index = int(self.rng.choice(np.flatnonzero(mask[0].cpu().numpy())))
        else:
            assert q is not None
            index = int(q.argmax())
        value = None if q is None else float(q[index])
        info = {} if q_best is None else {"q_max": q_best}
        lattice = self.model.lattice
        action, offset = index_to_action(lattice, index), ON_LATTICE
        if explore and self.explore_offsets:
            assert self.rng is not None
            offset = jitter(lattice, self.rng)
            action = moved_action(lattice, index, offset)
        if found is not None and not explore:
            assert q is not None
            info["lattice_q"] = float(q[index])
            action, index, value = found.action, found.index, found.value
            offset = pose_offset(lattice, index, action)
        return Decision(action, index, value, explore, info, offset)


def jitter(lattice: Lattice, rng: np.random.Generator) -> Offset:
    """A uniform offset within half a lattice step (x and y) and half an orientation step."""
    half, turn = lattice.half_cell
    dx, dy = rng.uniform(-half, half, 2)
    return (float(dx), float(dy), float(rng.uniform(-turn, turn)))


class OraclePolicy:
    """The task's ground-truth solver as a policy.

    With ``lattice``, each oracle action is snapped to the nearest lattice action
    (same effector, nearest orientation modulo pi, then nearest position), which is
    what is executed: the demonstrations a lattice policy can learn from. With
    ``exact`` as well, the oracle's own pose is executed (its turn taken the short way
    from that lattice action's, the same grasp modulo pi), and the decision carries
    where it lies from it (``Decision.offset``): demonstrations at the precision the
    task asks for, learned at the pose they were made.
    """

    def __init__(self, task: Task, lattice: Lattice | None = None, exact: bool = False) -> None:
        if exact and lattice is None:
            raise ValueError("an exact oracle needs the lattice its offsets are measured from")
        self.task = task
        self.lattice = lattice
        self.exact = exact

    def begin(self, observation: Observation) -> None:
        return None

    def after(self, step: Step) -> None:
        return None

    def select(self, observation: Observation, state: AbstractState) -> Decision:
        action = self.task.oracle()
        if self.lattice is None:
            return Decision(action)
        index = action_to_index(self.lattice, action, tol=math.inf)
        if not self.exact:
            return Decision(index_to_action(self.lattice, index), index)
        offset = pose_offset(self.lattice, index, action)
        return Decision(moved_action(self.lattice, index, offset), index, offset=offset)
