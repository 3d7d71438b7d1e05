"""Reproduce the paper's Figure 2 and Figure 3 (right) on grid-disk.

Figure 2: flat dueling DQN on 3x3, 4x4 and 5x5 grids. Figure 3 (right):
deictic vs flat DQN on 5x5. Every curve is the greedy success rate measured
every ``--eval-every`` episodes, mean ± std over ``--seeds`` seeds, all curves
trained for the same number of episodes (epsilon decays over the whole run).

Writes ``curves.csv`` (every evaluation point), ``summary.csv`` (per run),
``fig2_flat_dqn.png`` and ``fig3_deictic_vs_dqn.png`` under ``--out``, and
prints one JSON object of the headline figures as its last line.

    python benchmarks/grid_disk.py                 # full run (about 40 min on 2 cores)
    python benchmarks/grid_disk.py --seeds 2 --episodes 600   # a quick look
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from shared.tables import read_csv, write_csv
from workers.curves import plot_mean_std
from workers.recipes import resolve
from workers.train import train

CURVES: tuple[tuple[str, int], ...] = (("dqn", 3), ("dqn", 4), ("dqn", 5), ("deictic", 5))
TARGET = 0.9


@dataclass(frozen=True)
class Run:
    """One training run of the benchmark."""

    algo: str
    size: int
    seed: int
    episodes: int
    eval_every: int
    eval_episodes: int
    out: Path

    @property
    def curve(self) -> str:
        return f"{self.algo}-{self.size}"


@dataclass(frozen=True)
class RunResult:
    """The greedy-evaluation curve of one run."""

    curve: str
    seed: int
    episode: list[int]
    success: list[float]
    wall_s: float


def run_one(run: Run) -> RunResult:
    """Train one run; return its evaluation points and wall-clock."""
    settings = {"episodes": run.episodes, "eval_every": run.eval_every}
    settings["eval_episodes"] = run.eval_episodes
    where = {"seed": run.seed, "out": run.out, "device": "cpu", "threads": 1, "progress": False}
    res = train(resolve(f"grid-disk-{run.size}", run.algo, settings, where))  # the task's recipe
    rows = read_csv(run.out / "eval.csv")
    return RunResult(
        run.curve,
        run.seed,
        [int(r["episode"]) for r in rows],
        [float(r["greedy_success"]) for r in rows],
        res.wall_s,
    )


def episodes_to(x: list[int], y: list[float], target: float) -> int | None:
    """First evaluated episode whose greedy success reaches ``target``, else None."""
    for e, s in zip(x, y, strict=True):
        if s >= target:
            return int(e)
    return None


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--episodes", type=int, default=8000)
    ap.add_argument("--eval-every", type=int, default=100)
    ap.add_argument("--eval-episodes", type=int, default=50)
    ap.add_argument("--workers", type=int, default=2, help="parallel training processes")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/grid_disk"))
    a = ap.parse_args()
    t0 = time.perf_counter()
    a.out.mkdir(parents=True, exist_ok=True)
    runs = [
        Run(
            algo,
            n,
            seed,
            a.episodes,
            a.eval_every,
            a.eval_episodes,
            a.out / "runs" / f"{algo}-{n}-s{seed}",
        )
        for algo, n in CURVES
        for seed in range(a.seeds)
    ]
    # Longest runs first so the pool stays busy to the end.
    runs.sort(key=lambda r: (r.algo != "dqn", -r.size))
    with ProcessPoolExecutor(max_workers=a.workers) as pool:
        results = list(pool.map(run_one, runs))

    results.sort(key=lambda r: (r.curve, r.seed))
    points = [
        {"curve": r.curve, "seed": r.seed, "episode": e, "greedy_success": s}
        for r in results
        for e, s in zip(r.episode, r.success, strict=True)
    ]
    write_csv(a.out / "curves.csv", points, ("curve", "seed", "episode", "greedy_success"))

    # A run that never reaches the target counts as the whole budget (a lower bound).
    hits: dict[str, list[int]] = {}
    misses: dict[str, int] = {}
    summary = []
    for r in results:
        hit = episodes_to(r.episode, r.success, TARGET)
        summary.append(
            {
                "curve": r.curve,
                "seed": r.seed,
                "episodes_to_90": "" if hit is None else hit,
                "final_greedy_success": r.success[-1],
                "wall_s": round(r.wall_s, 1),
            }
        )
        hits.setdefault(r.curve, []).append(a.episodes if hit is None else hit)
        misses[r.curve] = misses.get(r.curve, 0) + (hit is None)
    write_csv(a.out / "summary.csv", summary)

    curves: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for name in hits:
        rs = [r for r in results if r.curve == name]
        curves[name] = (np.asarray(rs[0].episode), np.asarray([r.success for r in rs]))
    plot_mean_std(
        a.out / "fig2_flat_dqn.png",
        "Figure 2: flat DQN on grid-disk",
        {f"DQN {n}x{n}": curves[f"dqn-{n}"] for n in (3, 4, 5)},
    )
    plot_mean_std(
        a.out / "fig3_deictic_vs_dqn.png",
        "Figure 3 (right): deictic vs flat DQN, 5x5",
        {"deictic DQN 5x5": curves["deictic-5"], "flat DQN 5x5": curves["dqn-5"]},
    )

    mean_to = {k: float(np.mean(v)) for k, v in hits.items()}
    mean_curve_to = {
        k: episodes_to([int(e) for e in x], [float(v) for v in y.mean(axis=0)], TARGET)
        for k, (x, y) in curves.items()
    }
    headline = {
        "episodes_to_90_mean": mean_to,
        "episodes_to_90_mean_curve": mean_curve_to,
        "runs_not_reaching_90": misses,
        "speedup_5x5": mean_to["dqn-5"] / mean_to["deictic-5"],
        "flat_grows_with_n": mean_to["dqn-3"] < mean_to["dqn-4"] < mean_to["dqn-5"],
        "seeds": a.seeds,
        "episodes": a.episodes,
        "machine": f"{platform.machine()} {platform.processor() or ''}".strip(),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    (a.out / "headline.json").write_text(json.dumps(headline, indent=2))
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
