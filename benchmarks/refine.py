"""What refinement between lattice poses buys off the lattice, and what it costs.

For each task, the shipped policy runs ``deictic eval --off-lattice --stream
validation`` (in process, floating gripper, fast heightmaps) twice on the same
episode seeds: ``--refine off`` (the baseline, the lattice's best) and
``--refine SPEC`` (shared.learning.refine: the SPEC's local search of Q' about
the best lattice actions). Validation scenes only: a diagnosis, never a
held-out figure. It also times one greedy decision of each, in process, on the
task's own heightmaps (median of ``--timing`` decisions after a warm-up), so the
ratio of their latencies is measured in the same run.

Writes ``refine.csv`` (task, refine, successes, episodes, rate, Wilson 95 %
interval, decision ms) and ``refine.png`` under ``--out``; the last stdout line
is one JSON object of the headline figures.

    python benchmarks/refine.py --tasks peg-in-hole stack-4 --episodes 30 --out /tmp/refine
    python benchmarks/refine.py --checkpoint RUN/best.safetensors --refine 3x9x5 5x9x5
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from run_dirs import deictic_cmd

from shared.stats import wilson
from shared.tables import write_csv

WEAK_OFF_LATTICE = ("peg-in-hole", "stack-4", "cubes-in-row")
"""The tasks whose shipped policies lose most off the lattice (issue 31)."""


def success(
    task: str, spec: str, episodes: int, seed: int, checkpoint: Path | None = None
) -> dict[str, Any]:
    """``deictic eval``'s JSON for ``checkpoint`` (default: the shipped policy of
    ``task``) under ``--refine spec``."""
    policy = ["--task", task] if checkpoint is None else ["--checkpoint", str(checkpoint)]
    cmd = [
        *deictic_cmd(), "eval", *policy, "--off-lattice", "--stream", "validation",
        "--episodes", str(episodes), "--seed", str(seed), "--threads", "1", "--refine", spec,
    ]  # fmt: skip
    t0 = time.perf_counter()
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    got: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    got["wall_s"] = time.perf_counter() - t0
    return got


def decision_ms(
    name: str, specs: list[str], decisions: int, checkpoint: Path | None = None
) -> dict[str, float]:
    """Median milliseconds of one greedy decision of ``checkpoint`` (default: the shipped
    policy) under each spec, interleaved on the same heightmaps (in process, one torch
    thread)."""
    import statistics

    import torch

    from shared.abstraction import HistoryTracker
    from shared.heightmap import HeightmapContract
    from shared.learning.action_selection import QPolicy
    from shared.learning.checkpoint import load_model
    from shared.learning.configs import RefineConfig
    from shared.learning.qmodels import retarget
    from shared.learning.spec import evaluator
    from shared.shipped_policies import shipped_policy
    from shared.tasks import make_task

    torch.set_num_threads(1)
    model, meta = load_model(checkpoint or shipped_policy(name))
    task = make_task(name, **{**meta.task_options, "off_lattice": True})  # as trained
    try:
        obs = [task.reset(seed=10_000 + i) for i in range(max(4, decisions // 4))]
        model = retarget(model, task.lattice, HeightmapContract.of(obs[0].heightmap))
        policies = {
            s: QPolicy(evaluator(model), torch.device("cpu"), refine=RefineConfig.parse(s))
            for s in specs
        }
        times: dict[str, list[float]] = {s: [] for s in specs}
        for i in range(decisions + 3):
            o = obs[i % len(obs)]
            state = HistoryTracker(meta.k, task.crop_size).reset(o.hand)
            for s, p in policies.items():
                t0 = time.perf_counter()
                p.select(o, state)
                if i >= 3:  # warm-up
                    times[s].append((time.perf_counter() - t0) * 1000.0)
        return {s: statistics.median(v) for s, v in times.items()}
    finally:
        task.close()


def plot(rows: list[dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(r["task"] for r in rows))
    specs = list(dict.fromkeys(r["refine"] for r in rows))
    fig, ax = plt.subplots(figsize=(1.8 * len(tasks) + 2, 3.2))
    width = 0.8 / len(specs)
    for j, spec in enumerate(specs):
        for i, t in enumerate(tasks):
            r = next(r for r in rows if r["task"] == t and r["refine"] == spec)
            x = i + (j - (len(specs) - 1) / 2) * width
            err = [[max(0.0, r["rate"] - r["ci_low"])], [max(0.0, r["ci_high"] - r["rate"])]]
            ax.bar(x, r["rate"], width, yerr=err, color=f"C{j}", label=spec if i == 0 else None)
    ax.set_xticks(range(len(tasks)), tasks)
    ax.set_ylim(0, 1.05)
    ax.set_ylabel("success off the lattice (validation)")
    ax.legend(title="--refine")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=list(WEAK_OFF_LATTICE))
    p.add_argument("--refine", nargs="+", default=["3x5x5"], help="specs set against off")
    p.add_argument(
        "--checkpoint",
        type=Path,
        help="measure this policy (its own task) instead of the shipped ones of --tasks",
    )
    p.add_argument("--episodes", type=int, default=30)
    p.add_argument("--seed", type=int, default=5, help="root of the validation episode seeds")
    p.add_argument("--timing", type=int, default=20, help="decisions timed per spec")
    p.add_argument("--out", type=Path, default=Path("runs/bench/refine"))
    a = p.parse_args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    specs = ["off", *a.refine]
    if a.checkpoint is not None:
        from shared.learning.checkpoint import read_checkpoint

        a.tasks = [read_checkpoint(a.checkpoint)[1].task]
    rows: list[dict[str, Any]] = []
    for task in a.tasks:
        ms = decision_ms(task, specs, a.timing, a.checkpoint)
        for spec in specs:
            got = success(task, spec, a.episodes, a.seed, a.checkpoint)
            n = int(got["episodes"])
            k = round(got["success_rate"] * n)
            low, high = wilson(k, n)
            rows.append(
                {
                    "task": task, "refine": spec, "successes": k, "episodes": n,
                    "rate": k / n, "ci_low": low, "ci_high": high,
                    "decision_ms": ms[spec], "eval_wall_s": got["wall_s"],
                }
            )  # fmt: skip
            print(json.dumps(rows[-1]), file=sys.stderr, flush=True)
    write_csv(a.out / "refine.csv", rows)
    plot(rows, a.out / "refine.png")
    head: dict[str, Any] = {"refine": a.refine, "episodes": a.episodes, "stream": "validation"}
    if a.checkpoint is not None:
        head["checkpoint"] = str(a.checkpoint)
    for task in a.tasks:
        off, *ons = (next(r for r in rows if r["task"] == task and r["refine"] == s) for s in specs)
        head[task] = {"off": off["rate"], "decision_ms_off": round(off["decision_ms"], 2)}
        for on in ons:
            head[task][on["refine"]] = {
                "refined": on["rate"],
                "gain_points": round(100 * (on["rate"] - off["rate"]), 1),
                "decision_ms": round(on["decision_ms"], 2),
                "decision_ms_ratio": round(on["decision_ms"] / off["decision_ms"], 2),
            }
    print(json.dumps(head))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
