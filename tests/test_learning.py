"""Toy problems that must be learned to a threshold (tiny budgets)."""

from __future__ import annotations

import csv
from pathlib import Path

import pytest
from conftest import quick_run

from workers.train import train


@pytest.mark.slow
def test_deictic_dqn_learns_grid_disk_3(tmp_path: Path) -> None:
    res = train(
        quick_run(tmp_path, "grid-disk-3", algo="deictic", episodes=250, seed=1, eval_every=50)
    )
    assert res.final_eval.success_rate >= 0.9
    assert res.final_eval.mean_steps <= 2.5  # pick, then place


@pytest.mark.slow
def test_deictic_k2_learns_grid_disk_3(tmp_path: Path) -> None:
    res = train(quick_run(tmp_path, "grid-disk-3", algo="deictic", k=2, episodes=250, seed=2))
    assert res.final_eval.success_rate >= 0.9


@pytest.mark.slow
def test_flat_dqn_learns_grid_disk_3(tmp_path: Path) -> None:
    res = train(
        quick_run(tmp_path, "grid-disk-3", algo="dqn", episodes=1200, seed=0, eval_every=200)
    )
    assert res.final_eval.success_rate >= 0.8


@pytest.mark.parametrize("algo", ["deictic", "dqn"])
def test_outputs(tmp_path: Path, algo: str) -> None:
    res = train(
        quick_run(
            tmp_path, "grid-disk-4", algo=algo, episodes=12, seed=0, eval_every=5, eval_episodes=3
        )
    )
    with open(tmp_path / "metrics.csv") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 12
    assert list(rows[0]) == ["episode", "reward", "success", "epsilon", "loss", "steps", "stage"]
    assert float(rows[0]["epsilon"]) == 1.0 and float(rows[-1]["epsilon"]) == pytest.approx(0.1)
    with open(tmp_path / "eval.csv") as f:
        evals = [int(r["episode"]) for r in csv.DictReader(f)]
    assert evals == [5, 10, 12]
    assert res.checkpoint.is_file() and (tmp_path / "curve.png").stat().st_size > 1000
    assert res.env_steps == sum(int(r["steps"]) for r in rows)


def test_an_interrupted_run_keeps_its_log(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    import workers.train

    real = workers.train.play_episode
    calls = {"n": 0}

    def flaky(core, task, eps):  # type: ignore[no-untyped-def]
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real(core, task, eps)

    monkeypatch.setattr(workers.train, "play_episode", flaky)
    res = train(quick_run(tmp_path, "grid-disk-3", episodes=10, eval_every=2, eval_episodes=2))
    # Ctrl-C during episode 4: the three finished episodes are kept, and so is the model.
    assert res.interrupted and res.episodes == 3
    with open(tmp_path / "metrics.csv") as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [1, 2, 3]
    with open(tmp_path / "eval.csv") as f:
        assert [int(r["episode"]) for r in csv.DictReader(f)] == [2]
    assert res.checkpoint.is_file() and (tmp_path / "curve.png").is_file()


@pytest.mark.slow
def test_the_early_stop_ends_a_solved_run_and_a_resume_keeps_it_ended(tmp_path: Path) -> None:
    from dataclasses import replace

    cfg = quick_run(
        tmp_path,
        "grid-disk-3",
        algo="deictic",
        episodes=1000,
        seed=1,
        eval_every=25,
        eval_episodes=20,
        stop_after=2,
        stop_success=0.9,
    )
    res = train(cfg)
    with open(tmp_path / "eval.csv") as f:
        rates = [float(r["greedy_success"]) for r in csv.DictReader(f)]
    assert res.solved and not res.interrupted and res.episodes < 1000
    assert res.episodes == 25 * len(rates)  # it stopped right after an evaluation
    assert min(rates[-2:]) >= 0.9  # the two that stopped it
    assert not any(a >= 0.9 and b >= 0.9 for a, b in zip(rates[:-2], rates[1:-1], strict=True))
    again = train(replace(cfg, resume=True))
    assert again.solved and again.episodes == res.episodes  # nothing more to learn


@pytest.mark.slow
def test_without_the_early_stop_a_run_spends_its_budget(tmp_path: Path) -> None:
    res = train(quick_run(tmp_path, "grid-disk-3", episodes=60, seed=1, eval_every=20))
    assert not res.solved and res.episodes == 60
