"""Learning from the oracles' demonstrations (DQfD's large-margin loss)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch

from shared.abstraction import HistoryTracker
from shared.episode import StepRecorder, run_episode
from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.learning.action_selection import OraclePolicy
from shared.learning.configs import ConvConfig, DemoLoss, DQNConfig
from shared.learning.dense import DenseDeicticQ
from shared.learning.dqn import DQN, large_margin_loss
from shared.learning.qmodels import StateBatch
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import ModelSpec
from shared.tasks import make_task
from workers.recipes import resolve
from workers.train import train

CPU = torch.device("cpu")


SIDE = 40
"""Side in pixels of the small heightmaps (1 cm pixels) of the margin-loss tests."""


def small_dense(orientations: int) -> DenseDeicticQ:
    """A dense deictic Q on a 3 x 3 rotated lattice over a 40 px heightmap (17 px crops)."""
    image = HeightmapContract((SIDE, SIDE), 0.01, (-0.195, 0.195))
    lattice = Lattice.rotated_grid(3, 3, 0.05, orientations)
    spec = ModelSpec("deictic", lattice, image, 17, 1, ConvConfig(valid=True))
    return DenseDeicticQ(spec.build())  # type: ignore[arg-type]


def test_the_margin_loss_makes_the_demonstrated_action_the_best_through_dense() -> None:
    """Gradients flow through dense evaluation: the demonstrated action wins by the margin."""
    torch.manual_seed(0)
    dense = small_dense(orientations=2)
    dqn = DQN(dense, DQNConfig(lr=3e-3, gamma=0.0, demo=DemoLoss(weight=1.0)), CPU)
    rng = np.random.default_rng(0)
    img = (rng.random((4, SIDE, SIDE)) * 0.05).astype(np.float32)
    a_e = np.array([3, 11, 20, 30])
    zero = np.zeros(4, np.float32)
    batch = Transitions(img, zero, None, a_e, zero, img, zero, None, np.ones(4, np.float32))
    demo = np.ones(4, np.bool_)
    for _ in range(150):
        dqn.update(batch, None, demo)
    with torch.no_grad():
        q = dense.all_q(StateBatch(torch.from_numpy(img), torch.zeros(4), None))
    assert (q.argmax(dim=1).numpy() == a_e).all()
    top2 = q.topk(2, dim=1).values
    assert (top2[:, 0] - top2[:, 1] > 0.5).all()  # close to the 0.8 margin


def test_the_margin_loss_has_the_value_and_gradient_of_the_max_over_every_action() -> None:
    """Through the argmax alone (no graph over every action), the same as autograd
    through max_a [Q(s, a) + l(a_E, a)] of the dense pass."""
    torch.manual_seed(1)
    dense = small_dense(orientations=4)
    rng = np.random.default_rng(1)
    states = StateBatch(
        torch.from_numpy((rng.random((3, SIDE, SIDE)) * 0.05).astype(np.float32)),
        torch.tensor([0.0, 1.0, 0.0]),
        None,
    )
    a_e = torch.tensor([5, 40, 60])
    loss = large_margin_loss(dense, states, a_e, 0.8)
    grads = torch.autograd.grad(loss, list(dense.net.parameters()))
    q_all = dense.all_q(states)
    off = torch.full_like(q_all, 0.8).scatter_(1, a_e.unsqueeze(1), 0.0)
    ref = ((q_all + off).max(dim=1).values - q_all.gather(1, a_e.unsqueeze(1)).squeeze(1)).mean()
    ref_grads = torch.autograd.grad(ref, list(dense.net.parameters()))
    assert ref.item() > 0
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(grads, ref_grads, strict=True):
        torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)


def test_oracle_demonstrations_snap_to_the_lattice_and_fill_their_own_replay() -> None:
    task = make_task("block-align", stage=3)
    try:
        replay = ReplayBuffer(50, (100, 100), None)
        policy = OraclePolicy(task, task.lattice)
        adder = StepRecorder()
        res = run_episode(task, policy, HistoryTracker(1, task.crop_size), (adder,), seed=1)
        replay.add(Transitions.of_steps(adder.steps))
    finally:
        task.close()
    assert res.success and len(replay) == res.steps
    b = replay.gather(np.arange(len(replay)))
    assert ((b.action >= 0) & (b.action < task.lattice.size)).all()


@pytest.mark.slow
def test_a_few_demonstrations_make_grid_disk_learn_in_forty_episodes(tmp_path: Path) -> None:
    over = {"episodes": 40, "eval_every": 0, "eval_episodes": 50, "eps_start": 0.2}
    cfg = resolve("grid-disk-5", "deictic", {**over, "demos": 20, "demo_pretrain": 300})
    res = train(replace(cfg, out=tmp_path, progress=False))
    assert res.final_eval.success_rate >= 0.7
    assert res.env_steps <= 400


@pytest.mark.slow
def test_zenoh_workers_play_the_demonstrations_the_learner_asks_for(tmp_path: Path) -> None:
    """With --workers the learner asks one worker for the stage's demonstrations: they
    arrive once each, go to the demonstrations' replay (not the training episodes), and
    the run learns from them."""
    import csv
    import json
    import subprocess
    import sys

    out = tmp_path / "run"
    cmd = [str(Path(sys.executable).parent / "deictic"), "train", "--task", "grid-disk-5"]
    cmd += ["--workers", "2", "--demos", "20", "--demo-pretrain", "300", "--episodes", "300"]
    cmd += ["--eps-start", "0.2", "--eval-every", "0", "--eval-episodes", "50"]
    p = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=240)
    assert p.returncode == 0, p.stderr[-2000:]
    with (out / "episodes.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    demos = [r for r in rows if r["outcome"] == "demo"]
    assert len(demos) == 20 and len({r["worker_id"] for r in demos}) == 1
    with (out / "learner.csv").open(newline="") as f:
        assert list(csv.DictReader(f))[-1]["demos"] == "20"
    with (out / "metrics.csv").open(newline="") as f:
        assert len(list(csv.DictReader(f))) == 300  # demonstrations are no training episodes
    assert json.loads(p.stdout.strip().splitlines()[-1])["success_rate"] >= 0.8


def test_a_demonstrated_action_the_masks_drop_adds_no_infinite_loss() -> None:
    """The height heuristic can mask what the oracle did (a place into an empty patch): that
    row is left out of the margin loss, which stays finite, and the others still count."""
    torch.manual_seed(0)
    side, ps = 40, 0.01
    image = HeightmapContract((side, side), ps, (-0.195, 0.195))
    lattice = Lattice.rotated_grid(3, 3, 0.15, 2)  # corners 15 px off the centre
    spec = ModelSpec("deictic", lattice, image, 17, 1, ConvConfig(valid=True), 0.01)
    dqn = DQN(DenseDeicticQ(spec.build()), DQNConfig(gamma=0.0), CPU)  # type: ignore[arg-type]
    img = np.zeros((2, side, side), np.float32)
    img[:, 18:22, 18:22] = 0.05  # a block under the centre pose only
    centre = 4  # the middle of the 3 x 3 grid at orientation 0
    a_e = np.array([0, centre])  # row 0 demonstrates a corner pose: its patch is empty
    zero = np.zeros(2, np.float32)
    batch = Transitions(img, zero, None, a_e, zero, img, zero, None, np.ones(2, np.float32))
    with torch.no_grad():
        q = dqn.online.all_q(StateBatch(torch.from_numpy(img), torch.zeros(2), None))
    assert torch.isinf(q[0, 0]) and torch.isfinite(q[1, centre])
    before = [p.detach().clone() for p in dqn.online.parameters()]
    res = dqn.update(batch, None, np.ones(2, np.bool_))
    assert np.isfinite(res.loss)
    after = list(dqn.online.parameters())
    assert all(torch.isfinite(p).all() for p in after)
    assert any(not torch.equal(a, b) for a, b in zip(after, before, strict=True))


def test_each_new_stage_pretrains_on_its_own_demonstrations_once(tmp_path: Path) -> None:
    from workers.core import LearnerCore
    from workers.train import open_task, play_demos

    def updates_by_stage(stage_pretrain: int) -> list[int]:
        over = {"demos": 2, "demo_pretrain": 3, "stage_pretrain": stage_pretrain}
        cfg = replace(resolve("peg-in-hole", "deictic", over), out=tmp_path, progress=False)
        core = LearnerCore(cfg)
        seen = []
        for stage in (1, 2):
            if stage > 1:
                core.advance(stage)
            task = open_task(core)
            try:
                play_demos(core, task)
                seen.append(core.dqn.updates)
                play_demos(core, task)  # a resumed run plays them again: no more updates
                seen.append(core.dqn.updates)
            finally:
                task.close()
        return seen

    assert updates_by_stage(4) == [3, 3, 7, 7]
    assert updates_by_stage(0) == [3, 3, 3, 3]
