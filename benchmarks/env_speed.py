"""Simulation speed: environment steps per second (one primitive + the next observation).

For every simulated task, runs oracle episodes in one process with the fast
observation path (orthographic render) and with the robot's path (four
perspective depth views stitched), and reports steps/s of each and their
ratio. Writes ``env_speed.csv`` and ``env_speed.png`` under ``--out`` and prints
one JSON object of the headline figures as its last line.

    python benchmarks/env_speed.py              # about 2 minutes on 2 cores
    python benchmarks/env_speed.py --steps 20   # a quick look
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from shared.tasks import TASKS, make_task  # noqa: E402


@dataclass(frozen=True)
class Row:
    """Speeds of one task."""

    task: str
    fast_steps_per_s: float
    stitched_steps_per_s: float


def steps_per_second(name: str, observation: str, steps: int, seed: int) -> float:
    """Oracle steps/s of one task, timing ``step`` only (resets excluded)."""
    task = make_task(name, observation=observation)
    try:
        task.reset(seed=seed)
        busy, done = 0.0, 0
        while done < steps:
            action = task.oracle()
            t0 = time.perf_counter()
            res = task.step(action)
            busy += time.perf_counter() - t0
            done += 1
            if res.terminated or res.truncated:
                task.reset()
        return done / busy
    finally:
        task.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="timed steps per task and path")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/env_speed"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    names = [n for n, spec in TASKS.items() if spec.simulated]
    rows = []
    for name in names:
        fast = steps_per_second(name, "fast", a.steps, a.seed)
        stitched = steps_per_second(name, "stitched", max(a.steps // 3, 5), a.seed)
        rows.append(Row(name, fast, stitched))
        print(f"{name:14s} fast {fast:6.1f} steps/s   stitched {stitched:6.1f} steps/s")
    with open(a.out / "env_speed.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(asdict(rows[0])))
        w.writeheader()
        w.writerows(asdict(r) for r in rows)
    x = np.arange(len(rows))
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax.bar(x - 0.2, [r.fast_steps_per_s for r in rows], 0.4, label="fast (orthographic)")
    ax.bar(x + 0.2, [r.stitched_steps_per_s for r in rows], 0.4, label="stitched (4 depth views)")
    ax.axhline(30, color="grey", ls="--", lw=0.8)
    ax.set_xticks(x, [r.task for r in rows], rotation=20)
    ax.set_ylabel("steps / s (one process)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(a.out / "env_speed.png", dpi=120)
    fast_all = [r.fast_steps_per_s for r in rows]
    stitched_all = [r.stitched_steps_per_s for r in rows]
    print(
        json.dumps(
            {
                "fast_steps_per_s": {r.task: round(r.fast_steps_per_s, 1) for r in rows},
                "stitched_steps_per_s": {r.task: round(r.stitched_steps_per_s, 1) for r in rows},
                "fast_min": round(min(fast_all), 1),
                "stitched_min": round(min(stitched_all), 1),
                "fast_over_stitched": round(float(np.mean(fast_all) / np.mean(stitched_all)), 2),
                "machine": platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
