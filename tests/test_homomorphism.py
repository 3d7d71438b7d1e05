"""The deictic mapping is an MDP homomorphism on grid-disk (paper §6, Theorems 1-2).

We enumerate every state of grid-disk-3, solve the underlying MDP by value
iteration (discounted, no time limit), and check that Q*(s, a) is the same for
all (s, a) sharing (f(s), g_s(a)); then that value iteration on the induced
abstract MDP gives the same values. A 1x1 crop cannot see the neighbouring
disk, so the same check must fail for it.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pytest

from shared.abstraction import AbstractState, action_patch, action_patches
from shared.heightmap import Heightmap
from shared.lattice import index_to_action
from shared.tasks.grid_disk import (
    GridDisk,
    GridDiskConfig,
    GridState,
    all_states,
    render,
    transition,
)

GAMMA = 0.9
TERMINAL = -1


@dataclass(frozen=True)
class Underlying:
    """The underlying MDP over (grid state, held patch) states, as arrays."""

    abstract_state: list[bytes]
    """key of f_k(s) per state."""
    abstract_action: list[list[bytes]]
    """key of g_s(a) per state and action."""
    nxt: np.ndarray
    """(S, A) next-state index, TERMINAL when the episode ends."""
    reward: np.ndarray
    """(S, A) rewards."""


def build(cfg: GridDiskConfig, k: int, crop_size: int) -> Underlying:
    env = GridDisk(cfg)
    lattice = env.lattice
    zeros = np.zeros((crop_size, crop_size), np.float32)

    def heightmap(g: GridState) -> Heightmap:
        return Heightmap(render(g, cfg), env.pixel_size, env.origin)

    # With k = 2 the state carries the patch of the pick that filled the hand.
    starts = [(g, zeros.tobytes()) for g in all_states(cfg) if not g.holding]
    index: dict[tuple[GridState, bytes], int] = {}
    order: list[tuple[GridState, bytes]] = []
    frontier = list(starts) if k == 2 else [(g, b"") for g in all_states(cfg)]
    while frontier:
        s = frontier.pop()
        if s in index:
            continue
        index[s] = len(order)
        order.append(s)
        g, held = s
        hm = heightmap(g)
        for i in range(lattice.size):
            a = index_to_action(lattice, i)
            cell = env.cell_of(a)
            assert cell is not None
            out = transition(g, a.effector, cell, cfg.vertical)
            if not out.terminated:
                frontier.append(
                    (out.state, _next_held(k, g, out.state, held, hm, a, crop_size, zeros))
                )

    S, A = len(order), lattice.size
    nxt = np.full((S, A), TERMINAL)
    reward = np.zeros((S, A))
    fs: list[bytes] = []
    ga: list[list[bytes]] = []
    for si, (g, held) in enumerate(order):
        hm = heightmap(g)
        patches = action_patches(hm, lattice, crop_size)
        held_arr = np.frombuffer(held, np.float32).reshape(crop_size, crop_size) if k == 2 else None
        fs.append(AbstractState(1.0 if g.holding else 0.0, held_arr).key())
        row = []
        for i in range(A):
            a = index_to_action(lattice, i)
            # Eq. 2: g_s(a) = <crop(I, a_m), a_e>
            row.append(patches[i % lattice.n_poses].tobytes() + a.effector.encode())
            cell = env.cell_of(a)
            assert cell is not None
            out = transition(g, a.effector, cell, cfg.vertical)
            reward[si, i] = out.reward
            if not out.terminated:
                key = (
                    out.state,
                    _next_held(k, g, out.state, held, hm, a, crop_size, zeros) if k == 2 else b"",
                )
                nxt[si, i] = index[key]
        ga.append(row)
    return Underlying(fs, ga, nxt, reward)


def _next_held(k, g, g2, held, hm, a, crop_size, zeros) -> bytes:  # type: ignore[no-untyped-def]
    if k != 2:
        return b""
    if not g2.holding:
        return zeros.tobytes()
    if not g.holding and a.effector == "pick":
        return action_patch(hm, a, crop_size).tobytes()
    return held


def value_iteration(nxt: np.ndarray, reward: np.ndarray, gamma: float = GAMMA) -> np.ndarray:
    """Q* of a deterministic MDP whose TERMINAL successor has value 0."""
    q = np.zeros(reward.shape)
    for _ in range(2000):
        v = np.append(q.max(axis=1), 0.0)  # index -1 is the terminal state
        q_new = reward + gamma * v[nxt]
        if np.abs(q_new - q).max() < 1e-13:
            return q_new
        q = q_new
    raise AssertionError("value iteration did not converge")


@dataclass(frozen=True)
class Check:
    q_spread: float
    """Largest difference of Q* within one (f(s), g_s(a)) class."""
    inconsistent: int
    """Classes whose members disagree on reward or next abstract state (Eqs. 5-6)."""
    abstract_error: float
    """Largest |Q'*(f(s), g_s(a)) - Q*(s, a)| from the abstract MDP's value iteration."""


def check(cfg: GridDiskConfig, k: int, crop_size: int) -> Check:
    m = build(cfg, k, crop_size)
    q = value_iteration(m.nxt, m.reward)
    S, A = q.shape
    classes: dict[tuple[bytes, bytes], list[tuple[int, int]]] = {}
    for s in range(S):
        for a in range(A):
            classes.setdefault((m.abstract_state[s], m.abstract_action[s][a]), []).append((s, a))
    spread = max(float(np.ptp([q[s, a] for s, a in members])) for members in classes.values())

    # The induced abstract MDP: one state per f(s), one action per class.
    a_states = sorted(set(m.abstract_state))
    sid = {key: i for i, key in enumerate(a_states)}
    cls_keys = list(classes)
    inconsistent = 0
    a_next = np.full(len(cls_keys), TERMINAL)
    a_reward = np.zeros(len(cls_keys))
    owner = np.zeros(len(cls_keys), dtype=int)
    for c, key in enumerate(cls_keys):
        outcomes = {
            (m.reward[s, a], -1 if m.nxt[s, a] == TERMINAL else sid[m.abstract_state[m.nxt[s, a]]])
            for s, a in classes[key]
        }
        inconsistent += len(outcomes) > 1
        r, n = next(iter(outcomes))
        a_reward[c], a_next[c], owner[c] = r, n, sid[key[0]]
    # Abstract value iteration: V'(s') is the max over the classes available in s'.
    qa = np.zeros(len(cls_keys))
    for _ in range(2000):
        v = np.full(len(a_states) + 1, -np.inf)
        np.maximum.at(v, owner, qa)
        v[-1] = 0.0
        qa_new = a_reward + GAMMA * v[a_next]
        if np.abs(qa_new - qa).max() < 1e-13:
            break
        qa = qa_new
    cls_index = {key: c for c, key in enumerate(cls_keys)}
    err = max(
        abs(qa_new[cls_index[(m.abstract_state[s], m.abstract_action[s][a])]] - q[s, a])
        for s in range(S)
        for a in range(A)
    )
    return Check(spread, inconsistent, float(err))


@pytest.mark.parametrize("k", [1, 2])
def test_deictic_mapping_is_a_homomorphism_on_grid_disk_3(k: int) -> None:
    res = check(GridDiskConfig(size=3), k=k, crop_size=9)
    assert res.q_spread < 1e-9
    assert res.inconsistent == 0
    assert res.abstract_error < 1e-9


def test_homomorphism_with_vertical_adjacency() -> None:
    res = check(GridDiskConfig(size=3, vertical=True), k=1, crop_size=9)
    assert res.q_spread < 1e-9 and res.inconsistent == 0 and res.abstract_error < 1e-9


def test_values_are_the_expected_ones() -> None:
    m = build(GridDiskConfig(size=3), 1, 9)
    q = value_iteration(m.nxt, m.reward)
    v = q.max(axis=1)
    holding = np.array([s.startswith(np.float64(1.0).tobytes()) for s in m.abstract_state])
    np.testing.assert_allclose(v[holding], 1.0)  # place beside the other disk
    np.testing.assert_allclose(v[~holding], GAMMA)  # pick, then place


def test_a_one_pixel_crop_breaks_the_homomorphism() -> None:
    """The broken twin: a 1x1 patch cannot see whether a place is beside a disk."""
    res = check(GridDiskConfig(size=3), k=1, crop_size=1)
    assert res.q_spread > 0.1
    assert res.inconsistent > 0
