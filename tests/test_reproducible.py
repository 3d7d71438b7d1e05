"""Runs are reproducible from --seed, and the episode seed streams never overlap."""

from __future__ import annotations

import csv
from dataclasses import replace
from pathlib import Path

import pytest

import workers.train
from shared import seeding
from shared.learning.configs import DQNConfig
from workers.config import TrainConfig
from workers.curriculum import CurriculumConfig
from workers.train import open_task, play_episode, start, train

SHORT = TrainConfig(
    "grid-disk-3",
    episodes=40,
    progress=False,
    eval_every=20,
    eval_episodes=5,
    eps_start=0.5,
    dqn=DQNConfig(prioritized=True, learning_starts=20),
)
"""A short grid-disk run that explores, samples prioritized replay and evaluates."""


def _run(out: Path, seed: int) -> str:
    train(replace(SHORT, out=out, seed=seed))
    return (out / "metrics.csv").read_text()


@pytest.fixture(scope="module")
def seed3(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """One short run with seed 3, shared by the tests below."""
    out = tmp_path_factory.mktemp("seed3")
    _run(out, 3)
    return out


@pytest.mark.slow
def test_the_same_seed_writes_the_same_metrics_and_another_seed_does_not(
    tmp_path: Path, seed3: Path
) -> None:
    a = (seed3 / "metrics.csv").read_text()
    b = _run(tmp_path / "b", 3)
    c = _run(tmp_path / "c", 4)
    assert a == b
    assert a != c
    assert len(a.splitlines()) == 41  # header + one row per episode


def test_evaluation_episodes_are_recorded_from_the_validation_stream(seed3: Path) -> None:
    with (seed3 / "eval_episodes.csv").open() as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 2 * 5  # two evaluations of five episodes
    assert {seeding.stream_of(int(r["seed"])) for r in rows} == {"validation"}
    # Each evaluation sees the same validation scenes.
    assert [r["seed"] for r in rows[:5]] == [r["seed"] for r in rows[5:]]


def _stage2_scene(out: Path, seed: int) -> str:
    """The scene of the first training episode after a curriculum advance to stage 2."""
    advance_at_once = CurriculumConfig(threshold=0.01, window=1, greedy_every=0)
    cfg = replace(SHORT, task="block-align", curriculum=advance_at_once, dqn=DQNConfig())
    core, log = start(replace(cfg, out=out, seed=seed))
    task = open_task(core)
    try:
        switch = core.add_episode(True, watched=True)
        assert switch is not None and core.stage == 2
        task.close()
        task = open_task(core)  # rebuilt for the new stage: must not lose the seeding
        play_episode(core, task, 1.0)
        return str(getattr(task, "scene_hash", ""))
    finally:
        task.close()
        log.close()


def test_a_curriculum_advance_keeps_episodes_seeded(tmp_path: Path) -> None:
    a = _stage2_scene(tmp_path / "a", 5)
    assert a and a == _stage2_scene(tmp_path / "b", 5)
    assert a != _stage2_scene(tmp_path / "c", 6)


@pytest.mark.parametrize("run_seed", [0, 1, 12345])
def test_seed_streams_never_overlap(run_seed: int) -> None:
    streams = {s: set(seeding.episode_seeds(run_seed, s, 500)) for s in seeding.STREAMS}
    for s, seeds in streams.items():
        assert {seeding.stream_of(x) for x in seeds} == {s}
    names = list(streams)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not streams[a] & streams[b], (a, b)


def test_named_generators_are_independent_and_repeatable() -> None:
    a = seeding.generator(7, "explore").random(3)
    assert (a == seeding.generator(7, "explore").random(3)).all()
    assert not (a == seeding.generator(7, "replay").random(3)).any()
    assert seeding.int_seed(7, "worker", 0) != seeding.int_seed(7, "worker", 1)


def test_a_resumed_run_continues_exactly_where_it_stood(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, seed3: Path
) -> None:
    """A run stopped after 20 of 40 episodes and resumed writes what an unbroken run does."""
    whole = (seed3 / "metrics.csv").read_text()
    cfg = replace(SHORT, out=tmp_path / "parts", seed=3, save_every=10)

    def stop_at_20(core, task, eps):  # type: ignore[no-untyped-def]
        if core.episodes == 20:
            raise KeyboardInterrupt  # as Ctrl-C or SIGTERM would
        return play_episode(core, task, eps)

    monkeypatch.setattr(workers.train, "play_episode", stop_at_20)
    assert train(cfg).interrupted
    monkeypatch.undo()
    # As a run killed between saves leaves it: rows past the saved progress (episode 20).
    with (tmp_path / "parts" / "metrics.csv").open("a") as f:
        f.write("21,0.0,0,0.5,,10,\n22,0.0,0,0.5,,10,\n")
    res = train(replace(cfg, resume=True))
    assert not res.interrupted and res.episodes == 40
    assert (tmp_path / "parts" / "metrics.csv").read_text() == whole

    def counts(d: Path) -> list[list[str]]:  # eval.csv without its clock
        return [r.split(",")[:-1] for r in (d / "eval.csv").read_text().splitlines()]

    assert counts(tmp_path / "parts") == counts(seed3)  # env steps and updates go on
    assert res.env_steps == int(counts(seed3)[-1][4])


def test_a_compressed_replay_file_reads_back_exactly_and_rejects_damage(tmp_path: Path) -> None:
    """state_replay.npz: lossless, far smaller than the buffer, damage is a clear error."""
    import numpy as np

    from workers.run_state import RunStateError, load_replay, save_replay

    rng = np.random.default_rng(0)
    image = np.zeros((50, 100, 100), np.float32)
    image[:, 40:50, 40:45] = rng.random((50, 10, 5), dtype=np.float32)  # a block on a table
    state = {"image": image, "action": rng.integers(0, 1000, 50), "reward": rng.random(50)}
    path = tmp_path / "state_replay.npz"
    save_replay(path, state)
    arrays = load_replay(path)
    assert set(arrays) == set(state)
    for k, v in state.items():
        assert arrays[k].dtype == v.dtype and np.array_equal(arrays[k], v)
    assert path.stat().st_size < image.nbytes / 10
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(RunStateError, match="state_replay.npz"):
        load_replay(path)


@pytest.mark.parametrize("dtype", ["float32", "float16"])
def test_a_replay_file_stores_a_successor_once_and_reads_it_back_bit_for_bit(
    tmp_path: Path, dtype: str
) -> None:
    """Two episodes' rows: each successor but an episode's last is the next row's state,
    so the file keeps only those two; a -0.0 against 0.0 successor is kept, not merged."""
    import numpy as np

    from workers.run_state import load_replay, pack_successors, save_replay, unpack_successors

    rng = np.random.default_rng(1)
    maps = rng.random((9, 100, 100)).astype(dtype)  # episode A: 0-4, episode B: 5-8
    image = np.concatenate([maps[0:4], maps[5:9]])
    next_image = np.concatenate([maps[1:5], maps[6:9], maps[0:1]])
    next_image[1, 0, 0] = -0.0
    image[2, 0, 0] = 0.0  # row 1's successor differs from row 2's state in its sign bit
    held = rng.random((8, 26, 26)).astype(np.float32)
    next_held = np.concatenate([held[1:], held[:1]])
    state = {
        "image": image, "next_image": next_image, "held": held, "next_held": next_held,
        "action": np.arange(8), "priority": rng.random(8),
    }  # fmt: skip
    packed = pack_successors(state)
    assert packed["_packed_next_image"].tolist() == [1, 0, 1, 0, 1, 1, 1, 0]
    assert len(packed["next_image"]) == 3 and len(packed["next_held"]) == 1
    path = tmp_path / "state_replay.npz"
    save_replay(path, state)
    arrays = load_replay(path)
    assert set(arrays) == set(state)
    for k, v in state.items():
        assert arrays[k].dtype == v.dtype
        assert arrays[k].tobytes() == v.tobytes(), k  # bit for bit, signed zeros included
    bad = dict(packed)
    bad["_packed_next_image"] = np.ones(8, dtype=bool)  # a mask that leaves out every row
    with pytest.raises(ValueError, match="does not match its mask"):
        unpack_successors(bad)


def test_a_resume_refuses_settings_that_change_what_the_run_learns(tmp_path: Path) -> None:
    """--resume continues the run in --out; a setting it learned with may not change under
    it (the budget, the evaluations and the early stop may), and the error names it."""
    from workers.recipes import resolve

    out = tmp_path / "run"
    given = {"episodes": 6, "eval_every": 3, "eval_episodes": 2}
    base = replace(resolve("grid-disk-3", "deictic", given), out=out, progress=False)
    train(base)
    for changed, name in (({"dqn.lr": 1e-3}, "dqn.lr"), ({"k": 2}, r"k \(the run had 1, now 2\)")):
        cfg = replace(resolve("grid-disk-3", "deictic", {**given, **changed}), out=out)
        with pytest.raises(ValueError, match=f"settings differ: {name}"):
            train(replace(cfg, progress=False, resume=True))
    more = {**given, "episodes": 9, "eval_episodes": 3, "stop_after": 2}
    res = train(
        replace(resolve("grid-disk-3", "deictic", more), out=out, progress=False, resume=True)
    )
    assert res.episodes == 9


def test_the_margin_loss_settings_are_checked_on_resume(tmp_path: Path) -> None:
    """``dqn.demo.margin`` and ``dqn.demo.weight`` are settings of their own (--demo-margin,
    --demo-weight): a resume that changes either is refused, one that keeps them goes on."""
    from workers.recipes import resolve

    out = tmp_path / "run"
    given = {"episodes": 4, "eval_every": 2, "eval_episodes": 2}
    cfg = resolve("grid-disk-3", "deictic", {**given, "dqn.demo.margin": 0.1})
    assert cfg.dqn.demo.margin == 0.1 and cfg.dqn.demo.weight == 1.0
    train(replace(cfg, out=out, progress=False))
    for changed, name in (
        ({}, r"dqn.demo.margin \(the run had 0.1, now 0.8\)"),
        ({"dqn.demo.margin": 0.1, "dqn.demo.weight": 0.0}, "dqn.demo.weight"),
    ):
        again = resolve("grid-disk-3", "deictic", {**given, **changed})
        with pytest.raises(ValueError, match=f"settings differ: {name}"):
            train(replace(again, out=out, progress=False, resume=True))
    same = resolve("grid-disk-3", "deictic", {**given, "episodes": 6, "dqn.demo.margin": 0.1})
    assert train(replace(same, out=out, progress=False, resume=True)).episodes == 6
