"""Where one training step's time goes, in one process (issue: training throughput).

Builds the task's recipe at a fixed curriculum stage (block-align stage 8 by
default: 26,912 actions), fills replay past ``learning_starts``, then times
``--steps`` training steps section by section (shared.profiling):

- select: action selection (the dense Q of every action, masks, epsilon-greedy),
  including value (V' updates at selection)
- env_step: the simulated primitive, including observe (the next heightmap)
- observers: replay_add and learn (sample, target, forward, backward,
  optimizer, priorities)

The baseline measured in the same run is the bare environment: the same task
stepped by its oracle, no learning. ``--before TREE`` also profiles another
source tree (a git worktree of an older commit) with its own copy of this
script, first, in the same run: ``before_after.csv`` and ``before_after.png``
put the two profiles side by side. Writes ``train_profile.csv`` and
``train_profile.png`` under ``--out``; the last line is one JSON object.

    python benchmarks/train_profile.py                      # block-align stage 8, 200 steps
    python benchmarks/train_profile.py --stage 5 --steps 100
    python benchmarks/train_profile.py --algo dqn --stage 2 --steps 100   # the flat arm
    git worktree add --detach /tmp/before 4437eb9
    python benchmarks/train_profile.py --before /tmp/before       # before and after
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from run_dirs import last_json  # noqa: E402

from shared.profiling import Sections  # noqa: E402
from shared.tables import write_csv  # noqa: E402
from shared.tasks import make_task  # noqa: E402
from workers.recipes import resolve  # noqa: E402
from workers.train import open_task, play_episode, start  # noqa: E402

NESTED = {
    "select": ("value",),
    "env_step": ("observe",),
    "observers": ("replay_add", "learn"),
    "learn": ("sample", "target", "forward", "backward", "optimizer", "priorities"),
}
"""Each section and the sections timed inside it."""


def bare_env_steps_per_s(task_name: str, options: dict[str, object], steps: int) -> float:
    """The baseline: the task stepped by its oracle, no model, no learning."""
    task = make_task(task_name, **options)
    try:
        task.reset(seed=0)
        t0, n = time.perf_counter(), 0
        while n < steps:
            res = task.step(task.oracle())
            n += 1
            if res.terminated or res.truncated:
                task.reset()
        return n / (time.perf_counter() - t0)
    finally:
        task.close()


def profile_in(tree: Path, a: argparse.Namespace) -> dict[str, Any]:
    """The JSON line of ``tree``'s own train_profile.py, run with this run's settings."""
    cmd = [sys.executable, str(tree / "benchmarks" / "train_profile.py"), "--task", a.task]
    cmd += ["--stage", str(a.stage), "--steps", str(a.steps), "--threads", str(a.threads)]
    return last_json([*cmd, "--out", str((a.out / "before").resolve())], tree)


def before_after(out: Path, before: dict[str, Any], after: dict[str, Any]) -> None:
    """before_after.csv and .png: each section's ms per step in both trees."""
    b, n = before["ms_per_step"], after["ms_per_step"]
    names = [k for k in n if k in b] + [k for k in b if k not in n]
    rows = [{"section": k, "before_ms": b.get(k), "after_ms": n.get(k)} for k in names]
    rows.append(
        {
            "section": "env_steps_per_s",
            "before_ms": before["env_steps_per_s"],
            "after_ms": after["env_steps_per_s"],
        }
    )
    write_csv(out / "before_after.csv", rows)
    fig, ax = plt.subplots(figsize=(7, 4.5))
    ys = range(len(names))
    ax.barh([y - 0.2 for y in ys], [float(b.get(k) or 0) for k in names], 0.4, label="before")
    ax.barh([y + 0.2 for y in ys], [float(n.get(k) or 0) for k in names], 0.4, label="after")
    ax.set_yticks(list(ys), names)
    ax.invert_yaxis()
    ax.set_xlabel("ms per training step")
    ax.set_title(f"{before['env_steps_per_s']} steps/s before, {after['env_steps_per_s']} after")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out / "before_after.png", dpi=120)


def rows_of(sections: Sections, steps: int, wall: float) -> list[dict[str, object]]:
    """One row per section: ms per training step and its share of the step."""
    rows = []
    for name, total in sorted(sections.total.items(), key=lambda kv: -kv[1]):
        parent = next((p for p, kids in NESTED.items() if name in kids), "")
        rows.append(
            {
                "section": name,
                "inside": parent,
                "ms_per_step": round(1000 * total / steps, 3),
                "share_of_step": round(total / wall, 4),
                "calls": sections.count[name],
            }
        )
    top = sum(sections.total[n] for n in ("select", "env_step", "observers"))
    rows.append(
        {
            "section": "loop_and_logging",
            "inside": "",
            "ms_per_step": round(1000 * (wall - top) / steps, 3),
            "share_of_step": round((wall - top) / wall, 4),
            "calls": steps,
        }
    )
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="block-align")
    ap.add_argument("--algo", choices=("deictic", "dqn"), default="deictic", help="whose recipe")
    ap.add_argument("--stage", type=int, default=8)
    ap.add_argument("--steps", type=int, default=200, help="timed training steps")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--eps", type=float, default=0.5, help="exploration while timing")
    ap.add_argument("--out", type=Path, default=Path("runs/bench/train_profile"))
    ap.add_argument("--before", type=Path, help="another source tree to profile in the same run")
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    before = profile_in(a.before, a) if a.before else None
    options: dict[str, object] = {"stage": a.stage}
    cfg = resolve(
        a.task,
        a.algo,
        {"curriculum": False, "eval_every": 0, "eval_episodes": 1, "episodes": 10**6},
        {"out": a.out / "run", "progress": False, "threads": a.threads, "task_options": options},
    )
    baseline = bare_env_steps_per_s(a.task, {**options, "rotated_lattice": cfg.dense}, a.steps)
    core, log = start(cfg)
    task = open_task(core)
    try:
        while not core.ready_to_learn():  # fill replay past learning_starts, untimed
            core.add_episode(play_episode(core, task, 1.0).summary.success, watched=False)
        sections = Sections()
        core.profile(sections)
        task.sections = sections
        start_steps, start_updates = core.env_steps, core.updates
        t0 = time.perf_counter()
        while core.env_steps - start_steps < a.steps:
            core.add_episode(play_episode(core, task, a.eps).summary.success, watched=False)
        wall = time.perf_counter() - t0
        steps = core.env_steps - start_steps
        updates = core.updates - start_updates
        n_actions = core.spec.lattice.size
    finally:
        task.close()
        log.close()
    rows = rows_of(sections, steps, wall)
    write_csv(a.out / "train_profile.csv", rows)
    fig, ax = plt.subplots(figsize=(7, 4))
    names = [str(r["section"]) for r in rows]
    ax.barh(names, [float(r["ms_per_step"]) for r in rows])  # type: ignore[arg-type]
    ax.invert_yaxis()
    ax.set_xlabel("ms per training step")
    ax.set_title(f"{a.task} stage {a.stage}: {steps / wall:.1f} steps/s ({n_actions} actions)")
    fig.tight_layout()
    fig.savefig(a.out / "train_profile.png", dpi=120)
    top = {str(r["section"]): r["ms_per_step"] for r in rows}
    result: dict[str, Any] = {
        "task": a.task,
        "algo": a.algo,
        "stage": a.stage,
        "actions": n_actions,
        "steps": steps,
        "env_steps_per_s": round(steps / wall, 2),
        "updates_per_s": round(updates / wall, 2),
        "bare_env_steps_per_s": round(baseline, 2),
        "training_vs_bare_env": round((steps / wall) / baseline, 3),
        "ms_per_step": top,
        "threads": a.threads,
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
    }
    if before is not None:
        before_after(a.out, before, result)
        result["before"] = {k: before[k] for k in ("env_steps_per_s", "ms_per_step")}
        result["after_vs_before"] = round(steps / wall / float(before["env_steps_per_s"]), 2)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
