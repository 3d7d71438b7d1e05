"""Training recipes (workers/recipes/): every file resolves, and a variant is its base
recipe with only its own settings changed."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import pytest

from cli.main import build_parser
from cli.options import UsageError, train_config
from workers.config import TrainConfig
from workers.recipes import RECIPES, RecipeError, load_recipe, resolve, variants


def _parts(stem: str) -> tuple[str, str, str | None]:
    task, algo, *rest = stem.split(".")
    return task, algo, rest[0] if rest else None


@pytest.mark.parametrize("stem", sorted(p.stem for p in RECIPES.glob("*.*.toml")), ids=lambda s: s)
def test_every_task_recipe_and_variant_resolves(stem: str) -> None:
    task, algo, variant = _parts(stem)
    cfg = resolve(task, algo, {}, variant=variant)
    assert cfg.recipe["name"] == stem
    assert cfg.task == task and cfg.algo == algo


def _cli(*args: str) -> TrainConfig:
    a = build_parser().parse_args(["train", "--task", "block-align", *args])
    return replace(train_config(a), recipe={})


def test_block_align_demos_is_the_ablation_it_was_measured_as() -> None:
    """The variant's seeds are ``benchmarks/ablations.py``'s
    demos+no-margin+short-window+symmetric with its budget: the same run."""
    ablation = (
        "--demos", "6", "--demo-pretrain", "200", "--demo-weight", "0",
        "--stage-window", "30", "--stage-greedy-every", "2", "--symmetric",
        "--episodes", "2500", "--stop-after", "2",
    )  # fmt: skip
    assert _cli("--recipe", "demos") == _cli(*ablation)
    assert _cli("--recipe", "demos") != _cli()


def test_a_variant_keeps_its_base_settings_and_says_where_each_came_from() -> None:
    base = load_recipe("block-align", "deictic")
    demos = load_recipe("block-align", "deictic", "demos")
    assert "demos" in variants("block-align", "deictic")
    assert set(base.settings) <= set(demos.settings)
    for name, s in demos.settings.items():
        own = s.source.startswith("recipe block-align.deictic.demos:")
        assert own == (name not in base.settings or s != base.settings[name]), name
    # a command-line flag still overrides the variant
    a = build_parser().parse_args(
        ["train", "--task", "block-align", "--recipe", "demos", "--demos", "3"]
    )
    assert train_config(a).demos == 3


def test_an_unknown_variant_is_refused_with_the_known_ones() -> None:
    with pytest.raises(RecipeError, match="variants: demos"):
        load_recipe("block-align", "deictic", "nope")
    with pytest.raises(RecipeError, match="lower-case letters"):
        load_recipe("block-align", "deictic", "../../block-align.deictic")
    a = build_parser().parse_args(["train", "--task", "stack-3", "--recipe", "demos"])
    with pytest.raises(UsageError, match="no recipe 'demos'.*variants: none"):
        train_config(a)


def test_a_variant_must_name_the_recipe_it_extends(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import workers.recipes as recipes

    (tmp_path / "block-align.deictic.toml").write_text(
        (RECIPES / "block-align.deictic.toml").read_text()
    )
    (tmp_path / "block-align.deictic.x.toml").write_text('extends = "stack-3.deictic"\n')
    (tmp_path / "stack-3.deictic.toml").write_text('extends = "block-align.deictic"\n')
    monkeypatch.setattr(recipes, "RECIPES", tmp_path)
    with pytest.raises(RecipeError, match="extends = 'block-align.deictic'"):
        load_recipe("block-align", "deictic", "x")
    with pytest.raises(RecipeError, match="only a variant"):
        load_recipe("stack-3", "deictic")
