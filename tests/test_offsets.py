"""Actions executed between lattice poses, learned where they were executed.

A decision carries its offset from the lattice pose of its index
(``shared.episode.Decision.offset``); transitions keep it as a column through the wire
and replay; the DQN update crops Q' at the executed pose. A record without the column
reads as every row at its lattice pose.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from server_harness import make_checkpoint
from test_refine import scene

from shared.abstraction import AbstractState, HistoryTracker
from shared.episode import StepRecorder, run_episode
from shared.heightmap import Heightmap, centred_origin
from shared.lattice import index_to_action, moved_action, pose_offset
from shared.learning.action_selection import OraclePolicy, QPolicy, jitter
from shared.learning.checkpoint import load_model
from shared.learning.configs import DQNConfig, RefineConfig
from shared.learning.dqn import DQN, large_margin_loss
from shared.learning.qmodels import StateBatch
from shared.learning.refine import candidate_poses, deictic_of, refine, score_poses
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import evaluator
from shared.tasks import make_task
from shared.tasks.base import Observation
from shared.wire import TransitionsMeta, decode_transitions, encode, encode_transitions


def rows(n: int, offset: np.ndarray | None = None) -> Transitions:
    img = np.stack([scene(i) for i in range(n)])
    zero = np.zeros(n, np.float32)
    act = np.arange(n, dtype=np.int64)
    return Transitions(img, zero, None, act, zero, img, zero, None, zero, offset)


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("offsets") / "a.safetensors", seed=4)


def test_a_record_without_offsets_reads_every_row_at_its_lattice_pose() -> None:
    t = rows(3)
    assert t.offset.shape == (3, 3) and not t.offset.any()
    arrays = t.arrays()
    old = {k: v for k, v in arrays.items() if k != "offset"}
    assert not Transitions.from_arrays(old).offset.any()
    with pytest.raises(ValueError, match="offset"):
        rows(3, np.zeros((2, 3), np.float32))
    # Over the wire: a message made before the column existed decodes, with zeros.
    meta = TransitionsMeta(
        worker_id="w", incarnation=0, seq=0, weights_version=0, epsilon=0.0,
        episode_return=0.0, success=False, steps=3,
    )  # fmt: skip
    ones = np.ones(3, np.float32)
    raw = encode("transitions", meta, {**old, "priority": ones, "q_max": ones})
    assert not decode_transitions(raw).transitions.offset.any()
    moved = rows(3, np.array([[0.001, -0.002, 0.05]] * 3, np.float32))
    back = decode_transitions(encode_transitions(meta, moved, ones)).transitions
    np.testing.assert_array_equal(back.offset, moved.offset)
    # Replay keeps it, and a saved replay state from before reads as zeros.
    buf = ReplayBuffer(8, (100, 100), None)
    buf.add(moved)
    np.testing.assert_array_equal(buf.gather(np.arange(3)).offset, moved.offset)
    state = {k: v for k, v in buf.state_dict().items() if k != "offset"}
    again = ReplayBuffer(8, (100, 100), None)
    again.load_state_dict(state)
    assert len(again) == 3 and not again.gather(np.arange(3)).offset.any()


def test_q_at_a_moved_pose_is_q_of_the_crop_there(ckpt: Path) -> None:
    model, _ = load_model(ckpt)
    q = deictic_of(evaluator(model))
    assert q is not None
    lat = q.lattice
    ramp = np.add.outer(np.linspace(0, 0.03, 100), np.linspace(0, 0.02, 100)) ** 1.5
    hm = np.stack([scene(i) + ramp for i in range(4)]).astype(np.float32)
    s = StateBatch(torch.from_numpy(hm), torch.zeros(4), None)
    actions = torch.tensor([3, 17, 40, lat.size - 1])
    zero = torch.zeros(4, 3)
    with torch.no_grad():
        at_lattice = q.taken_q(s, actions)
        # A zero offset is the lattice path, number for number.
        assert torch.equal(q.moved_patches(s.image, actions % lat.n_poses, zero),
                           q.patches(s.image, actions % lat.n_poses))  # fmt: skip
        off = torch.tensor([[0.004, -0.003, 0.1], [0.0, 0.006, 0.0], [-0.005, 0.0, -0.2],
                            [0.002, 0.002, 0.05]])  # fmt: skip
        moved = q.taken_q(s, actions, off)
        poses = actions % lat.n_poses
        assert not torch.allclose(q.moved_patches(s.image, poses, off), q.patches(s.image, poses))
    assert moved.shape == at_lattice.shape
    for b in range(4):
        a = moved_action(lat, int(actions[b]), tuple(off[b].tolist()))
        e = np.array([lat.effectors.index(a.effector)])
        one = StateBatch(s.image[b : b + 1], s.hand[b : b + 1], None)
        want = score_poses(q, one, e, np.array([[a.x, a.y]]), np.array([a.theta]))
        assert float(moved[b]) == pytest.approx(float(want[0]), rel=1e-5, abs=1e-6)


def one_action_two_poses(step: float, offsets: np.ndarray | None = None) -> Transitions:
    """Lattice action 12 executed a third of a ``step`` either side of its pose (or at
    ``offsets``), on one scene, rewarded 1 and 0, both terminal."""
    img = np.repeat(scene(5)[None], 2, axis=0)
    zero = np.zeros(2, np.float32)
    if offsets is None:
        offsets = np.array([[step / 3, 0.0, 0.0], [-step / 3, 0.0, 0.0]], np.float32)
    index = np.array([12, 12], np.int64)
    reward = np.array([1.0, 0.0], np.float32)
    done = np.ones(2, np.float32)
    return Transitions(img, zero, None, index, reward, img, zero, None, done, offsets)


def test_the_update_learns_q_where_the_action_was_executed(ckpt: Path) -> None:
    """One lattice action, two executed poses, two rewards: Q' tells them apart only
    because each row is cropped where it was executed (the control ignores offsets)."""
    model, _ = load_model(ckpt)
    step = model.lattice.step
    executed = one_action_two_poses(step)
    off = executed.offset

    def trained(offsets: np.ndarray) -> tuple[float, float]:
        torch.manual_seed(0)
        m, _ = load_model(ckpt)
        dqn = DQN(m, DQNConfig(batch_size=2, lr=1e-3), torch.device("cpu"))
        b = one_action_two_poses(step, offsets)
        for _ in range(300):
            dqn.update(b)
        s = StateBatch(torch.from_numpy(b.image), torch.zeros(2), None)
        with torch.no_grad():
            v = dqn.online.taken_q(s, torch.from_numpy(b.action), torch.from_numpy(off))
        return float(v[0]), float(v[1])

    good, bad = trained(off)
    assert good > 0.8 and bad < 0.2, (good, bad)
    blind_good, blind_bad = trained(np.zeros_like(off))
    assert abs(blind_good - blind_bad) < 0.3, (blind_good, blind_bad)


def test_refined_and_exploratory_choices_say_where_they_lie(ckpt: Path) -> None:
    model, _ = load_model(ckpt)
    ev = evaluator(model).eval()
    lat = model.lattice
    half, turn = lat.step / 2, math.pi / lat.n_orientations / 2
    obs = Observation(Heightmap(scene(1), 0.005, centred_origin((100, 100), 0.005)), 0.0)
    state = AbstractState(hand=0.0, held=None)
    refined = QPolicy(ev, torch.device("cpu"), refine=RefineConfig(2, 5, 3))
    d = refined.select(obs, state)
    assert d.offset == pytest.approx(pose_offset(lat, d.index, d.action))
    assert moved_action(lat, d.index, d.offset)[:4] == pytest.approx(d.action[:4])
    explorer = QPolicy(ev, torch.device("cpu"), 1.0, np.random.default_rng(0),
                       explore_offsets=True)  # fmt: skip
    plain = QPolicy(ev, torch.device("cpu"), 1.0, np.random.default_rng(0))
    for _ in range(20):
        d = explorer.select(obs, state)
        assert d.explored and any(d.offset)
        dx, dy, dt = d.offset
        assert abs(dx) <= half and abs(dy) <= half and abs(dt) <= turn
        assert moved_action(lat, d.index, d.offset)[:4] == pytest.approx(d.action[:4])
        p = plain.select(obs, state)
        assert p.offset == (0.0, 0.0, 0.0) and p.action == index_to_action(lat, p.index)
    draws = np.array([jitter(lat, np.random.default_rng(i)) for i in range(200)])
    assert draws[:, 0].min() < -half / 2 and draws[:, 0].max() > half / 2


def test_an_exact_oracle_executes_its_own_pose_and_says_where_it_lies() -> None:
    task = make_task("peg-in-hole", off_lattice=True)
    try:
        lat = task.lattice
        half, turn = lat.step / 2, math.pi / lat.n_orientations / 2
        snapped, exact = OraclePolicy(task, lat), OraclePolicy(task, lat, exact=True)
        tracker = HistoryTracker(2, task.crop_size)
        wins = 0
        for seed in range(4):
            rec = StepRecorder()
            wins += run_episode(task, exact, tracker, (rec,), seed=seed).success
            for step in rec.steps:
                d = step.decision
                dx, dy, dt = d.offset
                assert abs(dx) <= half + 1e-9 and abs(dy) <= half + 1e-9
                assert abs(dt) <= turn + 1e-9
                assert d.action[:4] == pytest.approx(moved_action(lat, d.index, d.offset)[:4])
            t = Transitions.of_steps(rec.steps)
            np.testing.assert_allclose(t.offset, [s.decision.offset for s in rec.steps], atol=1e-7)
            assert t.offset.any()
        assert wins == 4
        # Snapped to the lattice, the 4 mm of clearance is missed off the lattice.
        snapped_wins = sum(
            run_episode(task, snapped, tracker, (), seed=seed).success for seed in range(4)
        )
        assert snapped_wins < 4
        obs = task.reset(seed=0)
        d = snapped.select(obs, tracker.reset(obs.hand))
        assert d.offset == (0.0, 0.0, 0.0) and d.action == index_to_action(lat, d.index)
    finally:
        task.close()
    with pytest.raises(ValueError, match="lattice"):
        OraclePolicy(task, exact=True)


def test_a_demonstration_between_lattice_poses_has_a_margin_loss_that_stops_at_zero(
    ckpt: Path,
) -> None:
    """The moved demonstrated pose is one of the actions: once it outscores every lattice
    action by the margin there is nothing left to gain, never a loss below zero."""
    model, _ = load_model(ckpt)
    q = deictic_of(evaluator(model))
    assert q is not None
    s = StateBatch(torch.from_numpy(scene(2))[None], torch.zeros(1), None)
    a_e = torch.tensor([7])
    off = torch.tensor([[q.lattice.step / 3, 0.0, 0.0]])
    dqn = DQN(model, DQNConfig(lr=3e-3), torch.device("cpu"))
    for _ in range(200):
        loss = large_margin_loss(dqn.online, s, a_e, 0.8, off)
        assert float(loss.detach()) >= 0.0
        dqn.optimizer.zero_grad()
        loss.backward()
        dqn.optimizer.step()
    with torch.no_grad():
        lattice_best = float(dqn.online.all_q(s).max())
        moved = float(dqn.online.taken_q(s, a_e, off)[0])
    assert float(large_margin_loss(dqn.online, s, a_e, 0.8, off)) == 0.0
    assert moved >= lattice_best + 0.8 - 1e-4
    assert moved < lattice_best + 5.0  # not raised without bound


def test_a_demonstration_between_lattice_poses_outscores_the_poses_about_it(ckpt: Path) -> None:
    """With neighbours, the margin runs over the poses about the demonstrated one too, each
    by the margin times its distance from it: Q' peaks at the pose itself."""
    model, _ = load_model(ckpt)
    s = StateBatch(torch.from_numpy(scene(3))[None], torch.zeros(1), None)
    a_e = torch.tensor([9])
    lat = model.lattice
    off = torch.tensor([[lat.step / 4, -lat.step / 5, 0.1]])
    dqn = DQN(model, DQNConfig(lr=3e-3), torch.device("cpu"))
    q = deictic_of(dqn.online)
    assert q is not None
    for _ in range(300):
        loss = large_margin_loss(dqn.online, s, a_e, 0.8, off, neighbours=3)
        dqn.optimizer.zero_grad()
        loss.backward()
        dqn.optimizer.step()
    grid = RefineConfig(candidates=1, offsets=5, turns=5)  # finer than the loss's 3 x 3 x 3
    eff, xy, theta = candidate_poses(lat, [9], grid)
    a = moved_action(lat, 9, tuple(off[0].tolist()))
    values = score_poses(q, s, eff, xy, theta)
    at_demo = float(score_poses(q, s, eff[:1], np.array([[a.x, a.y]]), np.array([a.theta]))[0])
    assert at_demo >= float(values.max()) - 0.05
    # The control: the lattice's actions alone leave the poses about it unordered.
    plain, _ = load_model(ckpt)
    dqn = DQN(plain, DQNConfig(lr=3e-3), torch.device("cpu"))
    for _ in range(300):
        loss = large_margin_loss(dqn.online, s, a_e, 0.8, off)
        dqn.optimizer.zero_grad()
        loss.backward()
        dqn.optimizer.step()
    q0 = deictic_of(dqn.online)
    assert q0 is not None
    at_demo0 = float(score_poses(q0, s, eff[:1], np.array([[a.x, a.y]]), np.array([a.theta]))[0])
    assert float(score_poses(q0, s, eff, xy, theta).max()) > at_demo0 + 0.05


def test_a_learner_takes_offsets_within_the_heightmap_and_a_quarter_turn_only(ckpt: Path) -> None:
    from shared.wire import TransitionsMsg
    from workers.wire import fits_model

    _, meta = load_model(ckpt)
    ones = np.ones(2, np.float32)

    def fits(offset: list[float]) -> bool:
        img = np.stack([scene(i) for i in range(2)])
        zero = np.zeros(2, np.float32)
        off = np.array([offset, [0.0, 0.0, 0.0]], np.float32)
        t = Transitions(img, zero, None, np.arange(2), zero, img, zero, None, zero, off)
        wire_meta = TransitionsMeta(
            worker_id="w", incarnation=0, seq=0, weights_version=0, epsilon=0.0,
            episode_return=0.0, success=False, steps=2,
        )  # fmt: skip
        return fits_model(TransitionsMsg(wire_meta, t, ones, ones), meta.spec)

    assert fits([0.004, -0.003, 0.1])
    assert not fits([float("nan"), 0.0, 0.0])
    assert not fits([0.0, 0.0, float("inf")])
    assert not fits([1e6, 0.0, 0.0])
    assert not fits([0.0, 0.0, 4.0])


def test_with_refinement_every_selection_reports_the_refined_best_to_v_prime(ckpt: Path) -> None:
    """V' and the priorities learn what a state is worth to the policy that acts in it: with
    refinement, the best of the searched poses, explored selections included."""
    model, _ = load_model(ckpt)
    ev = evaluator(model).eval()
    cfg = RefineConfig(2, 5, 3)
    seen: list[float] = []
    policy = QPolicy(ev, torch.device("cpu"), 0.5, np.random.default_rng(1), refine=cfg,
                     on_q=lambda s, q_max: seen.append(q_max))  # fmt: skip
    above, explored = 0, 0
    for seed in range(8):
        obs = Observation(Heightmap(scene(seed), 0.005, centred_origin((100, 100), 0.005)), 0.0)
        s = StateBatch(torch.from_numpy(scene(seed))[None], torch.zeros(1), None)
        with torch.no_grad():
            q = ev.all_q(s)[0]
        found = refine(ev, s, q, cfg)
        assert found is not None
        d = policy.select(obs, AbstractState(hand=0.0, held=None))
        assert seen[-1] == pytest.approx(found.value)
        assert d.info["q_max"] == pytest.approx(found.value)
        above += found.value > float(q.max()) + 1e-6
        explored += d.explored
    assert len(seen) == 8 and above > 0 and 0 < explored < 8
