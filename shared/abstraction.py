"""Deictic image mapping: the abstract action g_s(a) (Eq. 2) and state f_k(s) (Eq. 3).

g_s(a) = <crop(I, a_m), a_e>: an action is seen through the heightmap patch
centred on and aligned with its pose, plus its effector.

f_k(s) keeps the gripper state theta_t and, for k = 2, the patch of the pick
that put the current object in the hand (zeros when the hand is empty). This
is Eq. 3 with k - 1 = 1 remembered crop, taken at the last *successful* pick so
that a failed action while holding does not overwrite what is in the hand.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from shared.geometry import BilinearTaps, apply_taps, crop, crop_taps
from shared.heightmap import Heightmap, world_to_pixel
from shared.lattice import Action, Lattice

SUPPORTED_K = (1, 2)


@dataclass(frozen=True, eq=False)
class AbstractState:
    """f_k(s): gripper state, plus the held-object patch when k = 2."""

    hand: float
    """theta_t: 1.0 when the gripper holds something, 0.0 when it is empty."""
    held: NDArray[np.float32] | None
    """(crop, crop) patch of the pick that filled the hand (k = 2), else None."""

    def key(self) -> bytes:
        """Exact identity of the abstract state, for tabular checks."""
        held = b"" if self.held is None else np.ascontiguousarray(self.held).tobytes()
        return np.float64(self.hand).tobytes() + held


def lattice_taps(
    lattice: Lattice,
    shape: tuple[int, int],
    pixel_size: float,
    origin: tuple[float, float],
    crop_size: int,
    spacing: float = 1.0,
    poses: NDArray[np.integer] | None = None,
) -> BilinearTaps:
    """Taps of every (orientation, position) crop, in lattice pose order, or of the
    given ``poses`` only (flat pose indices, any shape: the same rows, without building
    the others). Samples lie ``spacing`` px apart: 1 for the patch, more for a foveated
    patch's context."""
    if poses is None:
        poses = np.arange(lattice.n_poses)
    flat = np.asarray(poses, dtype=np.int64).ravel()
    centers = world_to_pixel(lattice.positions.reshape(-1, 2)[flat], origin, pixel_size)
    thetas = lattice.thetas[flat // lattice.n_positions]
    taps = crop_taps(centers, thetas, crop_size, shape, spacing)
    tail = taps.pixel.shape[1:]
    shaped = (*np.shape(poses), *tail)
    return BilinearTaps(taps.pixel.reshape(shaped), taps.weight.reshape(shaped))


def action_patches(hm: Heightmap, lattice: Lattice, crop_size: int) -> NDArray[np.float32]:
    """(n_poses, crop, crop) patches; action i uses patch ``i % lattice.n_poses``."""
    taps = lattice_taps(lattice, hm.shape, hm.pixel_size, hm.origin, crop_size)
    return apply_taps(hm.data, taps)


def action_patch(hm: Heightmap, action: Action, crop_size: int) -> NDArray[np.float32]:
    """crop(I, a_m) for one action (the image part of Eq. 2's g_s(a))."""
    rc = world_to_pixel(np.array([action.x, action.y]), hm.origin, hm.pixel_size)
    return crop(hm.data, (float(rc[0]), float(rc[1])), action.theta, crop_size)


@dataclass
class HistoryTracker:
    """Builds f_k(s_t) step by step from observations and the actions taken."""

    k: int
    """History length of Eq. 3: 1 keeps the gripper state, 2 adds the held patch."""
    crop_size: int
    """Side of the deictic patch in pixels."""

    def __post_init__(self) -> None:
        if self.k not in SUPPORTED_K:
            raise ValueError(f"k must be one of {SUPPORTED_K}, got {self.k}")
        self._held: NDArray[np.float32] | None = None
        self._hand = 0.0

    def reset(self, hand: float) -> AbstractState:
        """Start an episode; the hand is assumed empty of anything we picked."""
        self._held = self._empty() if self.k == 2 else None
        self._hand = float(hand)
        return AbstractState(hand=float(hand), held=self._held)

    def step(self, before: Heightmap, action: Action, hand_after: float) -> AbstractState:
        """f_k(s_{t+1}) after executing ``action`` on the scene seen in ``before``."""
        grasped = action.effector == "pick" and self._hand <= 0.5 < hand_after
        if self.k == 2:
            if hand_after <= 0.5:
                self._held = self._empty()
            elif grasped:
                self._held = action_patch(before, action, self.crop_size)
        self._hand = float(hand_after)
        return AbstractState(hand=float(hand_after), held=self._held)

    def _empty(self) -> NDArray[np.float32]:
        return np.zeros((self.crop_size, self.crop_size), dtype=np.float32)
