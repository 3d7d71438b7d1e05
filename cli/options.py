"""Argument types and the options every ``deictic`` subcommand shares.

Bad usage raises :class:`UsageError` (one line, exit 2) or is refused by the
parser with exit 2; never a traceback.
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from shared.sim.sensor import SENSORS
from shared.tasks import TASKS
from shared.tasks.families import OBJECT_SETS, SIZE_JITTER_LIMIT, VARIED_TASKS

if TYPE_CHECKING:
    from workers.config import TrainConfig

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
size_jitter = number(
    float, f"a fraction in [0, {SIZE_JITTER_LIMIT})", 0.0, math.nextafter(SIZE_JITTER_LIMIT, 0.0)
)


def task_name(text: str) -> str:
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; known tasks: {', '.join(TASKS)}")
    return text


def existing_file(text: str) -> Path:
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return p


SEALED = (
    "split 'final' is sealed: only benchmarks/release.py reads it, through deictic robot "
    "(docs/evaluation.md)"
)
"""What every command but the release benchmark's ``deictic robot`` says to ``final``."""


def split_name(text: str, sealed: bool = True) -> str:
    """An argparse type: a simulated task's split; ``final`` is refused while ``sealed``."""
    from shared.tasks.base import SPLITS

    if text == "final" and sealed:
        raise argparse.ArgumentTypeError(SEALED)
    if text not in SPLITS:
        raise argparse.ArgumentTypeError(f"unknown split {text!r}; choose from {', '.join(SPLITS)}")
    return text


def stream_name(text: str) -> str:
    """An argparse type: an episode seed stream; ``final`` is sealed like its split."""
    from shared.seeding import STREAMS

    if text == "final":
        raise argparse.ArgumentTypeError(SEALED.replace("split", "stream", 1))
    if text not in STREAMS:
        raise argparse.ArgumentTypeError(
            f"unknown stream {text!r}; choose from {', '.join(STREAMS)}"
        )
    return text


def release_options(split: str | None, environ: Mapping[str, str]) -> dict[str, object]:
    """The task options that unseal ``--split final`` for ``deictic robot``: the release key
    from ``DEICTIC_RELEASE_KEY`` (set by benchmarks/release.py), checked against this
    tree's code hash; UsageError without it. Empty for every other split."""
    from shared.code_hash import RELEASE_KEY_ENV, SealedSplit, check_release_key

    if split != "final":
        return {}
    key = environ.get(RELEASE_KEY_ENV)
    try:
        check_release_key(key)
    except SealedSplit as e:
        raise UsageError(str(e)) from None
    return {"release_key": key}


SIM_CHOICES = (
    (
        "--robot",
        ("floating", "ur5"),
        "simulated tasks: floating gripper (default) or the UR5 twin, as on the robot",
    ),
    (
        "--observation",
        ("fast", "stitched"),
        "simulated tasks: orthographic heightmap (default) or four stitched depth views",
    ),
    (
        "--sensor",
        tuple(SENSORS),
        "depth sensor model of --observation stitched (docs/sensor.md; calibration: "
        "docs/robustness.md; default none)",
    ),
)
"""The simulated tasks' options that are one of a few names: (flag, choices, help)."""


def add_axis_options(p: argparse.ArgumentParser, who: str, default: str) -> None:
    """Issue 27's scene axes, ``--distractors``, ``--size-jitter`` and ``--objects``
    (docs/robustness.md), their help naming ``who`` takes them and ``default``."""
    p.add_argument(
        "--distractors",
        type=non_negative_int,
        metavar="N",
        help=f"{who}: N distractor objects on the table that the gripper can grasp, push and "
        f"knock over (docs/robustness.md); default {default}",
    )
    p.add_argument(
        "--size-jitter",
        type=size_jitter,
        metavar="S",
        help=f"{who}: every object's size times a factor drawn per episode from [1 - S, 1 + S], "
        f"e.g. 0.15 for ±15 %% (docs/robustness.md); default {default}",
    )
    p.add_argument(
        "--objects",
        choices=OBJECT_SETS,
        help=f"{who}: the split's own objects (nominal), a varied training family around "
        f"them (varied; {', '.join(VARIED_TASKS)}) or, unseen, objects from held-out "
        f"generated families (docs/robustness.md); default {default}",
    )


def add_task_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--split",
        type=split_name,
        help="generalisation split: train, test, pose-train or pose-test (simulated tasks; "
        "default train; final is sealed)",
    )
    p.add_argument("--stage", type=positive_int, help="curriculum stage (default: the task's last)")
    p.add_argument(
        "--off-lattice",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="objects at continuous poses and yaws, as on a real table (docs/evaluation.md)",
    )
    add_axis_options(p, "simulated tasks", "none (0, nominal)")
    for flag, choices, text in SIM_CHOICES:
        p.add_argument(flag, choices=choices, help=text)


def task_options(a: argparse.Namespace) -> dict[str, object]:
    """Options for make_task from --split/--stage/--robot/--off-lattice/--distractors/
    --size-jitter/--observation/--sensor/--objects; refused for tasks that lack them."""
    pairs = (
        ("split", a.split),
        ("stage", a.stage),
        ("robot", a.robot),
        ("off_lattice", getattr(a, "off_lattice", None)),
        ("distractors", getattr(a, "distractors", None)),
        ("size_jitter", getattr(a, "size_jitter", None)),
        ("observation", getattr(a, "observation", None)),
        ("sensor", getattr(a, "sensor", None)),
        ("objects", getattr(a, "objects", None)),
    )
    opts = {k: v for k, v in pairs if v is not None}
    if opts and a.task is not None and not TASKS[a.task].simulated:
        flags = " or ".join("--" + k.replace("_", "-") for k in opts)
        raise UsageError(f"{a.task} takes no {flags}")
    return opts


def shipped_checkpoint(task: str) -> Path:
    """The policy shipped for ``task`` (shared/shipped_policies); UsageError naming those
    there are."""
    from shared.shipped_policies import shipped_policy

    try:
        return shipped_policy(task)
    except LookupError as e:
        raise UsageError(str(e)) from None


def add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto (GPU if present), cpu or cuda")
    p.add_argument("--threads", type=positive_int, default=1, help="torch CPU threads")


def setting_flags() -> list[Any]:
    """The recipe settings that have a flag (workers.config.TrainConfig's fields)."""
    from workers.recipes import setting_specs

    return [s for s in setting_specs().values() if s.meta.flag or s.meta.switch]


def add_config_flags(p: argparse.ArgumentParser, cls: type) -> None:
    """A flag for each flagged setting of config ``cls`` that is not a recipe setting (the
    learner's cadence), with the field's default and docstring."""
    from shared.settings import own_flags

    for spec in own_flags(cls):
        if spec.kind is bool:
            action = argparse.BooleanOptionalAction
            p.add_argument(str(spec.meta.flag), action=action, default=spec.default, help=spec.help)
            continue
        kind = _argument_type(spec)
        p.add_argument(str(spec.meta.flag), type=kind, default=spec.default, help=spec.help)


def _flag(spec: Any) -> str:
    return str(spec.meta.switch or spec.meta.flag)


def _dest(flag: str) -> str:
    return flag.lstrip("-").replace("-", "_")


def _argument_type(spec: Any) -> Callable[[str], Any]:
    """An argparse type from a setting's own parser (its ValueError is the message)."""

    def parse(text: str) -> Any:
        try:
            return spec.parse(text)
        except ValueError as e:
            raise argparse.ArgumentTypeError(str(e)) from None

    return parse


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
    for spec in setting_flags():
        text = f"{spec.help} [{spec.name}]"
        if spec.kind is bool or spec.meta.switch:
            group.add_argument(_flag(spec), action=argparse.BooleanOptionalAction, help=text)
        else:
            group.add_argument(_flag(spec), type=_argument_type(spec), help=text)
    t.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --out from its saved state (state.safetensors)",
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
        spec.name: getattr(a, _dest(_flag(spec)))
        for spec in setting_flags()
        if getattr(a, _dest(_flag(spec)), None) is not None
    }
    options = task_options(a)
    if options.get("objects") == "unseen":  # held out, as the final split is
        raise UsageError(
            "--objects unseen is held out for evaluation: no run trains on it (docs/robustness.md)"
        )
    base = {
        "seed": a.seed,
        "out": a.out,
        "device": a.device,
        "threads": a.threads,
        "progress": not a.no_progress,
        "resume": getattr(a, "resume", False),
        "task_options": options,
    }
    try:
        return resolve(a.task, a.algo, given, base, a.recipe)
    except (RecipeError, ValueError) as err:  # a bad recipe, or settings that contradict
        raise UsageError(str(err)) from err


def add_refine(p: argparse.ArgumentParser, default: str | None = "off") -> None:
    """``--refine``: the best answer searched between lattice poses
    (``shared.learning.configs.RefineConfig``); ``default`` None leaves it to the
    settings (``deictic serve``: DEICTIC_REFINE, else off)."""

    def spec(text: str) -> str:
        from shared.learning.configs import RefineConfig

        try:
            RefineConfig.parse(text)
        except ValueError as err:
            raise argparse.ArgumentTypeError(str(err)) from None
        return text

    p.add_argument(
        "--refine",
        type=spec,
        default=default,
        metavar="CxOxT",
        help="search the greedy answer between lattice poses: the C best lattice actions, "
        "O x O offsets within half a lattice step, T turns within half an orientation step "
        f"(e.g. 3x5x5; docs/server.md); default {default or 'off'}",
    )
