"""The cell's own success check, from depth alone (``deictic robot --label depth``).

Where a heightmap can tell whether an episode is solved, the cell needs neither
the simulator's ground truth nor an operator's keypress. Both rules read the
episode's first heightmap (the scene as reset) once, before the first pick, and
stop the run there with :class:`DepthJudgeError` when the scene is not one they
can judge; then they judge the heightmap after each step. The objects are the
blobs standing more than :data:`OBJECT_Z` off the table, 8-connected, of at least
:data:`MIN_AREA` (smaller ones are noise or flying pixels), and each blob's height
is its :data:`TOP_QUANTILE` quantile (robust to a few bad pixels).

- **stack-3, stack-4** (:func:`tower_judge`): the hand is empty and some blob
  stands at least the episode's cubes' heights together, less half the smallest:
  a tower of all n. One cube short is a whole cube lower. The cubes' heights are
  read off the first heightmap (every cube on the table), so sizes the policy
  never trained on are judged right.
- **cube-in-mug** (:func:`cube_in_mug_judge`): the hand is empty, no blob as
  tall as half the cube stands anywhere but in the mug's (the largest blob's)
  footprint, and the inside of the mug (the :data:`INSIDE_QUANTILE` quantile of
  what its wall encloses) stands higher than it did by half the cube: the cube went
  into the mug, not off the table nor against its side. A cube covers a
  quarter or so of the inside, so the quantile sees it where a median would not.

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
INSIDE_QUANTILE = 0.9
"""The quantile of the mug's inside taken as its height (a cube that covers a tenth
of it shows)."""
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


def label_components(
    mask: NDArray[np.bool_], diagonal: bool = True
) -> tuple[NDArray[np.int32], int]:
    """Connected components of ``mask`` (8-connected, or 4- without ``diagonal``):
    labels 1..n (0 off the mask), and n."""
    h, w = mask.shape
    big = np.iinfo(np.int32).max
    labels = np.where(mask, np.arange(1, h * w + 1, dtype=np.int32).reshape(h, w), big)
    around = [(dy, dx) for dy in (0, 1, 2) for dx in (0, 1, 2) if diagonal or 1 in (dy, dx)]
    while True:  # each pixel takes the least label around it, until none changes
        padded = np.pad(labels, 1, constant_values=big)
        least = labels.copy()
        for dy, dx in around:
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


Judge = Callable[[Heightmap, bool], bool]
"""Whether a heightmap after a step (and whether the hand holds something) shows the
episode solved."""
Rule = Callable[[Heightmap], Judge]
"""A task's depth rule: it reads an episode's first heightmap once (DepthJudgeError
when that scene is not one it can judge) and answers the episode's judge."""


def tower_judge(first: Heightmap, n: int) -> Judge:
    """The judge of an episode whose first heightmap ``first`` shows ``n`` cubes apart:
    solved when a tower of all ``n`` stands and the hand is empty."""
    cubes = blobs(first)
    if len(cubes) != n:
        raise DepthJudgeError(f"the first heightmap shows {len(cubes)} objects, not {n} cubes")
    heights = [c.top for c in cubes]
    needed = sum(heights) - min(heights) / 2

    def solved(now: Heightmap, holding: bool) -> bool:
        if holding:
            return False
        return max((b.top for b in blobs(now)), default=0.0) >= needed

    return solved


WALL_FRACTION = 0.8
"""A mug's wall: the pixels of its blob at least this fraction of its height."""


def _inside(mug: Blob, hm: Heightmap) -> NDArray[np.bool_]:
    """The inside of the mug ``mug``: what its wall (its tall pixels) encloses, 4-connected.
    A cube inside it is enclosed; one leaning on it from outside is not. Empty where the
    wall does not close."""
    wall = mug.mask & (hm.data >= WALL_FRACTION * mug.top)
    rows, cols = np.nonzero(mug.mask)
    r0, r1, c0, c1 = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
    open_ = np.pad(~wall[r0:r1, c0:c1], 1, constant_values=True)
    labels, _ = label_components(open_, diagonal=False)
    outside = np.unique(np.concatenate([labels[0], labels[-1], labels[:, 0], labels[:, -1]]))
    enclosed = open_ & ~np.isin(labels, outside)
    inside = np.zeros(hm.shape, bool)
    inside[r0:r1, c0:c1] = enclosed[1:-1, 1:-1]
    return inside


def cube_in_mug_judge(first: Heightmap) -> Judge:
    """The judge of an episode whose first heightmap ``first`` shows a mug (the largest
    blob) and a cube beside it: solved when the cube is in the mug, the hand empty."""
    start = blobs(first)
    if len(start) < 2:
        raise DepthJudgeError(
            f"the first heightmap shows {len(start)} objects, not a mug and a cube apart"
        )
    cube = start[1].top
    inside_then = _inside(start[0], first)
    then = (
        float(np.quantile(first.data[inside_then], INSIDE_QUANTILE)) if inside_then.any() else None
    )

    def solved(now: Heightmap, holding: bool) -> bool:
        if holding or then is None:
            return False  # held; or no closed wall at the start: the inside cannot be told
        found = blobs(now)
        if not found:
            return False
        mug, rest = found[0], found[1:]
        if any(b.top >= cube / 2 for b in rest):
            return False  # the cube (or something as tall) still stands outside the mug
        inside_now = _inside(mug, now)
        if not inside_now.any():
            return False  # no closed wall: the mug's inside cannot be told
        return float(np.quantile(now.data[inside_now], INSIDE_QUANTILE)) >= then + cube / 2

    return solved


def depth_rule(task: str) -> Rule:
    """The depth rule of ``task`` (ValueError, naming :data:`DEPTH_TASKS`, for others)."""
    if task in ("stack-3", "stack-4"):
        n = int(task.split("-")[1])
        return lambda first: tower_judge(first, n)
    if task == "cube-in-mug":
        return cube_in_mug_judge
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
        self.judge: Judge | None = None

    def reset(self, seed: int | None) -> None:
        self.resets.reset(seed)
        self.judge = None

    def started(self, hm: Heightmap) -> None:
        """Read the scene as reset, before the first pick: DepthJudgeError when it is not
        one the rule can judge (the wrong objects, or some missing)."""
        self.judge = self.rule(hm)

    def after_step(
        self, executed: bool, holding: bool, look: Callable[[], Heightmap]
    ) -> StepOutcome:
        if self.judge is None:
            raise RuntimeError("after_step() before the episode's first heightmap")
        inner = self.resets.after_step(executed, holding, look)
        solved = self.judge(look(), holding)
        return StepOutcome(1.0 if solved else 0.0, solved, solved, inner.held)
