"""The cell's own success check, from depth alone (``deictic robot --label depth``).

Where a heightmap can tell whether an episode is solved, the cell needs neither
the simulator's ground truth nor an operator's keypress. Both rules read the
episode's first heightmap (the scene as reset) and the one after each step; the
objects are the blobs standing more than :data:`OBJECT_Z` off the table, 8-connected,
of at least :data:`MIN_AREA` (smaller ones are noise or flying pixels), and each
blob's height is its :data:`TOP_QUANTILE` quantile (robust to a few bad pixels).

- **stack-3, stack-4** (:func:`tower_solved`): the hand is empty and some blob
  stands at least the episode's cubes' heights together, less half the smallest:
  a tower of all n. One cube short is a whole cube lower. The cubes' heights are
  read off the first heightmap (every cube on the table), so sizes the policy
  never trained on are judged right.
- **cube-in-mug** (:func:`cube_in_mug_solved`): the hand is empty, no blob as
  tall as half the cube stands anywhere but in the mug's (the largest blob's)
  footprint, and the inside of the mug stands higher than it did by half the
  cube: the cube went into the mug, not off the table.

Other tasks are not judged from depth: block-align's and peg-in-hole's success
is a matter of millimetres and degrees that a stitched heightmap does not
resolve reliably, and cubes-in-row's and stack-rect's rules count poses, not
heights. :data:`DEPTH_TASKS` lists those that are. The rules assume the task's
objects alone on the table (no distractors).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from robot_client.loop import Episodes, StepOutcome
from shared.heightmap import Heightmap

OBJECT_Z = 0.005
"""Metres off the table above which a pixel belongs to an object."""
MIN_AREA = 1e-4
"""Square metres (1 cm²) a blob must cover to count as an object."""
TOP_QUANTILE = 0.95
"""The quantile of a blob's heights taken as its height."""
DEPTH_TASKS = ("stack-3", "stack-4", "cube-in-mug")
"""The tasks whose success :class:`DepthEpisodes` judges from depth."""


class DepthJudgeError(RuntimeError):
    """The first heightmap of an episode does not show what the rule needs."""


@dataclass(frozen=True)
class Blob:
    """One object's footprint in a heightmap."""

    mask: NDArray[np.bool_]
    area: float
    """Square metres."""
    top: float
    """Its height (the :data:`TOP_QUANTILE` of its pixels), metres."""


def label_components(mask: NDArray[np.bool_]) -> tuple[NDArray[np.int32], int]:
    """8-connected components of ``mask``: labels 1..n (0 off the mask), and n."""
    h, w = mask.shape
    big = np.iinfo(np.int32).max
    labels = np.where(mask, np.arange(1, h * w + 1, dtype=np.int32).reshape(h, w), big)
    while True:  # each pixel takes the least label around it, until none changes
        padded = np.pad(labels, 1, constant_values=big)
        least = labels.copy()
        for dy in (0, 1, 2):
            for dx in (0, 1, 2):
                np.minimum(least, padded[dy : dy + h, dx : dx + w], out=least)
        least = np.where(mask, least, big)
        if np.array_equal(least, labels):
            break
        labels = least
    roots, dense = np.unique(labels[mask], return_inverse=True)
    out = np.zeros((h, w), np.int32)
    out[mask] = dense.astype(np.int32) + 1
    return out, len(roots)


def blobs(hm: Heightmap) -> list[Blob]:
    """The objects standing on the table in ``hm``, largest first."""
    labels, n = label_components(hm.data > OBJECT_Z)
    px = hm.pixel_size**2
    found = []
    for i in range(1, n + 1):
        mask = labels == i
        area = float(mask.sum()) * px
        if area >= MIN_AREA:
            found.append(Blob(mask, area, float(np.quantile(hm.data[mask], TOP_QUANTILE))))
    return sorted(found, key=lambda b: -b.area)


def tower_solved(first: Heightmap, now: Heightmap, n: int, holding: bool) -> bool:
    """Whether ``now`` shows a tower of all ``n`` cubes that ``first`` shows apart."""
    cubes = blobs(first)
    if len(cubes) != n:
        raise DepthJudgeError(f"the first heightmap shows {len(cubes)} objects, not {n} cubes")
    if holding:
        return False
    heights = [c.top for c in cubes]
    tallest = max((b.top for b in blobs(now)), default=0.0)
    return tallest >= sum(heights) - min(heights) / 2


def _inside(mug: NDArray[np.bool_], hm: Heightmap) -> NDArray[np.bool_]:
    """The inner half (by radius) of the mug's footprint ``mug``."""
    rows, cols = np.nonzero(mug)
    cy, cx = rows.mean(), cols.mean()
    radius = np.sqrt(mug.sum() / np.pi)
    yy, xx = np.mgrid[: hm.shape[0], : hm.shape[1]]
    return (yy - cy) ** 2 + (xx - cx) ** 2 <= (radius / 2) ** 2


def cube_in_mug_solved(first: Heightmap, now: Heightmap, holding: bool) -> bool:
    """Whether the cube ``first`` shows beside the mug is in the mug in ``now``."""
    start = blobs(first)
    if len(start) < 2:
        raise DepthJudgeError(
            f"the first heightmap shows {len(start)} objects, not a mug and a cube apart"
        )
    cube = start[1].top
    if holding:
        return False
    found = blobs(now)
    if not found:
        return False
    mug, rest = found[0], found[1:]
    if any(b.top >= cube / 2 for b in rest):
        return False  # the cube (or something as tall) still stands outside the mug
    floor_then = float(np.median(first.data[_inside(start[0].mask, first)]))
    floor_now = float(np.median(now.data[_inside(mug.mask, now)]))
    return floor_now >= floor_then + cube / 2


Rule = Callable[[Heightmap, Heightmap, bool], bool]


def depth_rule(task: str) -> Rule:
    """The depth rule of ``task`` (ValueError, naming :data:`DEPTH_TASKS`, for others)."""
    if task in ("stack-3", "stack-4"):
        n = int(task.split("-")[1])
        return lambda first, now, holding: tower_solved(first, now, n, holding)
    if task == "cube-in-mug":
        return cube_in_mug_solved
    raise ValueError(
        f"{task}'s success is not judged from depth; --label depth takes {', '.join(DEPTH_TASKS)}"
    )


class DepthEpisodes:
    """Episodes that ``resets`` sets up and steps (the twin's, which settles its scene
    and tracks what its fingers hold; or the operator's, who then only resets), and
    whose success the task's depth rule judges (reward 1 when solved, and the
    episode ends; else it runs to the cell's step limit)."""

    def __init__(self, task: str, resets: Episodes) -> None:
        self.rule = depth_rule(task)
        self.resets = resets
        self.first: Heightmap | None = None

    def reset(self, seed: int | None) -> None:
        self.resets.reset(seed)
        self.first = None

    def started(self, hm: Heightmap) -> None:
        self.first = hm

    def after_step(
        self, executed: bool, holding: bool, look: Callable[[], Heightmap]
    ) -> StepOutcome:
        if self.first is None:
            raise RuntimeError("after_step() before the episode's first heightmap")
        inner = self.resets.after_step(executed, holding, look)
        solved = self.rule(self.first, look(), holding)
        return StepOutcome(1.0 if solved else 0.0, solved, solved, inner.held)
