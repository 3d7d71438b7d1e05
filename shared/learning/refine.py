"""Precision off the lattice: a local search of Q' around the best lattice actions.

A lattice coarser than a task's tolerance cannot place an object that lies between
its poses: peg-in-hole's hole is 4 mm wider than its peg, and its lattice is 1 cm
and 11.25 degrees apart. A deictic patch at any pose is just a crop, so the same Q'
scores poses between the lattice's: :func:`refine` takes the ``candidates`` best
lattice actions, lays a ``offsets`` x ``offsets`` x ``turns`` grid of poses about
each (spanning the half lattice step and half orientation step around it, the pose
itself at the centre), scores every one with the network, and answers the best.

What stays exact: the lattice maximum (dense evaluation, ``shared.learning.dense``)
is computed as before and is among the scored poses, so the refined answer's Q' is
at least the lattice maximum's; the refined poses are scored by crop and batch
(``shared.abstraction``'s bilinear crops), the one definition of g_s(a) at a pose.
What it costs is one forward pass over ``candidates * offsets**2 * turns`` patches
(benchmarks/refine.py measures it).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor

from shared.lattice import Action, Lattice, index_to_action
from shared.learning.configs import RefineConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.qmodels import CellQ, DeicticQ, HierarchicalQ, StateBatch


@dataclass(frozen=True)
class Refined:
    """The refined answer."""

    action: Action
    """The best scored pose, with its effector."""
    value: float
    """Its Q'."""
    index: int
    """The lattice action it was found around."""


def deictic_of(model: object) -> DeicticQ | None:
    """The Q' whose patches :func:`refine` scores, or None for a model without one (the
    flat baseline)."""
    if isinstance(model, DenseDeicticQ):
        return model.q
    if isinstance(model, HierarchicalQ):
        return model.q2
    if isinstance(model, CellQ):
        return model.fine
    if isinstance(model, DeicticQ):
        return model
    return None


def _span(n: int, half: float) -> np.ndarray:
    return np.linspace(-half, half, n) if n > 1 else np.zeros(1)


def candidate_poses(
    lattice: Lattice, indices: list[int], cfg: RefineConfig
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(effector index (N,), xy (N, 2), theta (N,)) of the poses searched about each
    lattice action in ``indices``, candidate-major; each candidate's own pose is its
    block's centre."""
    half_step, half_turn = lattice.half_cell
    d = _span(cfg.offsets, half_step)
    dx, dy, dt = np.meshgrid(d, d, _span(cfg.turns, half_turn), indexing="ij")
    dx, dy, dt = dx.ravel(), dy.ravel(), dt.ravel()
    eff, xy, th = [], [], []
    for idx in indices:
        a = index_to_action(lattice, idx)
        eff.append(np.full(dx.size, lattice.effectors.index(a.effector)))
        xy.append(np.stack([a.x + dx, a.y + dy], axis=1))
        th.append(a.theta + dt)
    return np.concatenate(eff), np.concatenate(xy), np.concatenate(th)


@torch.no_grad()
def score_poses(
    q: DeicticQ, states: StateBatch, effector: np.ndarray, xy: np.ndarray, theta: np.ndarray
) -> Tensor:
    """Q' of one state (batch of 1) at arbitrary poses: (N,) values, without a graph."""
    return pose_values(q, states, effector, xy, theta)


def pose_values(
    q: DeicticQ, states: StateBatch, effector: np.ndarray, xy: np.ndarray, theta: np.ndarray
) -> Tensor:
    """:func:`score_poses` with the graph kept (a loss over poses between the lattice's)."""
    if states.image.shape[0] != 1:
        raise ValueError("pose_values scores one state at a time")
    n = len(theta)
    patch = q.patches_at(states.image, xy, theta)[0]  # (N, S, S)
    fovea = q.patches_at(states.image, xy, theta, q.fovea)[0] if q.fovea else None
    hand = states.hand.expand(n)
    held = states.held  # one state's: its trunk runs once (networks.DeicticQNet.state_features)
    eff = torch.from_numpy(effector).to(next(q.net.parameters()).device)
    return q.net(patch, eff, hand, held, fovea)


def refine(model: object, states: StateBatch, q_all: Tensor, cfg: RefineConfig) -> Refined | None:
    """The best pose about the ``cfg.candidates`` best lattice actions of ``q_all`` (the
    lattice's Q', masked actions at -inf), or None when the model has no deictic Q' or
    no action is allowed."""
    q = deictic_of(model)
    if q is None:
        return None
    finite = torch.isfinite(q_all)
    k = min(cfg.candidates, int(finite.sum()))
    if k == 0:
        return None
    top = torch.topk(q_all.masked_fill(~finite, float("-inf")), k).indices.tolist()
    effector, xy, theta = candidate_poses(q.lattice, top, cfg)
    values = score_poses(q, states, effector, xy, theta)
    best = int(values.argmax())
    name = q.lattice.effectors[int(effector[best])]
    action = Action(name, float(xy[best, 0]), float(xy[best, 1]), float(theta[best]))
    return Refined(action, float(values[best]), top[best // cfg.poses_per_candidate])
