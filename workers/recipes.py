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
Settings are dotted names of :class:`workers.config.TrainConfig` fields:
``episodes``, ``dqn.batch_size``, ``curriculum.threshold``, ``dqn.demo.margin``
(a config inside a config gives one setting per field), ...; the setting
``curriculum`` (true/false) switches the curriculum on or off.
"""

from __future__ import annotations

import json
import re
import tomllib
from dataclasses import dataclass, fields, is_dataclass, replace
from pathlib import Path
from typing import Any

from shared.settings import SettingSpec, settings_of, sub_config
from workers.config import TrainConfig

RECIPES = Path(__file__).with_name("recipes")
VARIANT_NAME = re.compile(r"[a-z0-9][a-z0-9-]*")


def setting_specs() -> dict[str, SettingSpec]:
    """Every recipe setting of a training run, by dotted name (from TrainConfig's fields)."""
    return {s.name: s for s in settings_of(TrainConfig)}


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
    if name not in setting_specs():
        raise RecipeError(f"unknown setting {name!r}")


def defaults() -> dict[str, Setting]:
    """Every setting's config default, labelled with its source."""
    return {name: Setting(s.default, s.meta.source) for name, s in setting_specs().items()}


def changed_settings(before: dict[str, Any], now: dict[str, Any]) -> list[str]:
    """Each setting of record ``now`` whose value differs from record ``before``
    (``settings.json``'s ``recipe.settings``), as text; the settings a resumed run may
    change, and those ``before`` did not have yet, do not count."""
    specs = setting_specs()
    changed = []
    for name, entry in json.loads(json.dumps(now, default=str)).items():
        spec = specs.get(name)
        if (spec is not None and spec.meta.resume) or name not in before:
            continue
        old, new = before[name]["value"], entry["value"]
        if old != new:
            changed.append(f"{name} (the run had {old!r}, now {new!r})")
    return changed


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
    sub: dict[str, dict[str, Any]] = {}
    switched: dict[str, bool] = {}
    for name, s in settings.items():
        head, _, tail = name.partition(".")
        if tail:
            sub.setdefault(head, {})[tail] = s.value
        elif setting_specs()[name].meta.switch is not None:
            switched[name] = bool(s.value)
        else:
            top[name] = s.value
    for head, values in sub.items():
        config = sub_config(TrainConfig, head)()
        top[head] = _nest(config, values) if switched.get(head, True) else None
    record = {
        name: {"value": _plain(s.value), "source": s.source} for name, s in sorted(settings.items())
    }
    return TrainConfig(
        task=task,
        algo=algo,
        **{**top, **(base or {})},
        recipe={"name": recipe.name, "description": recipe.description, "settings": record},
    )


def _plain(value: Any) -> Any:
    if is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in fields(value)}
    if isinstance(value, tuple):
        return list(value)
    return value
