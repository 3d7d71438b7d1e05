"""The curriculum manager and stage switches in the trainer."""

from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from conftest import quick_run

from shared.geometry import wrap_angle
from shared.lattice import moved_action
from shared.learning.qmodels import DeicticQ, FlatQ
from shared.learning.replay import Transitions
from workers.config import TrainConfig
from workers.curriculum import Curriculum, CurriculumConfig
from workers.train import open_task, play_demos, play_episode, start, train


def test_advances_only_when_the_window_is_solved() -> None:
    c = Curriculum(1, 3, CurriculumConfig(threshold=0.75, window=4))
    assert [c.record(i, s) for i, s in enumerate([True, True, True], 1)] == [None] * 3
    switch = c.record(4, False)  # 3/4 = 0.75 over a full window
    assert switch is not None and (switch.from_stage, switch.to_stage) == (1, 2)
    assert c.stage == 2
    # The window restarts with the new stage.
    assert [c.record(i, True) for i in range(5, 8)] == [None] * 3
    assert c.record(8, True) is not None and c.stage == 3
    assert all(c.record(i, True) is None for i in range(9, 20))  # last stage: stays
    assert [s.episode for s in c.switches] == [4, 8]
    with pytest.raises(ValueError):
        Curriculum(4, 3, CurriculumConfig())


def test_a_task_scored_per_attempt_advances_on_its_hits_per_attempt() -> None:
    """stack-rect's episodes each made a stack, but at 3 stacks in 5 places the window's
    measure is 0.6, not 1 (shared.episode.EpisodeSummary.score)."""
    c = Curriculum(1, 2, CurriculumConfig(threshold=0.8, window=4))
    assert all(c.record(i, 0.6) is None for i in range(1, 9))
    assert c.record(9, 1.0) is None  # (3 * 0.6 + 1) / 4 = 0.7
    switch = c.record(10, 1.0)
    assert switch is not None and switch.window_success == pytest.approx(0.8)


@pytest.mark.parametrize("algo", ["deictic", "dqn"])
def test_stage_switch_moves_the_policy_to_the_next_lattice(tmp_path: Path, algo: str) -> None:
    cfg = quick_run(
        tmp_path,
        "block-align",
        algo=algo,
        episodes=2,
        curriculum=CurriculumConfig(),
        eval_episodes=1,
    )
    core, log = start(cfg)
    task = open_task(core)
    try:
        assert core.curriculum is not None and core.curriculum.stage == 1
        assert task.lattice.size == 100
        play_episode(core, task, 1.0)
        assert len(core.replay) > 0
        before = {k: v.clone() for k, v in core.dqn.online.state_dict().items()}
        core.advance(2)
        task.close()
        task = open_task(core)
        assert task.lattice.size == 400 and core.dqn.online.lattice.size == 400
        assert len(core.replay) == 0
        after = core.dqn.online.state_dict()
        if algo == "deictic":
            assert isinstance(core.dqn.online, DeicticQ)
            assert all(torch.equal(before[k], after[k]) for k in before)
        else:
            assert isinstance(core.dqn.online, FlatQ)
            kept = [k for k in before if not k.startswith("net.advantage.")]
            assert kept and all(torch.equal(before[k], after[k]) for k in kept)
            assert after["net.advantage.weight"].shape[0] == 400
        play_episode(core, task, 1.0)  # acts and learns on the new lattice
    finally:
        task.close()
        log.close()


def test_a_kept_replay_crosses_the_stage_switch_at_its_executed_poses(tmp_path: Path) -> None:
    cfg = quick_run(
        tmp_path,
        "block-align",
        episodes=2,
        demos=1,
        curriculum=CurriculumConfig(keep_replay=True),
        eval_episodes=1,
        explore_offsets=True,
    )
    core, log = start(cfg)
    task = open_task(core)
    try:
        play_episode(core, task, 1.0)
        play_demos(core, task)
        old_lattice = core.layout.lattice
        rows = {
            name: Transitions.from_arrays(r.state_dict())
            for name, r in (("replay", core.replay), ("demos", core.demo_replay))
            if r is not None
        }
        assert set(rows) == {"replay", "demos"} and len(rows["replay"]) > 0
        assert np.any(rows["replay"].offset != 0)  # explored between the lattice's poses
        core.advance(2)
        for name, new in (("replay", core.replay), ("demos", core.demo_replay)):
            before, after = rows[name], Transitions.from_arrays(new.state_dict())  # type: ignore[union-attr]
            assert len(after) == len(before)
            np.testing.assert_array_equal(after.image, before.image)
            np.testing.assert_array_equal(after.reward, before.reward)
            for i in range(len(before)):
                was = moved_action(old_lattice, int(before.action[i]), tuple(before.offset[i]))
                now = moved_action(
                    core.layout.lattice, int(after.action[i]), tuple(after.offset[i])
                )
                assert now.effector == was.effector
                assert (now.x, now.y) == pytest.approx((was.x, was.y), abs=1e-6)
                assert wrap_angle(now.theta - was.theta, math.pi) == pytest.approx(0, abs=1e-6)
                assert abs(after.offset[i, 0]) <= core.layout.lattice.step / 2 + 1e-6
        assert core.demos_missing() == [0]  # the new stage's own are still to come
        task.close()
        task = open_task(core)
        play_episode(core, task, 1.0)  # learns from both stages' rows on the new lattice
    finally:
        task.close()
        log.close()


def test_curriculum_needs_a_staged_task(tmp_path: Path) -> None:
    with pytest.raises(ValueError):
        train(quick_run(tmp_path, "grid-disk-3", episodes=1, curriculum=CurriculumConfig()))


def test_watched_episodes_are_greedy_and_only_they_fill_the_window(tmp_path: Path) -> None:
    cfg = CurriculumConfig(threshold=0.5, window=2, greedy_every=3)
    assert [cfg.watch.watched(e) for e in range(6)] == [False, False, True, False, False, True]
    assert all(CurriculumConfig(greedy_every=0).watch.watched(e) for e in range(4))
    assert cfg.watch.epsilon(2, 0.7) == 0.0 and cfg.watch.epsilon(3, 0.7) == 0.7
    assert cfg.watch.counts(0.0) and not cfg.watch.counts(0.7)  # how the learner knows one
    res = train(
        quick_run(
            tmp_path, "block-align", episodes=6, eps_start=0.9, eval_episodes=1, curriculum=cfg
        )
    )
    with open(res.out / "metrics.csv", newline="") as f:
        eps = [float(r["epsilon"]) for r in csv.DictReader(f)]
    assert [e == 0.0 for e in eps] == [False, False, True, False, False, True]


def test_last_stage_shortens_the_curriculum(tmp_path: Path) -> None:
    def cfg(last: int) -> TrainConfig:
        return quick_run(
            tmp_path, "block-align", episodes=1, curriculum=CurriculumConfig(last_stage=last)
        )

    core, log = start(cfg(2))
    log.close()
    assert core.curriculum is not None and core.curriculum.last == 2
    with pytest.raises(ValueError, match="last stage 9"):
        start(cfg(9))


@pytest.mark.parametrize(
    "task,first,second", [("stack-3", 50, 162), ("stack-rect", 100, 200), ("peg-in-hole", 100, 512)]
)
def test_every_task_curriculum_starts_coarse_and_advances(
    tmp_path: Path, task: str, first: int, second: int
) -> None:
    """The trainer finds each task's stage table (``task.stages``) and moves along it."""
    core, log = start(
        quick_run(tmp_path, task, episodes=1, curriculum=CurriculumConfig(), eval_episodes=1)
    )
    log.close()
    assert core.curriculum is not None and core.curriculum.stage == 1
    assert core.layout.lattice.size == first
    core.advance(2)
    assert core.layout.lattice.size == second and core.dqn.online.lattice.size == second


def test_off_lattice_from_a_stage_on_reaches_training_validation_and_checkpoint(
    tmp_path: Path,
) -> None:
    """curriculum.off_lattice_from: coarse stages on the lattice, the later ones off it."""
    cfg = quick_run(
        tmp_path,
        "block-align",
        episodes=2,
        curriculum=CurriculumConfig(off_lattice_from=2),
        eval_episodes=1,
    )
    core, log = start(cfg)
    task = open_task(core)
    try:
        assert not task.cfg.off_lattice  # type: ignore[attr-defined]
        core.advance(2)
        task.close()
        task = open_task(core)
        assert task.cfg.off_lattice  # type: ignore[attr-defined]
        assert core.checkpoint_meta().task_options["off_lattice"] is True
        log.evaluate(core, 1)
        validation = log._eval_task
        assert validation is not None and validation.cfg.off_lattice  # type: ignore[attr-defined]
        # Off the lattice, some object pose is no lattice pose (on it, all are).
        task.reset(seed=3)
        lat = task.lattice
        pts = lat.positions.reshape(-1, 2)
        gaps = [min(((pts - (x, y)) ** 2).sum(1)) ** 0.5 for x, y, _ in task.initial_poses]
        assert max(gaps) > 1e-4
    finally:
        task.close()
        log.close()
    with pytest.raises(ValueError):
        Curriculum(1, 3, CurriculumConfig(off_lattice_from=-1))
