"""Object families and size jitter: the "unseen objects" and "size ±s" axes, and the
varied training family.

Two robustness axes of issue 27 (docs/robustness.md, "Unseen objects" and "Size
jitter"), and one thing training may randomise over ("Varied objects"):

- ``SimTaskConfig.objects == "unseen"``: each episode's task objects are drawn from
  a generated family whose parameters no split uses (not train, test, or final).
  Every range below is disjoint from the task's training object and from the
  final split's family, so "unseen" and "final" stay different conditions. A
  family is a union of intervals; :func:`draw` picks an interval uniformly, then
  a value uniformly inside it.
- ``SimTaskConfig.objects == "varied"``: a training family around the task's
  training object, for domain randomisation; each range misses the unseen family's
  and the final split's, so a policy trained on it has still seen neither. Only the
  tasks that define one take it (:data:`VARIED_TASKS`).
- ``SimTaskConfig.size_jitter == s``: each object's size is multiplied by a factor
  drawn uniformly from [1 - s, 1 + s] (:func:`size_factor`), applied on top of
  whichever objects the episode drew, and clamped so that the face the jaws close
  across stays within :func:`widest_grasp` (each task says what gets a factor).

Neither axis draws from the episode's stream: their draws come from a child of it
(:func:`object_stream`), so a nominal episode's scene is bit for bit what it was,
and an episode under either axis keeps the nominal episode's poses wherever its
objects still fit them. The task modules import this one; it imports none of them
(a container is built through the task's own class).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple, TypeVar

import numpy as np

Box = tuple[float, float, float]
"""An upright box's sizes in metres: (along the jaw axis or short side, across, height)."""
Ranges = tuple[tuple[float, float], ...]
"""A family's parameter: a union of closed intervals."""
T = TypeVar("T")

OBJECT_SETS = ("nominal", "varied", "unseen")
"""``SimTaskConfig.objects``: the split's own objects, the varied training family, or
the held-out families below (defined here, where the command line reads them without
importing pybullet)."""
VARIED_TASKS = ("block-align", "cubes-in-row", "stack-3", "stack-4")
"""The tasks with a varied training family; the others refuse ``objects="varied"``."""
SIZE_JITTER_LIMIT = 0.5
"""``SimTaskConfig.size_jitter`` lies in [0, this): a factor stays above 1/2."""

GRASP_MARGIN = 0.015
"""Metres of the jaws' stroke left free around the widest grasped face."""

# -- cube tasks (cubes-in-row, stack-3, stack-4): the training cube is 40 mm a side --
CUBOID_ALONG: Ranges = ((0.026, 0.034), (0.046, 0.054))
"""Side along the jaw axis (x, the face grasped across): never the training 40 mm."""
CUBOID_ASPECT: Ranges = ((0.75, 0.85), (1.2, 1.35))
"""Side across the jaw axis over the side along it: never 1 (a cube)."""
CUBOID_HEIGHT: Ranges = ((0.028, 0.035), (0.045, 0.05))
"""Height: never the training 40 mm."""
CUBOID_TALL_FOOT = 0.03
"""Only a cuboid whose narrower side is at least this may take the taller heights: a
slender tall one, dropped on a tower, tips off it."""
VARIED_CUBOID_ALONG: Ranges = ((0.035, 0.045),)
"""The varied cube family's side along the jaw axis: about the training 40 mm, between
the unseen 26-34 and 46-54 mm."""
VARIED_CUBOID_ASPECT: Ranges = ((0.87, 1.15),)
"""Its side across over the side along: about a cube's 1, inside the unseen 0.85-1.2 gap."""
VARIED_CUBOID_HEIGHT: Ranges = ((0.036, 0.044),)
"""Its height: about the training 40 mm, between the unseen 28-35 and 45-50 mm."""

# -- stack-rect: training blocks have short sides 25-30 mm, long/short 1, 2, 3 or 4,
# heights 25-30 mm --
RECT_SHORT: Ranges = ((0.018, 0.022), (0.033, 0.04))
RECT_RATIO: Ranges = ((1.3, 1.7), (2.3, 2.7))
RECT_HEIGHT: Ranges = ((0.017, 0.022), (0.033, 0.038))
RECT_LONGEST = 0.09
"""Longest side of a stack-rect block (training's longest is 100 mm)."""

# -- cube-in-mug: training mugs have 12 sides, test mugs 12 or 8, final mugs 6, 7, 9, 10 --
CONTAINER_SIDES = (4, 5)
"""Wall polygons of the unseen containers: square and pentagonal bins."""
CONTAINER_RADIUS_ABOVE_WALL = (0.031, 0.045)
"""Inner apothem at the foot (outer apothem minus wall): fits the largest unseen cube."""
CONTAINER_WALL = (0.003, 0.008)
CONTAINER_HEIGHT = (0.05, 0.09)
CONTAINER_FLOOR = (0.005, 0.012)
CONTAINER_FLARE = (0.014, 0.024)
"""Tapered walls: the rim's apothem this much wider than the foot's, always."""
CONTAINER_LUG_REACH = (0.015, 0.03)
"""How far the one solid lug, where there is one, stands out from the wall."""
CONTAINER_LUG_SPAN = ((0.1, 0.3), (0.5, 0.7))
"""The lug's lower and upper edge, as fractions of the container's height."""
CONTAINER_LUG_THICKNESS = (0.015, 0.02)
UNSEEN_CUBE: Ranges = ((0.022, 0.026), (0.034, 0.038))
"""Cube side for cube-in-mug (training and every other split: 30 mm)."""

# -- peg-in-hole: the training peg is square, 25 mm, 60 mm tall, 4 mm clearance --
PEG_SECTIONS = ("rect", "round")
"""Cross-sections of unseen pegs; each fixture's hole has the peg's own section."""
PEG_SHORT: Ranges = ((0.018, 0.022),)
"""Short side of a rectangular peg."""
PEG_RATIO: Ranges = ((1.3, 1.7),)
"""Long over short side of a rectangular peg."""
PEG_DIAMETER: Ranges = ((0.02, 0.023), (0.028, 0.032))
"""Diameter of a round peg."""
PEG_HEIGHT: Ranges = ((0.045, 0.055), (0.065, 0.075))
PEG_CLEARANCE: Ranges = ((0.0028, 0.0034), (0.005, 0.0065))
"""Hole minus peg across each axis: never the training 4 mm."""

# -- block-align: training blocks are 25 x 50 x 25 mm (ratio 2), final blocks have
# ratios 1.3-1.7 or 2.4-3.0, short sides 20-40 mm, heights 20-35 mm; disks 20 mm radius --
ALIGN_FAMILIES: tuple[tuple[tuple[float, float], tuple[float, float]], ...] = (
    ((1.1, 1.25), (0.041, 0.048)),
    ((3.2, 3.8), (0.015, 0.019)),
)
"""(long/short ratio, short side) ranges, paired so the long side stays within 73 mm:
squat blocks broader than any final block, or slender ones thinner than any."""
ALIGN_HEIGHT: Ranges = ((0.014, 0.018), (0.037, 0.042))
DISK_RADIUS: Ranges = ((0.014, 0.017), (0.024, 0.028))
DISK_HEIGHT: Ranges = ((0.015, 0.02), (0.032, 0.038))
VARIED_ALIGN_RATIO: Ranges = ((1.75, 2.35),)
"""The varied block-align family's long over short side: about the training block's 2.0,
clear of the final split's 1.3-1.7 and 2.4-3.0 and the unseen 1.1-1.25 and 3.2-3.8."""
VARIED_ALIGN_SHORT = (0.02, 0.04)
"""Its short side, before the long-side cap (the unseen family's are 15-19 and 41-48 mm)."""
VARIED_ALIGN_LONGEST = 0.08
"""Its longest long side: the final split's cap, inside the 12 cm patch."""
VARIED_ALIGN_HEIGHT: Ranges = ((0.02, 0.035),)
"""Its height (the unseen family's are 14-18 and 37-42 mm)."""


def object_stream(rng: np.random.Generator, objects: str, jitter: float) -> np.random.Generator:
    """The generator an episode's unseen objects and size factors are drawn from: a child
    of the episode's ``rng`` (``Generator.spawn``), which leaves ``rng``'s state as it
    was, so the poses drawn after are a nominal episode's wherever the new sizes still
    fit them (paired scenes); ``rng`` itself, drawn from by nobody, with both axes off."""
    if objects == "nominal" and jitter <= 0:
        return rng
    return rng.spawn(1)[0]


def draw(rng: np.random.Generator, ranges: Ranges) -> float:
    """A value of a family's parameter: one of ``ranges`` uniformly, then uniformly in it."""
    lo, hi = ranges[int(rng.integers(len(ranges)))] if len(ranges) > 1 else ranges[0]
    return float(rng.uniform(lo, hi))


def widest_grasp(stroke: float) -> float:
    """The widest face the jaws may close across: the stroke less :data:`GRASP_MARGIN`."""
    return stroke - GRASP_MARGIN


def size_factor(rng: np.random.Generator, jitter: float) -> float:
    """A size multiplier uniform on [1 - jitter, 1 + jitter]; 1 without a draw at 0."""
    return float(rng.uniform(1 - jitter, 1 + jitter)) if jitter > 0 else 1.0


def jitter_box(
    rng: np.random.Generator, box: Box, jitter: float, widest: float, grasped: float
) -> Box:
    """``box`` scaled by one :func:`size_factor`, clamped so that ``grasped`` (the size
    of the face the jaws close across) stays within ``widest``, though never below
    1 - ``jitter`` (no family needs that at 0.15); ``box`` itself at 0."""
    if jitter <= 0:
        return box
    f = min(size_factor(rng, jitter), max(widest / grasped, 1 - jitter))
    return (box[0] * f, box[1] * f, box[2] * f)


def unseen_cuboid(rng: np.random.Generator) -> Box:
    """A cube task's cuboid (along the jaws, across, height), yaw 0 on the table."""
    along = draw(rng, CUBOID_ALONG)
    across = along * draw(rng, CUBOID_ASPECT)
    heights = CUBOID_HEIGHT if min(along, across) >= CUBOID_TALL_FOOT else CUBOID_HEIGHT[:1]
    return (along, across, draw(rng, heights))


def varied_cuboid(rng: np.random.Generator) -> Box:
    """A cuboid of the varied cube family (along the jaws, across, height), drawn apart."""
    along = draw(rng, VARIED_CUBOID_ALONG)
    return (along, along * draw(rng, VARIED_CUBOID_ASPECT), draw(rng, VARIED_CUBOID_HEIGHT))


def unseen_rect_block(rng: np.random.Generator) -> Box:
    """A stack-rect block (short side, long side, height)."""
    short = draw(rng, RECT_SHORT)
    long = min(short * draw(rng, RECT_RATIO), RECT_LONGEST)
    return (short, long, draw(rng, RECT_HEIGHT))


def unseen_container(rng: np.random.Generator, make: Callable[..., T]) -> T:
    """A cube-in-mug container: a square or pentagonal bin with tapered walls, no handle
    or one solid lug, built by ``make`` (the task's mug class) from keyword parameters
    named as its fields."""
    sides = int(rng.choice(CONTAINER_SIDES))
    wall = float(rng.uniform(*CONTAINER_WALL))
    handles = int(rng.integers(2))
    return make(
        name=f"unseen-{sides}",
        radius=wall + float(rng.uniform(*CONTAINER_RADIUS_ABOVE_WALL)),
        height=float(rng.uniform(*CONTAINER_HEIGHT)),
        wall=wall,
        floor=float(rng.uniform(*CONTAINER_FLOOR)),
        flare=float(rng.uniform(*CONTAINER_FLARE)),
        sides=sides,
        handles=handles,
        loop=False,
        reach=float(rng.uniform(*CONTAINER_LUG_REACH)),
        handle_span=(
            float(rng.uniform(*CONTAINER_LUG_SPAN[0])),
            float(rng.uniform(*CONTAINER_LUG_SPAN[1])),
        ),
        handle_thickness=float(rng.uniform(*CONTAINER_LUG_THICKNESS)),
    )


class PegSection(NamedTuple):
    """A peg's cross-section and the hole that takes it, in metres."""

    kind: str
    """'square' (training's), 'rect' or 'round'."""
    x: float
    """Side along the peg's own x (round: the diameter)."""
    y: float
    """Side along the peg's own y (round: the diameter)."""
    height: float
    clearance: float
    """Hole minus peg, across each axis (round: across the diameter)."""

    def scaled(self, f: float) -> PegSection:
        """The peg ``f`` times larger; the hole keeps the clearance."""
        return self._replace(x=self.x * f, y=self.y * f, height=self.height * f)

    @property
    def hole_half(self) -> tuple[float, float]:
        """Half sides of the hole along the fixture's x and y (round: the radius twice)."""
        return (self.x + self.clearance) / 2, (self.y + self.clearance) / 2


def unseen_peg(rng: np.random.Generator) -> PegSection:
    """A peg-in-hole peg: rectangular or round, with a clearance other than training's."""
    kind = str(rng.choice(PEG_SECTIONS))
    if kind == "rect":
        short = draw(rng, PEG_SHORT)
        x, y = short, short * draw(rng, PEG_RATIO)
    else:
        x = y = draw(rng, PEG_DIAMETER)
    return PegSection(kind, x, y, draw(rng, PEG_HEIGHT), draw(rng, PEG_CLEARANCE))


def unseen_align_block(rng: np.random.Generator) -> Box:
    """A block-align block (short side, long side, height), both blocks of an episode alike."""
    ratio, short = ALIGN_FAMILIES[int(rng.integers(len(ALIGN_FAMILIES)))]
    w = float(rng.uniform(*short))
    return (w, w * float(rng.uniform(*ratio)), draw(rng, ALIGN_HEIGHT))


def varied_align_block(rng: np.random.Generator) -> Box:
    """A block of the varied block-align family (short side, long side, height), both blocks
    of an episode alike: any size in the ranges above, at ratios about the training one."""
    ratio = draw(rng, VARIED_ALIGN_RATIO)
    hi = min(VARIED_ALIGN_SHORT[1], VARIED_ALIGN_LONGEST / ratio)
    short = float(rng.uniform(VARIED_ALIGN_SHORT[0], hi))
    return (short, short * ratio, draw(rng, VARIED_ALIGN_HEIGHT))


def unseen_disk(rng: np.random.Generator) -> tuple[float, float]:
    """A block-align disk (radius, height) for the disk stages."""
    return draw(rng, DISK_RADIUS), draw(rng, DISK_HEIGHT)
