"""Simulation speed: environment steps per second (one primitive + the next observation).

For every simulated task, runs oracle episodes in one process with the fast
observation path (orthographic render) and with the robot's path (four
perspective depth views stitched), each with both renderers (``raster``, the
default: rays cast at the scene's shapes; ``tiny``: pybullet's TinyRenderer),
and reports steps/s of each, the raster/tiny ratios and the oracle's success (a
faster simulator must not solve fewer episodes).

Each task, path and renderer is measured in its own process, the arms taking
turns, so all see the same machine. ``--before TREE`` adds another source tree
(a git worktree of an older commit, say), measured with its default renderer,
and the JSON gives raster/before ratios too. Writes ``env_speed.csv`` and
``env_speed.png`` under ``--out`` and prints one JSON object of the headline
figures as its last line.

    python benchmarks/env_speed.py                           # about 4 minutes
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
TARGETS = {"fast": 150, "stitched": 25}
"""Steps/s each path should reach on every task in one process (issue 28)."""


def measure(
    name: str, observation: str, steps: int, seed: int, renderer: str | None
) -> dict[str, float]:
    """Oracle steps/s of one task, timing ``step`` only (resets excluded), and the
    fraction of the episodes that ended that the oracle solved. ``renderer`` None
    keeps the tree's default (a tree older than the option has no other)."""
    from shared.tasks import make_task

    options: dict[str, object] = {"observation": observation}
    if renderer is not None:
        from shared.sim.scene import WorkspaceConfig

        options["workspace"] = WorkspaceConfig(renderer=renderer)
    task = make_task(name, **options)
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


def measure_in(
    tree: Path | None, name: str, observation: str, steps: int, seed: int, renderer: str | None
) -> dict:
    """:func:`measure` in a fresh process importing the project from ``tree``
    (None: this checkout)."""
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree.resolve())
    cmd = [sys.executable, __file__, "--one", name, observation]
    cmd += ["--steps", str(steps), "--seed", str(seed)]
    if renderer is not None:
        cmd += ["--renderer", renderer]
    out = subprocess.run(cmd, env=env, check=True, capture_output=True, text=True).stdout
    return dict(json.loads(out.strip().splitlines()[-1]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=60, help="timed fast-path steps per task")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--before", type=Path, help="another source tree to measure in the same run")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/env_speed"))
    ap.add_argument("--one", nargs=2, metavar=("TASK", "OBSERVATION"), help=argparse.SUPPRESS)
    ap.add_argument("--renderer", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.one:
        print(json.dumps(measure(a.one[0], a.one[1], a.steps, a.seed, a.renderer)))
        return
    from shared.sim.camera import RENDERERS
    from shared.tasks import TASKS

    a.out.mkdir(parents=True, exist_ok=True)
    # arm: (source tree, renderer); the default renderer first.
    arms: dict[str, tuple[Path | None, str | None]] = {r: (None, r) for r in RENDERERS}
    if a.before is not None:
        arms["before"] = (a.before, None)
    names = [n for n, spec in TASKS.items() if spec.simulated]
    rows: list[dict[str, Any]] = []
    for name in names:
        for obs in OBSERVATIONS:
            steps = a.steps if obs == "fast" else max(a.steps // 3, 5)
            for arm, (tree, renderer) in arms.items():
                m = measure_in(tree, name, obs, steps, a.seed, renderer)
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
    width = 0.8 / (2 * len(arms))
    with saved_figure(a.out / "env_speed.png", "task", "steps / s (one process)", (8, 4)) as ax:
        i = 0
        for obs in OBSERVATIONS:
            for arm in arms:
                ax.bar(
                    x + (i - len(arms) + 0.5) * width,
                    [rate(n, obs, arm) for n in names],
                    width,
                    label=f"{obs}, {arm}",
                )
                i += 1
        for target in TARGETS.values():
            ax.axhline(target, color="grey", ls="--", lw=0.8)
        ax.set_xticks(x, names, rotation=20)
    new = RENDERERS[0]
    head: dict[str, object] = {}
    for obs in OBSERVATIONS:
        now = {n: rate(n, obs, new) for n in names}
        head[f"{obs}_steps_per_s"] = {n: round(v, 1) for n, v in now.items()}
        head[f"{obs}_min"] = round(min(now.values()), 1)
        head[f"{obs}_meets_{TARGETS[obs]}"] = min(now.values()) >= TARGETS[obs]
        for other in [arm for arm in arms if arm != new]:
            then = {n: rate(n, obs, other) for n in names}
            ratios = {n: now[n] / then[n] for n in names}
            head[f"{obs}_steps_per_s_{other}"] = {n: round(v, 1) for n, v in then.items()}
            head[f"{obs}_{new}_over_{other}"] = {n: round(r, 2) for n, r in ratios.items()}
            head[f"{obs}_{new}_over_{other}_min"] = round(min(ratios.values()), 2)
            print(
                f"{obs:8s} {new}/{other}: " + ", ".join(f"{n} {r:.2f}" for n, r in ratios.items())
            )
    solved = [float(r["solved"]) for r in rows]
    head["oracle_solved_min"] = round(min(s for s in solved if s == s), 2)
    fast = np.mean([rate(n, "fast", new) for n in names])
    head["fast_over_stitched"] = round(
        float(fast / np.mean([rate(n, "stitched", new) for n in names])), 2
    )
    head["machine"] = platform.machine()
    print(json.dumps(head))


if __name__ == "__main__":
    main()
