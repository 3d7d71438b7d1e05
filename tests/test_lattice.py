"""SE(2) action lattices and the index <-> pose functions."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from shared.lattice import (
    Action,
    Lattice,
    LatticeIndex,
    action_to_index,
    compose,
    decompose,
    index_to_action,
    moved_action,
    relocate,
)


def test_paper_table_1_stage_8_has_26_9k_actions() -> None:
    lat = Lattice.grid(29, 29, 0.01, n_orientations=16)
    assert lat.size == 26_912
    assert np.allclose(lat.thetas[1] - lat.thetas[0], math.pi / 16)
    assert lat.thetas.max() < math.pi


def test_grid_runs_row_major_from_far_edge() -> None:
    lat = Lattice.grid(2, 3, 0.1)
    xy = lat.positions[0]
    assert np.allclose(xy[0], [-0.1, 0.05])  # far-left
    assert np.allclose(xy[2], [0.1, 0.05])  # far-right
    assert np.allclose(xy[3], [-0.1, -0.05])  # near-left


@given(st.integers(1, 6), st.integers(1, 6), st.integers(1, 5), st.data())
def test_index_round_trip(rows: int, cols: int, n_theta: int, data: st.DataObject) -> None:
    lat = Lattice.grid(rows, cols, 0.02, n_orientations=n_theta)
    i = data.draw(st.integers(0, lat.size - 1))
    assert compose(lat, decompose(lat, i)) == i
    assert action_to_index(lat, index_to_action(lat, i)) == i


def test_effector_major_order() -> None:
    lat = Lattice.grid(2, 2, 0.1, n_orientations=3)
    assert decompose(lat, 0) == LatticeIndex(0, 0, 0)
    assert decompose(lat, lat.n_poses) == LatticeIndex(1, 0, 0)
    assert index_to_action(lat, lat.n_poses).effector == "place"


def test_parallel_jaw_symmetry_and_off_lattice() -> None:
    lat = Lattice.grid(3, 3, 0.1, n_orientations=4)
    a = index_to_action(lat, 5)
    flipped = Action(a.effector, a.x, a.y, a.theta + math.pi)
    assert action_to_index(lat, flipped) == 5
    with pytest.raises(ValueError, match="not on the lattice"):
        action_to_index(lat, Action("pick", 0.05, 0.0, 0.0))
    with pytest.raises(IndexError):
        decompose(lat, lat.size)


def test_per_orientation_positions_and_dict_round_trip() -> None:
    pos = np.random.default_rng(0).random((2, 4, 2))
    lat = Lattice(pos, np.array([0.0, 1.0]))
    again = Lattice.from_dict(lat.to_dict())
    assert again.same_as(lat)
    assert index_to_action(lat, 6) == index_to_action(again, 6)
    assert np.allclose(index_to_action(lat, 6)[1:3], pos[1, 2])
    with pytest.raises(ValueError):
        Lattice(pos, np.array([0.0]))


@given(st.data())
def test_relocate_keeps_the_executed_pose_and_lands_within_half_a_step(data: st.DataObject) -> None:
    coarse = Lattice.grid(3, 3, 0.03, n_orientations=2)
    fine = Lattice.grid(9, 9, 0.01, n_orientations=8)
    index = data.draw(st.integers(0, coarse.size - 1))
    half = 0.015
    offset = tuple(data.draw(st.floats(-h, h)) for h in (half, half, math.pi / 4))
    was = moved_action(coarse, index, offset)  # type: ignore[arg-type]
    nearest, moved = relocate(coarse, fine, index, offset)  # type: ignore[arg-type]
    now = moved_action(fine, nearest, moved)
    assert now.effector == was.effector
    assert (now.x, now.y) == pytest.approx((was.x, was.y), abs=1e-9)
    assert math.cos(2 * (now.theta - was.theta)) == pytest.approx(1.0)  # the same modulo pi
    assert max(abs(moved[0]), abs(moved[1])) <= 0.005 + 1e-9
    assert abs(moved[2]) <= math.pi / 16 + 1e-9
    assert relocate(coarse, coarse, index, (0.0, 0.0, 0.0)) == (index, (0.0, 0.0, 0.0))
