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


def fovea_spacing(text: str) -> int:
    """An argparse type: 0 (no foveated patch) or a sample spacing >= 2."""
    v = int(non_negative_int(text))
    if v == 1:
        raise argparse.ArgumentTypeError("expected 0 (off) or a spacing >= 2, got 1")
    return v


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
    p.add_argument("--stage", type=positive_int, help="curriculum stage (default: the task's last)")
    p.add_argument(
        "--robot",
        choices=("floating", "ur5"),
        help="simulated tasks: floating gripper (default) or the UR5 twin, as on the robot",
    )
    p.add_argument(
        "--off-lattice",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="objects at continuous poses and yaws, as on a real table (docs/evaluation.md)",
    )


def task_options(a: argparse.Namespace) -> dict[str, object]:
    """Options for make_task from --split/--stage/--robot/--off-lattice; refused for tasks
    that lack them."""
    pairs = (
        ("split", a.split),
        ("stage", a.stage),
        ("robot", a.robot),
        ("off_lattice", getattr(a, "off_lattice", None)),
    )
    opts = {k: v for k, v in pairs if v is not None}
    if opts and a.task is not None and not TASKS[a.task].simulated:
        flags = " or ".join("--" + k.replace("_", "-") for k in opts)
        raise UsageError(f"{a.task} takes no {flags}")
    return opts


def shipped_checkpoint(task: str) -> Path:
    """The policy shipped for ``task`` (shared/policies); UsageError naming those there are."""
    from shared.policies import shipped_policy

    try:
        return shipped_policy(task)
    except LookupError as e:
        raise UsageError(str(e)) from None


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto (GPU if present), cpu or cuda")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")


def replay_precision(text: str) -> str:
    from shared.learning.replay import MAP_PRECISIONS

    if text not in MAP_PRECISIONS:
        raise argparse.ArgumentTypeError(f"expected one of {', '.join(MAP_PRECISIONS)}")
    return text


ON_OFF = "on/off"
"""A setting flag that is a switch: --x turns it on, --no-x off."""

SETTING_FLAGS: tuple[tuple[str, str, Any, str], ...] = (
    ("--episodes", "episodes", positive_int, "training episodes"),
    ("--k", "k", int, "abstract-state history (Eq. 3): 1 or 2"),
    ("--eval-every", "eval_every", non_negative_int, "episodes between greedy evals"),
    ("--eval-episodes", "eval_episodes", positive_int, "validation episodes per eval"),
    ("--eps-start", "eps_start", unit_float, "initial exploration rate"),
    ("--prioritized", "dqn.prioritized", ON_OFF, "prioritized replay (0.6, 0.4, 1e-6)"),
    ("--double", "dqn.double", ON_OFF, "double DQN targets"),
    ("--value-target", "dqn.value_target", ON_OFF, "targets r + gamma V'(f(s')) (paper §4)"),
    ("--batch-size", "dqn.batch_size", positive_int, "transitions per update"),
    ("--lr", "dqn.lr", positive_float, "Adam learning rate"),
    ("--replay-maps", "dqn.replay_maps", replay_precision, "float32, or float16: half the bytes"),
    ("--min-patch-height", "min_patch_height", non_negative_float, "height heuristic (m); 0: off"),
    ("--hand-mask", "hand_mask", ON_OFF, "only picks with an empty hand and places holding"),
    ("--eta", "hierarchy_eta", unit_float, "Q1'/Q2' hierarchy: share of positions Q2' sees"),
    ("--dense", "dense", ON_OFF, "exact dense evaluation (rotated lattice, valid convs)"),
    ("--symmetric", "symmetric", ON_OFF, "Q' invariant to a half turn of the patch (gripper)"),
    ("--fovea", "fovea", fovea_spacing, "M: also a foveated patch, samples M px apart (0: off)"),
    ("--curriculum", "curriculum", ON_OFF, "advance through the task's stages as each is solved"),
    ("--stage-threshold", "curriculum.threshold", unit_float, "watched success that ends a stage"),
    ("--stage-window", "curriculum.window", positive_int, "watched episodes in that window"),
    ("--last-stage", "curriculum.last_stage", positive_int, "stop the curriculum at this stage"),
    ("--stage-greedy-every", "curriculum.greedy_every", non_negative_int, "watch every n-th"),
    (
        "--off-lattice-from",
        "curriculum.off_lattice_from",
        non_negative_int,
        "objects off the lattice from this stage on (0: never)",
    ),
    ("--demos", "demos", non_negative_int, "oracle demonstration episodes per stage (DQfD)"),
    ("--demo-pretrain", "demo_pretrain", non_negative_int, "updates on demos before acting"),
    ("--demo-margin", "dqn.demo.margin", non_negative_float, "large-margin loss's margin l"),
    ("--demo-weight", "dqn.demo.weight", non_negative_float, "large-margin loss's weight; 0: off"),
    ("--stop-after", "stop_after", non_negative_int, "stop after n final-stage evals pass"),
    ("--stop-success", "stop_success", unit_float, "validation success they must reach"),
)
"""(flag, recipe setting it overrides, argparse type or ON_OFF, help)."""


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def add_train_options(t: argparse.ArgumentParser) -> None:
    """What a run learns and how: shared by ``train`` and ``learner``.

    Every setting defaults to the task's recipe (workers/recipes/, ``deictic
    recipes --task T``); a flag given on the command line overrides it.
    """
    t.add_argument("--task", type=task_name, required=True)
    t.add_argument("--algo", choices=("deictic", "dqn"), default="deictic")
    t.add_argument("--seed", type=non_negative_int, default=0, help="every random stream's root")
    t.add_argument("--out", type=Path, default=Path("runs/default"))
    add_recipe_option(t)
    group = t.add_argument_group("settings (default: the task's recipe; see deictic recipes)")
    for flag, setting, kind, text in SETTING_FLAGS:
        if kind == ON_OFF:
            group.add_argument(flag, action=argparse.BooleanOptionalAction, help=text)
        else:
            group.add_argument(flag, type=kind, help=f"{text} [{setting}]")
    t.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its last saved progress (one process)",
    )
    t.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    add_task_options(t)
    add_device(t)


def add_recipe_option(p: argparse.ArgumentParser) -> None:
    """``--recipe``: a named variant of the task's recipe (``deictic recipes --task T``
    lists them)."""
    p.add_argument(
        "--recipe",
        metavar="VARIANT",
        help="a named variant of the task's recipe (workers/recipes/<task>.<algo>.<variant>.toml)",
    )


def train_config(a: argparse.Namespace) -> TrainConfig:
    """The run's settings: the config defaults, then the recipe, then the flags given."""
    from workers.recipes import RecipeError, resolve

    given = {
        setting: getattr(a, _dest(flag))
        for flag, setting, _, _ in SETTING_FLAGS
        if getattr(a, _dest(flag), None) is not None
    }
    base = {
        "seed": a.seed,
        "out": a.out,
        "device": a.device,
        "threads": a.threads,
        "progress": not a.no_progress,
        "resume": getattr(a, "resume", False),
        "task_options": task_options(a),
    }
    try:
        return resolve(a.task, a.algo, given, base, a.recipe)
    except RecipeError as err:
        raise UsageError(str(err)) from err
