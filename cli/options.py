"""Argument types and the options every ``deictic`` subcommand shares.

Bad usage raises :class:`UsageError` (one line, exit 2) or is refused by the
parser with exit 2; never a traceback.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from shared.tasks import TASKS

if TYPE_CHECKING:
    from workers.train import TrainConfig

EXIT_USAGE = 2


class UsageError(Exception):
    """A problem with what the user asked for; reported in one line, exit 2."""


class Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def number(
    cast: Callable[[str], float], what: str, low: float, high: float = math.inf
) -> Callable[[str], Any]:
    """An argparse type: ``cast`` the text and check low <= value <= high (NaN fails)."""

    def parse(text: str) -> Any:
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
        return v

    return parse


positive_int = number(int, "a positive integer", 1)
positive_float = number(float, "a number > 0", math.nextafter(0.0, 1.0))
non_negative_int = number(int, "an integer >= 0", 0)
unit_float = number(float, "a number in [0, 1]", 0.0, 1.0)
non_negative_float = number(float, "a number >= 0", 0.0)


def task_name(text: str) -> str:
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; known tasks: {', '.join(TASKS)}")
    return text


def existing_file(text: str) -> Path:
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return p


def add_task_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--split",
        choices=("train", "test", "pose-train", "pose-test"),
        help="generalisation split (simulated tasks; default train)",
    )
    p.add_argument("--stage", type=positive_int, help="curriculum stage (block-align: 1-8)")
    p.add_argument(
        "--robot",
        choices=("floating", "ur5"),
        help="simulated tasks: floating gripper (default) or the UR5 twin, as on the robot",
    )


def task_options(a: argparse.Namespace) -> dict[str, object]:
    """Options for make_task from --split/--stage; refused for tasks that lack them."""
    pairs = (("split", a.split), ("stage", a.stage), ("robot", a.robot))
    opts = {k: v for k, v in pairs if v is not None}
    if opts and a.task is not None and not TASKS[a.task].simulated:
        raise UsageError(f"{a.task} takes no {' or '.join('--' + k for k in opts)}")
    return opts


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto (GPU if present), cpu or cuda")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")


SETTING_FLAGS = {
    "episodes": "episodes",
    "k": "k",
    "eval_every": "eval_every",
    "eval_episodes": "eval_episodes",
    "eps_start": "eps_start",
    "min_patch_height": "min_patch_height",
    "hand_mask": "hand_mask",
    "eta": "hierarchy_eta",
    "dense": "dense",
    "prioritized": "dqn.prioritized",
    "double": "dqn.double",
    "value_target": "dqn.value_target",
    "batch_size": "dqn.batch_size",
    "lr": "dqn.lr",
    "curriculum": "curriculum",
    "stage_threshold": "curriculum.threshold",
    "stage_window": "curriculum.window",
    "last_stage": "curriculum.last_stage",
    "stage_greedy_every": "curriculum.greedy_every",
}
"""argparse destination -> recipe setting (workers.recipes) it overrides."""


def add_train_options(t: argparse.ArgumentParser) -> None:
    """What a run learns and how: shared by ``train`` and ``learner``.

    Every setting defaults to the task's recipe (workers/recipes/); a flag given
    on the command line overrides it.
    """
    on_off = argparse.BooleanOptionalAction
    t.add_argument("--task", type=task_name, required=True)
    t.add_argument("--algo", choices=("deictic", "dqn"), default="deictic")
    t.add_argument("--seed", type=non_negative_int, default=0, help="every random stream's root")
    t.add_argument("--out", type=Path, default=Path("runs/default"))
    r = t.add_argument_group("settings (default: the task's recipe; see deictic recipes)")
    r.add_argument("--episodes", type=positive_int)
    r.add_argument("--k", type=int, choices=(1, 2), help="abstract-state history (Eq. 3)")
    r.add_argument("--eval-every", type=non_negative_int, help="episodes between greedy evals")
    r.add_argument("--eval-episodes", type=positive_int, help="validation episodes per eval")
    r.add_argument("--eps-start", type=unit_float, help="initial exploration rate")
    r.add_argument("--prioritized", action=on_off, help="prioritized replay (0.6, 0.4, 1e-6)")
    r.add_argument("--double", action=on_off, help="double DQN targets")
    r.add_argument(
        "--value-target",
        action=on_off,
        help="targets r + gamma V'(f(s')) from a V' net trained on action-selection maxima",
    )
    r.add_argument("--batch-size", type=positive_int, help="transitions per update")
    r.add_argument("--lr", type=positive_float, help="Adam learning rate")
    r.add_argument(
        "--min-patch-height",
        type=non_negative_float,
        help="height heuristic: skip poses whose patch is below this (m); 0 is off",
    )
    r.add_argument(
        "--hand-mask",
        action=on_off,
        help="only picks with an empty hand and places holding (no no-op effector choices)",
    )
    r.add_argument(
        "--eta", type=unit_float, help="Q1'/Q2' hierarchy: fraction of positions Q2' examines"
    )
    r.add_argument(
        "--dense",
        action=on_off,
        help="exact dense evaluation of every action (rotated lattice, valid convolutions)",
    )
    r.add_argument(
        "--curriculum",
        action=on_off,
        help="advance through the task's stages (from --stage, default 1) as each is solved",
    )
    r.add_argument(
        "--stage-threshold",
        type=unit_float,
        help="watched success over the window that ends a stage",
    )
    r.add_argument("--stage-window", type=positive_int, help="episodes in that window")
    r.add_argument("--last-stage", type=positive_int, help="stop the curriculum at this stage")
    r.add_argument(
        "--stage-greedy-every",
        type=non_negative_int,
        help="every n-th episode is played greedily and only those fill the window; 0: all",
    )
    t.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_task_options(t)
    add_device(t)


def train_config(a: argparse.Namespace) -> TrainConfig:
    """The run's settings: the config defaults, then the recipe, then the flags given."""
    from workers.recipes import RecipeError, resolve

    given = {
        setting: getattr(a, dest)
        for dest, setting in SETTING_FLAGS.items()
        if getattr(a, dest, None) is not None
    }
    base = {
        "seed": a.seed,
        "out": a.out,
        "device": a.device,
        "threads": a.threads,
        "progress": not a.no_progress,
        "task_options": task_options(a),
    }
    try:
        return resolve(a.task, a.algo, given, base)
    except RecipeError as err:
        raise UsageError(str(err)) from err
