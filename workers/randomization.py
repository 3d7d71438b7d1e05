"""Domain randomisation of the training scenes (issue 27.6, docs/robustness.md).

What a run's training scenes vary beyond the task as defined: the acting task,
the oracle's demonstrations and the validation episodes that choose the
checkpoint all open the task with these options on top of the stage's
(``LearnerCore.scene_options``), while the checkpoint declares the task without
them, so evaluation and serving meet the nominal task unless told otherwise.

It randomises only over the training objects (their sizes, or the varied training
family of ``shared.tasks.families``) and clutter; the held-out families of
``objects="unseen"`` and of the final split stay unseen.
Off by default: a recipe turns an axis on (``randomize.*``), with its source.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from shared.settings import setting

MAX_SIZE_JITTER = 0.1
"""The most size jitter training may draw: every task's training objects scaled by at
most 10 % stay clear of its unseen family's sizes (``shared.tasks.families``: e.g. the
cube tasks' 40 mm cube against unseen sides of 26-34 and 46-54 mm, stack-rect's
25-30 mm short sides against 18-22 and 33-40 mm), so ``objects="unseen"`` stays unseen
by a randomised policy. The size axis is then tested beyond it (+-15 %)."""


@dataclass(frozen=True)
class Randomization:
    """The axes a run's training scenes randomise."""

    distractors: int = setting(0, flag="--dr-distractors", low=0)
    """Distractor bodies on every training table (``SimTaskConfig.distractors``)."""
    size_jitter: float = setting(0.0, flag="--dr-size-jitter", low=0.0, high=MAX_SIZE_JITTER)
    """Every training object's size times a factor uniform in [1 - s, 1 + s]
    (``SimTaskConfig.size_jitter``), at most :data:`MAX_SIZE_JITTER`."""
    objects: str = setting("nominal", flag="--dr-objects", choices=("nominal", "varied"))
    """The training objects: the task's own, or its varied training family
    (``SimTaskConfig.objects="varied"``; ``shared.tasks.families.VARIED_TASKS``)."""

    def __post_init__(self) -> None:
        if self.objects == "varied" and self.size_jitter:
            raise ValueError(
                "randomize.objects = 'varied' already varies the sizes: size jitter on top "
                "would reach the unseen families' (docs/robustness.md)"
            )

    def task_options(self) -> dict[str, Any]:
        """The task options of the axes turned on (none for the defaults)."""
        out: dict[str, Any] = {}
        if self.distractors:
            out["distractors"] = self.distractors
        if self.size_jitter:
            out["size_jitter"] = self.size_jitter
        if self.objects != "nominal":
            out["objects"] = self.objects
        return out
