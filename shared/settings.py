"""Settings defined once: a config dataclass's fields say what each setting is.

A component's config is a frozen dataclass whose fields carry a docstring (the
line under the field) and, through :func:`setting`, what the rest of the system
derives from it, as CleanRL derives its flags from ``Args``:

- the command-line flag (``flag``) and the bounds its parser checks;
- the source of its default (``source``: the paper's section, or ours), which a
  run records in ``settings.json`` beside every value;
- whether a resumed run may change it (``resume``);
- whether it is a recipe setting at all (:func:`run_field` marks the fields that
  say what and where to run instead: task, output directory, device).

A field whose type is itself a config dataclass (``dqn``, ``curriculum``) gives
one dotted setting per field of it (``dqn.batch_size``, ``dqn.demo.margin``).
:func:`settings_of` lists them all; nothing else keeps a list of settings.
"""

from __future__ import annotations

import ast
import inspect
import math
import textwrap
import types
import typing
from collections.abc import Callable
from dataclasses import MISSING, Field, dataclass, field, fields, is_dataclass
from functools import cache
from pathlib import Path
from typing import Any

SETTING = "deictic.setting"
"""The key of a field's metadata that holds its :class:`SettingMeta`."""


@dataclass(frozen=True)
class SettingMeta:
    """What a field's metadata says about it."""

    flag: str | None = None
    """Command-line flag that sets it (None: recipe only)."""
    source: str = "ours"
    """Where its default comes from."""
    low: float | None = None
    """Smallest value a flag accepts (None: no bound)."""
    high: float | None = None
    """Largest value a flag accepts (None: no bound)."""
    choices: tuple[str, ...] | None = None
    """The values a flag accepts (text settings)."""
    parse: Callable[[str], Any] | None = None
    """A parser of its own (raises ValueError with the message to show)."""
    resume: bool = False
    """A resumed run may change it (budget, evaluation, early stop)."""
    is_setting: bool = True
    """False: says what or where to run, not how to learn (never in a recipe)."""
    switch: str | None = None
    """For an optional sub-config: the flag and on/off setting that turns it on."""


def setting(
    default: Any = MISSING,
    *,
    default_factory: Any = MISSING,
    flag: str | None = None,
    source: str = "ours",
    low: float | None = None,
    high: float | None = None,
    choices: tuple[str, ...] | None = None,
    parse: Callable[[str], Any] | None = None,
    resume: bool = False,
    switch: str | None = None,
) -> Any:
    """A dataclass field that is a setting (see the module docstring)."""
    meta = SettingMeta(flag, source, low, high, choices, parse, resume, True, switch)
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata={SETTING: meta})
    return field(default=default, metadata={SETTING: meta})


def run_field(default: Any = MISSING, *, default_factory: Any = MISSING) -> Any:
    """A dataclass field that says what or where to run (never a recipe setting)."""
    meta = SettingMeta(is_setting=False)
    if default_factory is not MISSING:
        return field(default_factory=default_factory, metadata={SETTING: meta})
    return field(default=default, metadata={SETTING: meta})


@cache
def field_docs(cls: type) -> dict[str, str]:
    """Each field's docstring (the string literal under it), by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not is_dataclass(klass):
            continue
        try:
            tree = ast.parse(textwrap.dedent(inspect.getsource(klass)))
        except (OSError, TypeError, SyntaxError):
            continue
        body = tree.body[0].body if tree.body and isinstance(tree.body[0], ast.ClassDef) else []
        for prev, node in zip(body, body[1:], strict=False):
            if (
                isinstance(prev, ast.AnnAssign)
                and isinstance(prev.target, ast.Name)
                and isinstance(node, ast.Expr)
                and isinstance(node.value, ast.Constant)
                and isinstance(node.value.value, str)
            ):
                docs[prev.target.id] = inspect.cleandoc(node.value.value)
    return docs


def _meta(f: Field[Any]) -> SettingMeta:
    meta = f.metadata.get(SETTING)
    return meta if isinstance(meta, SettingMeta) else SettingMeta()


def _config_type(cls: type, f: Field[Any]) -> type | None:
    """The config dataclass a field holds (``X`` or ``X | None``), if any."""
    hint = typing.get_type_hints(cls).get(f.name)
    options = typing.get_args(hint) if isinstance(hint, types.UnionType) else (hint,)
    for t in options:
        if isinstance(t, type) and is_dataclass(t):
            return t
    return None


@dataclass(frozen=True)
class SettingSpec:
    """One dotted setting of a config, as derived from its field."""

    name: str
    """Dotted name: ``episodes``, ``dqn.batch_size``, ``dqn.demo.margin``."""
    default: Any
    kind: Any
    """The field's type (``bool``, ``int``, ``float``, ``str``, ...)."""
    doc: str
    """The field's docstring."""
    meta: SettingMeta

    @property
    def help(self) -> str:
        """The docstring's first paragraph, on one line, for a flag's help."""
        return " ".join(self.doc.split("\n\n", 1)[0].split()).rstrip(".")

    def parse(self, text: str) -> Any:
        """A flag's text as this setting's value; ValueError saying what it expects."""
        m = self.meta
        if m.parse is not None:
            return m.parse(text)
        kind = _base(self.kind)
        if m.choices is not None:
            if text not in m.choices:
                raise ValueError(f"expected one of {', '.join(m.choices)}, got {text!r}")
            return text
        if kind is str or kind is Path:
            return kind(text)
        cast: Callable[[str], Any] = int if kind is int else float
        what = _expected(cast, m.low, m.high)
        try:
            value = cast(text)
        except ValueError:
            raise ValueError(f"expected {what}, got {text!r}") from None
        low = -math.inf if m.low is None else m.low
        high = math.inf if m.high is None else m.high
        if not low <= value <= high:  # NaN fails too
            raise ValueError(f"expected {what}, got {value}")
        return value


def _base(kind: Any) -> Any:
    """``X`` of ``X | None``."""
    if isinstance(kind, types.UnionType):
        return next(t for t in typing.get_args(kind) if t is not type(None))
    return kind


def _expected(cast: Callable[[str], Any], low: float | None, high: float | None) -> str:
    noun = "an integer" if cast is int else "a number"
    if low is not None and high is not None:
        return f"{noun} in [{low:g}, {high:g}]"
    if low is not None:
        if cast is int and low == 1:
            return "a positive integer"
        return f"{noun} > 0" if 0 < low < 1e-300 else f"{noun} >= {low:g}"
    if high is not None:
        return f"{noun} <= {high:g}"
    return noun


def settings_of(cls: type, prefix: str = "") -> list[SettingSpec]:
    """Every setting of config ``cls`` (sub-configs expanded into dotted names), in
    field order; the optional sub-config's on/off switch is a setting of its own."""
    out: list[SettingSpec] = []
    docs = field_docs(cls)
    hints = typing.get_type_hints(cls)
    instance_defaults = _defaults(cls)
    for f in fields(cls):
        meta = _meta(f)
        if not meta.is_setting:
            continue
        sub = _config_type(cls, f)
        name = prefix + f.name
        if sub is not None:
            if meta.switch is not None:
                on = instance_defaults.get(f.name) is not None
                out.append(SettingSpec(name, on, bool, docs.get(f.name, ""), meta))
            out.extend(settings_of(sub, name + "."))
            continue
        default = instance_defaults.get(f.name)
        out.append(SettingSpec(name, default, hints[f.name], docs.get(f.name, ""), meta))
    return out


def own_flags(cls: type) -> list[SettingSpec]:
    """The settings of ``cls``'s own fields that have a flag (sub-configs not expanded)."""
    docs, hints, defaults = field_docs(cls), typing.get_type_hints(cls), _defaults(cls)
    return [
        SettingSpec(f.name, defaults.get(f.name), hints[f.name], docs.get(f.name, ""), _meta(f))
        for f in fields(cls)
        if _meta(f).flag
    ]


def _defaults(cls: type) -> dict[str, Any]:
    """Each field's default value (a factory called), for fields that have one."""
    out: dict[str, Any] = {}
    for f in fields(cls):
        if f.default is not MISSING:
            out[f.name] = f.default
        elif f.default_factory is not MISSING:
            out[f.name] = f.default_factory()
    return out


def sub_config(cls: type, name: str) -> type:
    """The config class of ``cls``'s sub-config field ``name`` (``dqn`` -> DQNConfig)."""
    for f in fields(cls):
        if f.name == name:
            sub = _config_type(cls, f)
            if sub is not None:
                return sub
    raise KeyError(name)
