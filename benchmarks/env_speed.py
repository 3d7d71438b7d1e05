"""Simulation speed: environment steps per second (one primitive + the next observation).

For every simulated task, runs oracle episodes in one process with the fast
observation path (orthographic render) and with the robot's path (four
perspective depth views stitched), and reports steps/s of each, their ratio and
the oracle's success (a faster simulator must not solve fewer episodes).

``--before TREE`` also measures another source tree (a git worktree of an older
commit, say) in the same run: each task and path is measured in its own process,
the two trees taking turns, so both see the same machine, and the JSON gives
after/before ratios. Writes ``env_speed.csv`` and ``env_speed.png`` under
``--out`` and prints one JSON object of the headline figures as its last line.

    python benchmarks/env_speed.py                           # about 2 minutes
    python benchmarks/env_speed.py --steps 20                # a quick look
    git worktree add --detach /tmp/before HEAD~3
    python benchmarks/env_speed.py --before /tmp/before      # before and after
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from run_dirs import saved_figure

from shared.tables import write_csv

OBSERVATIONS = ("fast", "stitched")


def measure(name: str, observation: str, steps: int, seed: int) -> dict[str, float]:
    """Oracle steps/s of one task, timing ``step`` only (resets excluded), and the
    fraction of the episodes that ended that the oracle solved."""
    from shared.tasks import make_task

    task = make_task(name, observation=observation)
    try:
        task.reset(seed=seed)
        busy, done, ended, solved = 0.0, 0, 0, 0
        while done < steps:
            action = task.oracle()
            t0 = time.perf_counter()
            res = task.step(action)
            busy += time.perf_counter() - t0
            done += 1
            if res.terminated or res.truncated:
                ended += 1
                solved += bool(res.info.get("success"))
                task.reset()
        return {"steps_per_s": done / busy, "solved": solved / ended if ended else float("nan")}
    finally:
        task.close()


def measure_in(tree: Path | None, name: str, observation: str, steps: int, seed: int) -> dict:
    """:func:`measure` in a fresh process importing the project from ``tree``
    (None: this checkout)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree.resolve())
    cmd = [sys.executable, __file__, "--one", name, observation]
    cmd += ["--steps", str(steps), "--seed", str(seed)]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="timed fast-path steps per task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before", type=Path, help="another source tree to measure in the same run")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/env_speed"))
    ap.add_argument("--one", nargs=2, metavar=("TASK", "OBSERVATION"), help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(measure(a.one[0], a.one[1], a.steps, a.seed)))
        return
    from shared.tasks import TASKS

    a.out.mkdir(parents=True, exist_ok=True)
    trees: dict[str, Path | None] = {"after": None}
    if a.before is not None:
        trees = {"before": a.before, "after": None}
    names = [n for n, spec in TASKS.items() if spec.simulated]
    rows: list[dict[str, Any]] = []
    for name in names:
        for obs in OBSERVATIONS:
            steps = a.steps if obs == "fast" else max(a.steps // 3, 5)
            for arm, tree in trees.items():
                m = measure_in(tree, name, obs, steps, a.seed)
                rows.append({"task": name, "observation": obs, "arm": arm, "steps": steps, **m})
                print(
                    f"{name:14s} {obs:8s} {arm:6s} {m['steps_per_s']:6.1f} steps/s"
                    f"  oracle solved {m['solved']:.2f}",
                    flush=True,
                )
    write_csv(a.out / "env_speed.csv", rows)

    def rate(task: str, obs: str, arm: str) -> float:
        return next(
            float(r["steps_per_s"])
            for r in rows
            if r["task"] == task and r["observation"] == obs and r["arm"] == arm
        )

    x = np.arange(len(names))
    width = 0.8 / (2 * len(trees))
    with saved_figure(a.out / "env_speed.png", "task", "steps / s (one process)", (8, 4)) as ax:
        i = 0
        for obs in OBSERVATIONS:
            for arm in trees:
                ax.bar(
                    x + (i - len(trees) + 0.5) * width,
                    [rate(n, obs, arm) for n in names],
                    width,
                    label=f"{obs}, {arm}" if a.before else obs,
                )
                i += 1
        ax.axhline(100, color="grey", ls="--", lw=0.8)
        ax.set_xticks(x, names, rotation=20)
    head: dict[str, object] = {}
    for obs in OBSERVATIONS:
        now = {n: rate(n, obs, "after") for n in names}
        head[f"{obs}_steps_per_s"] = {n: round(v, 1) for n, v in now.items()}
        head[f"{obs}_min"] = round(min(now.values()), 1)
        if a.before is not None:
            ratios = [now[n] / rate(n, obs, "before") for n in names]
            head[f"{obs}_after_over_before"] = {
                n: round(r, 2) for n, r in zip(names, ratios, strict=True)
            }
            head[f"{obs}_after_over_before_min"] = round(min(ratios), 2)
    solved = [float(r["solved"]) for r in rows if r["arm"] == "after"]
    head["oracle_solved_min"] = round(min(s for s in solved if s == s), 2)
    fast = np.mean([rate(n, "fast", "after") for n in names])
    head["fast_over_stitched"] = round(
        float(fast / np.mean([rate(n, "stitched", "after") for n in names])), 2
    )
    head["machine"] = platform.machine()
    print(json.dumps(head))


if __name__ == "__main__":
    main()
