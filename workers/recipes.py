"""Recipes: the stored training settings that learn one task with one algorithm.

A recipe is a TOML file in ``workers/recipes/`` named ``<task>.<algo>.toml``
(or ``<algo>.toml``, the fallback for tasks without their own). Each setting
carries its value and where it comes from, so a run can say which of its
settings the paper gives and which are ours::

    [settings]
    "dqn.prioritized" = { value = true, source = "paper §5.1" }

A task may also have named variants, ``<task>.<algo>.<variant>.toml``, chosen with
``deictic train --recipe <variant>``. A variant names the recipe it builds on
(``extends = "block-align.deictic"``) and gives only the settings it changes.

``deictic train --task T`` resolves its settings as: the defaults of the
configs, then T's recipe, then what the command line says. The run writes
what it resolved, with the source of every value, to ``settings.json``.
Settings are dotted names of :class:`workers.train.TrainConfig` fields:
``episodes``, ``dqn.batch_size``, ``curriculum.threshold``, ``dqn.demo.margin``
(a config inside a config gives one setting per field), ...; the setting
``curriculum`` (true/false) switches the curriculum on or off.
"""

from __future__ import annotations

import re
import tomllib
from dataclasses import dataclass, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from shared.learning.dqn import DQNConfig
from workers.curriculum import CurriculumConfig
from workers.train import TrainConfig

RECIPES = Path(__file__).with_name("recipes")
VARIANT_NAME = re.compile(r"[a-z0-9][a-z0-9-]*")

PAPER_DEFAULTS = {
    "eps_start": "paper §2.2 (1.0, linear decay)",
    "eps_end": "paper §2.2 (0.1)",
    "dqn.lr": "paper §2.2 (Adam, 3e-4)",
    "dqn.batch_size": "paper §2.2 (10)",
    "dqn.buffer_size": "paper §2.2 (10k)",
    "dqn.per_alpha": "paper §5.1 (0.6)",
    "dqn.per_beta": "paper §5.1 (0.4)",
    "dqn.per_eps": "paper §5.1 (1e-6)",
    "conv": "paper §2.2 (conv+relu+pool 16, 32, stride 3; fc 48)",
}
"""Config defaults the paper gives; every other default is ours."""

SUBCONFIGS = {"dqn": DQNConfig, "curriculum": CurriculumConfig}
NOT_SETTINGS = (
    "task",
    "algo",
    "seed",
    "out",
    "device",
    "threads",
    "progress",
    "resume",
    "save_every",
    "task_options",
    "recipe",
    "dqn",
    "curriculum",
)
"""TrainConfig fields that say what and where to run, not how to learn."""


class RecipeError(ValueError):
    """A recipe file or a setting name that does not fit the configs."""


@dataclass(frozen=True)
class Setting:
    """A resolved setting: its value and where the value came from."""

    value: Any
    source: str


@dataclass(frozen=True)
class Recipe:
    """A task's training settings for one algorithm."""

    name: str
    """File stem, e.g. 'block-align.deictic'."""
    task: str | None
    """The task it was found for (None: the algorithm's fallback)."""
    description: str
    settings: dict[str, Setting]


def recipe_path(task: str, algo: str, variant: str | None = None) -> Path:
    """The recipe file ``task`` and ``algo`` use (their own, else the algorithm's), or
    the named ``variant`` of theirs."""
    if variant is not None:
        if not VARIANT_NAME.fullmatch(variant):
            raise RecipeError(
                f"a recipe variant's name is lower-case letters, digits and -: {variant!r}"
            )
        return RECIPES / f"{task}.{algo}.{variant}.toml"
    own = RECIPES / f"{task}.{algo}.toml"
    return own if own.is_file() else RECIPES / f"{algo}.toml"


def variants(task: str, algo: str) -> list[str]:
    """The names of the recipe variants ``task`` has with ``algo``."""
    prefix = f"{task}.{algo}."
    return sorted(p.stem[len(prefix) :] for p in RECIPES.glob(f"{prefix}*.toml"))


def load_recipe(task: str, algo: str, variant: str | None = None) -> Recipe:
    """The recipe of ``task`` with ``algo`` (or its ``variant``); RecipeError when it is
    missing or malformed."""
    path = recipe_path(task, algo, variant)
    if not path.is_file():
        if variant is not None:
            known = ", ".join(variants(task, algo)) or "none"
            raise RecipeError(f"{task} has no recipe {variant!r} with {algo} (variants: {known})")
        raise RecipeError(f"no recipe for {task} with {algo} (looked for {path.name})")
    try:
        raw = tomllib.loads(path.read_text())
    except tomllib.TOMLDecodeError as e:
        raise RecipeError(f"{path}: {e}") from e
    settings: dict[str, Setting] = {}
    if variant is not None:
        parent = load_recipe(task, algo)
        if raw.get("extends") != parent.name:
            raise RecipeError(f"{path}: a variant must say extends = {parent.name!r}")
        settings.update(parent.settings)
    elif "extends" in raw:
        raise RecipeError(f"{path}: only a variant (<task>.<algo>.<variant>.toml) extends")
    for name, entry in raw.get("settings", {}).items():
        if not isinstance(entry, dict) or set(entry) != {"value", "source"}:
            raise RecipeError(f"{path}: setting {name!r} needs exactly a value and a source")
        settings[name] = Setting(entry["value"], f"recipe {path.stem}: {entry['source']}")
        _check_name(name)
    found = path.stem.split(".")[0] if path.stem.count(".") else None
    return Recipe(path.stem, found, str(raw.get("description", "")), settings)


def _leaves(config: Any, prefix: str) -> dict[str, Any]:
    """The dotted settings of a config instance: a field that is itself a config (such as
    ``dqn.demo``) gives one setting per field of it (``dqn.demo.margin``)."""
    out: dict[str, Any] = {}
    for f in fields(config):
        value = getattr(config, f.name)
        if is_dataclass(value) and not isinstance(value, type):
            out.update(_leaves(value, f"{prefix}{f.name}."))
        else:
            out[prefix + f.name] = value
    return out


def _nest(config: Any, values: dict[str, Any]) -> Any:
    """``config`` with dotted ``values`` (relative to it, ``demo.margin``) replaced."""
    top = {k: v for k, v in values.items() if "." not in k}
    inner: dict[str, dict[str, Any]] = {}
    for k, v in values.items():
        if "." in k:
            mid, _, rest = k.partition(".")
            inner.setdefault(mid, {})[rest] = v
    for mid, part in inner.items():
        top[mid] = _nest(getattr(config, mid), part)
    return replace(config, **top)


def _check_name(name: str) -> None:
    head, _, tail = name.partition(".")
    if tail:
        cls = SUBCONFIGS.get(head)
        if cls is None or tail not in _leaves(cls(), ""):
            raise RecipeError(f"unknown setting {name!r}")
    elif name != "curriculum" and (
        name not in {f.name for f in fields(TrainConfig)} or name in NOT_SETTINGS
    ):
        raise RecipeError(f"unknown setting {name!r}")


def defaults() -> dict[str, Setting]:
    """Every setting's config default, labelled with its source."""
    out: dict[str, Setting] = {}
    base = TrainConfig(task="-")
    for f in fields(TrainConfig):
        if f.name in NOT_SETTINGS:
            continue
        out[f.name] = Setting(getattr(base, f.name), PAPER_DEFAULTS.get(f.name, "ours"))
    for head, cls in SUBCONFIGS.items():
        for name, value in _leaves(cls(), head + ".").items():
            out[name] = Setting(value, PAPER_DEFAULTS.get(name, "ours"))
    out["curriculum"] = Setting(False, "ours (off unless a recipe or --curriculum says)")
    return out


def resolve(
    task: str,
    algo: str,
    given: dict[str, Any],
    base: dict[str, Any] | None = None,
    variant: str | None = None,
) -> TrainConfig:
    """The run's TrainConfig: defaults, then the recipe (or its ``variant``), then
    ``given`` (command line).

    ``base`` holds fields that are not settings (out, device, threads, progress,
    task_options). The result records every resolved setting in ``recipe``.
    """
    recipe = load_recipe(task, algo, variant)
    settings = defaults()
    settings.update(recipe.settings)
    for name, value in given.items():
        _check_name(name)
        settings[name] = Setting(value, "command line")
    top: dict[str, Any] = {}
    sub: dict[str, dict[str, Any]] = {head: {} for head in SUBCONFIGS}
    for name, s in settings.items():
        head, _, tail = name.partition(".")
        if tail:
            sub[head][tail] = s.value
        elif name != "curriculum":
            top[name] = s.value
    top.pop("conv", None)  # the network shape is not a recipe setting (yet)
    curriculum = (
        _nest(CurriculumConfig(), sub["curriculum"]) if settings["curriculum"].value else None
    )
    record = {
        name: {"value": _plain(s.value), "source": s.source} for name, s in sorted(settings.items())
    }
    return TrainConfig(
        task=task,
        algo=algo,
        **{**top, **(base or {})},
        dqn=_nest(DQNConfig(), sub["dqn"]),
        curriculum=curriculum,
        recipe={"name": recipe.name, "description": recipe.description, "settings": record},
    )


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple):
        return list(value)
    return value


def with_settings(cfg: TrainConfig, **over: Any) -> TrainConfig:
    """``cfg`` with dotted settings replaced (benchmarks: one arm's changes)."""
    top = {k: v for k, v in over.items() if "." not in k}
    out = replace(cfg, **top)
    for head in SUBCONFIGS:
        part = {k.split(".", 1)[1]: v for k, v in over.items() if k.startswith(head + ".")}
        if part:
            current = getattr(out, head) or SUBCONFIGS[head]()
            out = replace(out, **{head: _nest(current, part)})
    return out
