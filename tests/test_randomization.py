"""Domain randomisation of training scenes (workers.randomization): the acting task, the
demonstrations and validation see it; the checkpoint declares the task without it."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import quick_run

from cli.main import build_parser
from cli.options import UsageError, train_config
from shared.learning.checkpoint import read_checkpoint
from shared.tasks.sim_task import SimTask
from workers.randomization import Randomization
from workers.recipes import resolve
from workers.train import open_task, play_episode, start


def test_the_axes_become_task_options_and_the_defaults_none() -> None:
    assert Randomization().task_options() == {}
    dr = Randomization(distractors=2, size_jitter=0.15)
    assert dr.task_options() == {"distractors": 2, "size_jitter": 0.15}
    assert Randomization(objects="varied").task_options() == {"objects": "varied"}


NO_JITTER = ["--dr-size-jitter", "0"]


def test_varied_objects_refuse_size_jitter_on_top() -> None:
    with pytest.raises(ValueError, match="already varies the sizes"):
        Randomization(objects="varied", size_jitter=0.1)
    parser = build_parser()
    a = parser.parse_args(["train", "--task", "block-align", "--dr-objects", "varied"])
    assert train_config(a).randomize == Randomization(objects="varied")
    with pytest.raises(SystemExit):
        parser.parse_args(["train", "--task", "block-align", "--dr-objects", "unseen"])
    a = parser.parse_args(["train", "--task", "stack-4", "--dr-objects", "varied"])
    with pytest.raises(UsageError, match="already varies the sizes"):  # its recipe jitters
        train_config(a)
    a = parser.parse_args(["train", "--task", "stack-4", "--dr-objects", "varied"] + NO_JITTER)
    assert train_config(a).randomize == Randomization(distractors=2, objects="varied")


def test_a_recipe_setting_or_flag_turns_an_axis_on_with_its_source() -> None:
    # peg-in-hole's recipe randomises nothing; stack-4's turns both axes on, with sources.
    cfg = resolve("peg-in-hole", "deictic", {"randomize.distractors": 2})
    assert cfg.randomize == Randomization(distractors=2)
    record = cfg.recipe["settings"]
    assert record["randomize.distractors"] == {"value": 2, "source": "command line"}
    assert record["randomize.size_jitter"]["value"] == 0.0
    shipped = resolve("stack-4", "deictic", {})
    assert shipped.randomize == Randomization(distractors=2, size_jitter=0.1)
    assert "robust_recipes" in shipped.recipe["settings"]["randomize.distractors"]["source"]
    parser = build_parser()
    a = parser.parse_args(["train", "--task", "peg-in-hole", "--dr-size-jitter", "0.1"])
    assert train_config(a).randomize == Randomization(size_jitter=0.1)
    for bad in (["--dr-distractors", "-1"], ["--dr-size-jitter", "0.15"]):
        with pytest.raises(SystemExit):
            parser.parse_args(["train", "--task", "stack-3", *bad])


def test_training_scenes_are_randomised_and_the_checkpoint_declares_the_nominal_task(
    tmp_path: Path,
) -> None:
    cfg = quick_run(
        tmp_path,
        "stack-3",
        episodes=1,
        eval_episodes=1,
        randomize=Randomization(distractors=2, size_jitter=0.1),
    )
    core, log = start(cfg)
    task = open_task(core)
    try:
        assert isinstance(task, SimTask)
        assert task.cfg.distractors == 2 and task.cfg.size_jitter == 0.1
        task.reset(seed=1)
        assert len(task.distractors) == 2
        play_episode(core, task, 1.0)
        meta = core.checkpoint_meta()
        assert "distractors" not in meta.task_options
        assert "size_jitter" not in meta.task_options
        assert core.scene_options == {**meta.task_options, **cfg.randomize.task_options()}
        ev = log.evaluate(core, 1)
        assert ev.episodes == 1
        best = read_checkpoint(tmp_path / "best.safetensors")[1]
        assert "distractors" not in best.task_options
        declared = json.loads((tmp_path / "settings.json").read_text())["task_options"]
        assert "distractors" not in declared
    finally:
        task.close()
        log.close()


def test_the_largest_size_jitter_keeps_the_unseen_families_unseen() -> None:
    """Training objects scaled by up to MAX_SIZE_JITTER never reach an unseen family's
    sizes, so a randomised policy has still never seen them."""
    from shared.tasks import families as fam
    from shared.tasks.block_align import BlockAlignConfig
    from shared.tasks.cube_in_mug import CubeInMugConfig
    from shared.tasks.cubes_in_row import CubeTaskConfig
    from shared.tasks.stack_rect import BLOCKS
    from workers.randomization import MAX_SIZE_JITTER

    def clear(nominal: float, ranges: fam.Ranges) -> bool:
        lo, hi = nominal * (1 - MAX_SIZE_JITTER), nominal * (1 + MAX_SIZE_JITTER)
        return all(hi <= a or lo >= b for a, b in ranges)

    assert clear(CubeTaskConfig().cube, fam.CUBOID_ALONG)
    assert clear(CubeTaskConfig().cube, fam.CUBOID_HEIGHT)
    assert clear(CubeInMugConfig().cube_size, fam.UNSEEN_CUBE)
    assert all(clear(short, fam.RECT_SHORT) for short, _, _ in BLOCKS)
    short, _, height = BlockAlignConfig().block
    assert clear(short, tuple(s for _, s in fam.ALIGN_FAMILIES))
    assert clear(height, fam.ALIGN_HEIGHT)
    assert clear(BlockAlignConfig().disk_radius, fam.DISK_RADIUS)
