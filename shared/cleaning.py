"""Heightmap cleaning: the one step between a stitched heightmap and a policy.

Used alike by the simulator's stitched path (``shared.tasks.sim_task``), the
policy server (``/v1/act`` with a validity mask) and the robot client
(``robot_client.loop``), so a policy sees the same kind of map wherever it runs
(docs/contracts.md, "Real-cell inputs"). Two passes, each a pure function of the
map and its mask:

1. **Outliers and flying pixels replaced.** A known cell with fewer than
   ``min_support`` known 8-neighbours within ``tolerance`` of its height is
   unsupported: a spike, a pit, or a flying pixel's intermediate height at an
   edge (those the stitcher's depth-step filter, ``stitch(max_jump)``, let
   through). Every flat surface at the 5 mm grid is at least two cells across,
   so it keeps its support; an unsupported cell takes the height of its known
   neighbour nearest its own, so a spike or pit takes the surface around it and
   a flying pixel one side of its step.
2. **Holes filled.** An unknown cell with at least ``min_known`` known
   8-neighbours takes the lowest of them (the "farthest from around" rule of
   the RealSense hole-filling filter), repeated ``passes`` times so holes close
   from their rims inward. A filled cell is always one neighbour's own height,
   so it never makes a ramp between a top and the table. Holes beside an object
   (occlusion shadows, which lie on the lower surface) take the lower side; a
   hole inside a top takes the top; a hole on a top's rim takes the table, so a
   dark object's edge shrinks rather than a shadow growing into an object.

Without a mask, 0 reads as table (the contract's ambiguity): only the first
pass can find a 0 that is not the table, where it is unsupported (a pit in a top).
Cells no pass could fill stay 0 and unknown.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

_OFFSETS = tuple((dr, dc) for dr in (-1, 0, 1) for dc in (-1, 0, 1) if (dr, dc) != (0, 0))


@dataclass(frozen=True)
class CleaningConfig:
    """How hard the cleaning step cleans (the defaults suit a 5 mm grid)."""

    tolerance: float = 0.004
    """Metres: neighbours within this of a cell's height support it (a little under a
    5 mm cell's height step on a 45 degree face, so a slope keeps its support)."""
    min_support: int = 2
    """Known 8-neighbours a cell needs within ``tolerance`` to stay known."""
    min_known: int = 4
    """Known 8-neighbours an unknown cell needs to be filled in a pass."""
    passes: int = 8
    """Fill passes: holes up to about twice this many cells across close."""


class Cleaned(NamedTuple):
    """A cleaned heightmap and what cleaning did."""

    data: NDArray[np.float32]
    """(H, W) float32 metres; cells still unknown are 0."""
    valid: NDArray[np.bool_]
    """(H, W) known cells after cleaning: observed and kept, or filled."""
    replaced: int
    """Unsupported cells (outliers, flying pixels) set to a neighbour's height."""
    filled: int
    """Cells filled from their neighbours."""


def unsupported(
    data: NDArray[np.float32], valid: NDArray[np.bool_], cfg: CleaningConfig
) -> NDArray[np.bool_]:
    """Known cells with fewer than ``min_support`` known neighbours near their height."""
    h, w = data.shape
    pd = np.pad(data, 1)
    pv = np.pad(valid, 1, constant_values=False)
    support = np.zeros((h, w), np.int8)
    tol = np.float32(cfg.tolerance)
    for dr, dc in _OFFSETS:
        sl = (slice(1 + dr, 1 + dr + h), slice(1 + dc, 1 + dc + w))
        support += (np.abs(pd[sl] - data) <= tol) & pv[sl]
    return valid & (support < cfg.min_support)


def replace_unsupported(
    data: NDArray[np.float32], valid: NDArray[np.bool_], cfg: CleaningConfig
) -> tuple[NDArray[np.float32], int]:
    """(data with each unsupported cell at its nearest-height known neighbour, count)."""
    bad = unsupported(data, valid, cfg)
    if not bad.any():
        return data, 0
    h, w = data.shape
    rows, cols = np.nonzero(bad)
    pd = np.pad(data, 1)
    pv = np.pad(valid, 1, constant_values=False)
    vals = np.stack([pd[rows + 1 + dr, cols + 1 + dc] for dr, dc in _OFFSETS], axis=1)
    known = np.stack([pv[rows + 1 + dr, cols + 1 + dc] for dr, dc in _OFFSETS], axis=1)
    gap = np.where(known, np.abs(vals - data[rows, cols][:, None]), np.inf)
    pick = gap.argmin(axis=1)
    has = known.any(axis=1)
    out = data.copy()
    out[rows[has], cols[has]] = vals[np.arange(len(rows)), pick][has]
    return out, int(has.sum())


def fill_holes(
    data: NDArray[np.float32], valid: NDArray[np.bool_], cfg: CleaningConfig
) -> tuple[NDArray[np.float32], NDArray[np.bool_], int]:
    """Close holes from their rims: (data, valid, cells filled)."""
    h, w = data.shape
    if valid.all():
        return data, valid, 0
    # Padded once, updated in place: each pass touches only the holes' cells.
    pd = np.pad(data, 1).ravel()
    pv = np.pad(valid, 1, constant_values=False).ravel()
    pad_w = w + 2
    steps = np.array([dr * pad_w + dc for dr, dc in _OFFSETS], dtype=np.intp)
    holes = np.flatnonzero(~valid)
    at = (holes // w + 1) * pad_w + holes % w + 1
    filled = 0
    for _ in range(cfg.passes):
        idx = at[:, None] + steps[None, :]
        known = pv[idx]
        ok = known.sum(axis=1) >= cfg.min_known
        if not ok.any():
            break
        fill = at[ok]
        pd[fill] = np.where(known[ok], pd[idx[ok]], np.inf).min(axis=1)
        pv[fill] = True
        filled += int(ok.sum())
        at = at[~ok]
        if at.size == 0:
            break
    out_d = pd.reshape(h + 2, pad_w)[1:-1, 1:-1].copy()
    out_v = pv.reshape(h + 2, pad_w)[1:-1, 1:-1].copy()
    return out_d, out_v, filled


def clean_heightmap(
    data: NDArray[np.floating],
    valid: NDArray[np.bool_] | None = None,
    cfg: CleaningConfig = CleaningConfig(),
) -> Cleaned:
    """The cleaned copy of heightmap ``data`` (module docstring); ``valid`` marks the
    observed cells, None reads every cell (0 included) as observed."""
    d = np.asarray(data, dtype=np.float32)
    if d.ndim != 2:
        raise ValueError(f"heightmap must be 2-D, got shape {d.shape}")
    v = np.ones(d.shape, bool) if valid is None else np.asarray(valid, dtype=bool)
    if v.shape != d.shape:
        raise ValueError(f"mask shape {v.shape} differs from the heightmap's {d.shape}")
    d = np.where(v, d, np.float32(0.0)).astype(np.float32)
    d, replaced = replace_unsupported(d, v, cfg)
    d, v, filled = fill_holes(d, v, cfg)
    return Cleaned(np.where(v, d, np.float32(0.0)).astype(np.float32), v, replaced, filled)
