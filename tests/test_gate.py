"""Fine-tuning from a served policy: ``--init-from``, the cell replay, and the gate."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from shared.abstraction import HistoryTracker
from shared.episode import StepRecorder, run_episode
from shared.learning.action_selection import OraclePolicy
from shared.learning.checkpoint import read_checkpoint
from shared.learning.configs import DemoLoss, DQNConfig
from shared.learning.qmodels import StateBatch
from shared.learning.replay import Transitions
from shared.learning.spec import trainable
from shared.shipped_policies import shipped_policy
from shared.tasks import make_task
from workers.config import TrainConfig
from workers.core import LearnerCore
from workers.gate import Gate

TASK = "cube-in-mug"


def _core(tmp_path: Path, **kw: object) -> LearnerCore:
    cfg = TrainConfig(
        task=TASK, init_from=TASK, k=2, out=tmp_path, device="cpu", progress=False, **kw
    )
    return LearnerCore(cfg)


def test_a_run_started_from_a_policy_takes_its_model_options_and_counters(
    tmp_path: Path,
) -> None:
    tensors, meta = read_checkpoint(shipped_policy(TASK))
    core = _core(tmp_path)
    assert core.spec == meta.spec and core.options == meta.task_options
    assert core.curriculum is None and core.updates == meta.step
    assert core.episodes == meta.episodes and core.budget == meta.episodes + core.cfg.episodes
    got = core.q_function().state_dict()
    assert all(torch.equal(got[k], v) for k, v in tensors.items())
    with pytest.raises(ValueError, match="is a cube-in-mug policy, not stack-3"):
        LearnerCore(TrainConfig(task="stack-3", init_from=str(shipped_policy(TASK)), k=2))
    with pytest.raises(ValueError, match="no such checkpoint file, nor a task"):
        LearnerCore(TrainConfig(task=TASK, init_from="nowhere.safetensors", k=2))


def test_cell_transitions_alone_are_enough_to_learn_from(tmp_path: Path) -> None:
    """A learner with no sim workers learns from its cell replay only."""
    core = _core(tmp_path, dqn=DQNConfig(batch_size=2, learning_starts=0))
    task = make_task(TASK, **core.options)
    try:
        rec = StepRecorder()
        tracker = HistoryTracker(2, task.crop_size)
        run_episode(task, OraclePolicy(task, task.lattice), tracker, [rec], seed=5)
        core.add_cell_transitions(Transitions.of_steps(rec.steps))
    finally:
        task.close()
    assert len(core.replay) == 0 and core.cell_episodes == 1 and core.can_sample()
    before = core.updates
    assert np.isfinite(core.step(cell_fraction=0.5))
    assert core.updates == before + 1


def test_the_gate_passes_the_starting_policy_and_stops_a_broken_one(tmp_path: Path) -> None:
    core = _core(tmp_path)
    gate = Gate(core, episodes=4, margin=0.25, out=tmp_path)
    try:
        assert gate.measure_reference(core) >= 0.75
        same = gate.check(core)
        assert same.passed and same.candidate.success_rate == gate.reference
        gate.record(core, same, pushed=True)
        with torch.no_grad():
            for p in trainable(core.dqn.online).parameters():
                p.zero_()  # every action the same value: no policy at all
        broken = gate.check(core)
        assert not broken.passed and broken.candidate.success_rate < 0.5
        gate.record(core, broken, pushed=False)
    finally:
        gate.close()
    rows = (tmp_path / "gate.csv").read_text().splitlines()
    assert rows[0].startswith("updates,cell_episodes,candidate,reference")
    assert [r.split(",")[5:] for r in rows[1:]] == [["1", "1"], ["0", "0"]]


def test_a_fine_tune_takes_max_q_targets_even_where_its_recipe_has_v(tmp_path: Path) -> None:
    """The checkpoint carries no V': the run's own max Q' makes its targets."""
    core = _core(tmp_path, dqn=DQNConfig(value_target=True))
    assert core.dqn.value is None and not core.dqn.cfg.value_target


def _demo_lead(core: LearnerCore, t: Transitions) -> float:
    """How far the first step's taken action outscores every other action."""
    with torch.no_grad():
        s = core.dqn._states(t, False)
        q = core.dqn.online.all_q(StateBatch(s.image[:1], s.hand[:1], _first(s.held)))[0]
    a = int(t.action[0])
    return float(q[a] - torch.cat([q[:a], q[a + 1 :]]).max())


def _first(held: torch.Tensor | None) -> torch.Tensor | None:
    return None if held is None else held[:1]


@pytest.mark.slow
def test_the_cells_successes_are_learned_as_demonstrations(tmp_path: Path) -> None:
    """``--cell-demos``: a successful cell episode also joins the cell's demonstrations,
    and the large-margin loss makes its actions outscore the rest. Two controls take
    the same updates: no demonstrations, and the demonstrations' rows without the
    margin loss (weight 0), so the lead is the loss's, not the extra rows'."""
    task = make_task(TASK, **_core(tmp_path / "probe").options)
    try:
        rec = StepRecorder()
        tracker = HistoryTracker(2, task.crop_size)
        result = run_episode(task, OraclePolicy(task, task.lattice), tracker, [rec], seed=5)
    finally:
        task.close()
    assert result.success
    t = Transitions.of_steps(rec.steps)
    leads = {}
    for arm, demo, weight in (("none", False, 1.0), ("rows", True, 0.0), ("margin", True, 1.0)):
        dqn = DQNConfig(batch_size=2, learning_starts=0, lr=1e-3, demo=DemoLoss(weight=weight))
        core = _core(tmp_path / arm, dqn=dqn)
        start = _demo_lead(core, t)
        core.add_cell_transitions(t, demo=demo)
        assert (core.cell_demos is not None) == demo and len(core.cell_replay or ()) == len(t)
        for _ in range(100):
            core.step()
        leads[arm] = _demo_lead(core, t)
    assert leads["margin"] > max(leads["none"], leads["rows"]) + 0.1, (start, leads)
