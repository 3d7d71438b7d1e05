"""Issue 17's ablations: demonstrations, gripper symmetry and the foveated patch, alone
and combined, each against the task's recipe, under the evaluation protocol.

Each run is ``deictic train --task T --seed S`` with the task's recipe plus one
variant's flags (``VARIANTS``; ``a+b`` combines two), resumable, in
``--runs/<task>/<variant>-seed<S>``. For each run it reports:

- ``steps_to_figure`` and ``wall_s_to_figure``: environment steps and wall seconds
  at the first validation evaluation at the task's last stage whose success met
  the task's figure (``paper_tasks.TASKS``), blank when none did;
- ``test_success`` with its Wilson interval: ``deictic eval`` of the policy the run
  chose on validation episodes, on the task's ``test`` split and the test seed
  stream, at the task's last stage (a run stuck at a coarse stage is judged on the
  full task, never on its own stage).

Writes under ``--out``: ``runs.csv``, ``summary.csv`` (mean over seeds with 95%
t-intervals), ``ablations.png``; prints one JSON object last.

    python benchmarks/ablations.py --tasks stack-4 --variants recipe scratch symmetric fovea
    python benchmarks/ablations.py --tasks block-align --variants recipe demos --seeds 0 1
"""

from __future__ import annotations

import argparse
import json
import os
import platform
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import run_dirs
from paper_tasks import TASKS
from run_dirs import deictic_cmd, groups, saved_figure, stage_reached, t_interval

from shared.seeding import SPAN, STREAMS
from shared.tables import read_csv, write_csv
from shared.tasks import task_layout

VARIANTS: dict[str, tuple[str, ...]] = {
    "recipe": (),
    "scratch": ("--demos", "0", "--demo-pretrain", "0", "--eps-start", "0.5"),
    "demos": ("--demos", "6", "--demo-pretrain", "200"),
    "demos-eps02": ("--demos", "6", "--demo-pretrain", "200", "--eps-start", "0.2"),
    "margin01": ("--demo-margin", "0.1"),
    "no-margin": ("--demo-weight", "0"),
    "short-window": ("--stage-window", "30", "--stage-greedy-every", "2"),
    "symmetric": ("--symmetric",),
    "fovea": ("--fovea", "3"),
    "no-fovea": ("--fovea", "0"),
    "demos-recipe": ("--recipe", "demos"),
    "workers2": ("--workers", "2"),
}
"""Flags each variant adds to the task's recipe (the recipe's own value where it has one:
the paper tasks' recipes already learn from 12 demonstrations per stage)."""
TEST_SEED = STREAMS.index("test") * SPAN + 800_000_000
"""Root of a run's test episodes: the test stream, apart from paper_tasks' robot tests."""


def variant_flags(variant: str) -> list[str]:
    """The flags of ``a+b``: each part's, in order."""
    out: list[str] = []
    for part in variant.split("+"):
        if part not in VARIANTS:
            raise SystemExit(f"unknown variant {part!r}; known: {', '.join(VARIANTS)}")
        out += VARIANTS[part]
    return out


def train_command(
    task: str, variant: str, seed: int, d: Path, budget: list[str] | None = None
) -> list[str]:
    return [
        *deictic_cmd(), "train", "--task", task, "--seed", str(seed), "--threads", "1",
        "--out", str(d), "--resume", "--no-progress", *variant_flags(variant), *(budget or []),
    ]  # fmt: skip


def to_figure(d: Path, last: int, figure: float) -> tuple[int | None, float | None]:
    """(env steps, wall s) at the first validation evaluation at stage ``last`` that met
    ``figure``; (None, None) when none did."""
    for r in read_csv(d / "eval.csv"):
        if r["stage"] == str(last) and float(r["greedy_success"]) >= figure:
            return int(r["env_steps"]), float(r["wall_s"])
    return None, None


def test(task: str, d: Path, seed: int, final: int, episodes: int) -> dict[str, object]:
    """``deictic eval`` of the run's chosen policy at the task's last stage ``final`` (0:
    a task without stages), test split and stream; kept in ``test.json`` while the policy
    is unchanged."""
    ckpt, done = d / "best.safetensors", d / "test.json"
    policy = run_dirs.sha256(ckpt)
    kept = run_dirs.kept_result(done, episodes, policy)
    if kept is not None:
        return kept
    cmd = [
        *deictic_cmd(), "eval", "--checkpoint", str(ckpt), "--task", task,
        "--episodes", str(episodes), "--seed", str(TEST_SEED + seed * 10_000),
        "--stream", "test", "--split", TASKS[task].split, "--no-off-lattice",
        "--threads", "1", "--episodes-csv", str(d / "test_episodes.csv"),
    ]  # fmt: skip
    if final:
        cmd += ["--stage", str(final)]
    res = run_dirs.last_json(cmd)
    res.update(command=" ".join(cmd), policy_sha256=policy)
    done.write_text(json.dumps(res, indent=1) + "\n")
    return res


def run_one(task: str, variant: str, seed: int, a: argparse.Namespace) -> dict[str, object]:
    d = a.runs / task / f"{variant}-seed{seed}"
    budget = [f for flag, v in (("--episodes", a.episodes), ("--stop-after", a.stop_after))
              if v is not None for f in (flag, str(v))]  # fmt: skip
    summary = run_dirs.train(train_command(task, variant, seed, d, budget), d)
    final = len(task_layout(task).stages or ())
    last, _, _ = stage_reached(d)
    steps, wall = to_figure(d, final, TASKS[task].figure) if last == final else (None, None)
    res = test(task, d, seed, final, a.test_episodes)
    return {
        "task": task,
        "variant": variant,
        "seed": seed,
        "figure": TASKS[task].figure,
        "last_stage": last,
        "final_stage": final,
        "steps_to_figure": steps,
        "wall_s_to_figure": None if wall is None else round(wall),
        "test_success": res["success_rate"],
        "test_ci_low": round(float(str(res["ci_low"])), 4),
        "test_ci_high": round(float(str(res["ci_high"])), 4),
        "test_episodes": res["episodes"],
        "train_episodes": summary.get("episodes_done"),
        "env_steps": summary.get("env_steps"),
        "train_wall_s": summary.get("wall_s"),
        "command": summary.get("command"),
    }


def summarise(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    out = []
    for (task, variant), mine in groups(rows, "task", "variant"):
        m, lo, hi = t_interval([float(str(r["test_success"])) for r in mine])
        reached = [r for r in mine if r["steps_to_figure"] is not None]
        steps = [float(str(r["steps_to_figure"])) for r in reached]
        walls = [float(str(r["wall_s_to_figure"])) for r in reached]
        out.append(
            {
                "task": task,
                "variant": variant,
                "seeds": len(mine),
                "reached_figure": len(reached),
                "mean_steps_to_figure": round(float(np.mean(steps))) if steps else None,
                "max_steps_to_figure": round(max(steps)) if steps else None,
                "mean_wall_s_to_figure": round(float(np.mean(walls))) if walls else None,
                "test_mean": round(m, 4),
                "test_t95_low": round(lo, 4),
                "test_t95_high": round(hi, 4),
                "figure": mine[0]["figure"],
            }
        )
    return out


def plot(summary: list[dict[str, object]], png: Path) -> None:
    """Test success per task and variant (mean over seeds, t-interval bars)."""
    with saved_figure(png, "task / variant", "test-split success", size=(9, 4)) as ax:
        labels = [f"{s['task']}\n{s['variant']}" for s in summary]
        x = np.arange(len(summary))
        m = np.array([float(str(s["test_mean"])) for s in summary])
        lo = m - np.array([float(str(s["test_t95_low"])) for s in summary])
        hi = np.array([float(str(s["test_t95_high"])) for s in summary]) - m
        ax.bar(x, m, yerr=[lo, hi], capsize=3, label="mean over seeds, 95% t-interval")
        ax.set_xticks(x, labels, fontsize=7)
        ax.set_ylim(0, 1.05)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["stack-4"], choices=list(TASKS))
    ap.add_argument("--variants", nargs="+", default=["recipe", "scratch"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    ap.add_argument("--runs", type=Path, default=Path("benchmarks/out/ablations/runs"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/ablations"))
    ap.add_argument("--test-episodes", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (one core each)")
    ap.add_argument("--episodes", type=int, help="every run's budget (default: the recipe's)")
    ap.add_argument("--stop-after", type=int, help="end a run after n final-stage evaluations pass")
    a = ap.parse_args()
    for v in a.variants:
        variant_flags(v)  # unknown names fail before anything runs
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, v, s) for t in a.tasks for v in a.variants for s in a.seeds]
    with ThreadPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(lambda j: run_one(j[0], j[1], j[2], a), jobs))
    write_csv(a.out / "runs.csv", rows)
    summary = summarise(rows)
    write_csv(a.out / "summary.csv", summary)
    plot(summary, a.out / "ablations.png")
    headline: dict[str, object] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        **{
            f"{s['task']}/{s['variant']}": {
                "test": [s["test_mean"], s["test_t95_low"], s["test_t95_high"]],
                "steps_to_figure": s["mean_steps_to_figure"],
                "reached": f"{s['reached_figure']}/{s['seeds']}",
            }
            for s in summary
        },
    }
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
