"""The paper's tasks (Table 2 and block-align) learned, then tested through the product.

For each task and seed: ``deictic train --task T --seed S`` with the task's recipe
(``deictic recipes --task T``), resumable, in ``--runs/<task>/<arm>-seed<S>``. Its
shipped policy (``best.safetensors``, chosen on validation episodes) is then tested
on the task's ``test`` split through the whole product path: ``deictic serve`` with
the checkpoint, and ``deictic robot --backend sim`` on the UR5 twin with stitched
wrist views, from reset seeds in the test stream (docs/evaluation.md), never a
training or validation scene. The flat DQN runs the same recipe on ``--dqn-seeds``.

Success is the episode's, except for stack-rect, which the paper scores per
two-block stacking attempt: there it is stacks made over places executed.

Writes under ``--out``: ``runs.csv`` (one row per run), ``summary.csv`` (mean over
seeds with a 95% t-interval, beside the paper's figure), ``curves_<task>.png``
(training success, moving average, band over seeds); prints one JSON object last.

    python benchmarks/paper_tasks.py --tasks stack-3 cubes-in-row --seeds 0 1
    python benchmarks/paper_tasks.py --tasks stack-3 --eval-only --ship
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import run_dirs
from run_dirs import across_seeds, deictic_cmd, groups, plot_curves, stage_reached

from shared.net import free_port, wait_ready
from shared.seeding import SPAN, STREAMS
from shared.tables import read_csv, write_csv
from workers.evaluate import wilson_interval


@dataclass(frozen=True)
class PaperTask:
    """A task and what the paper (or the issue, where the paper has none) reports."""

    figure: float
    """Greedy success to reach."""
    source: str
    split: str = "test"
    """The held-out condition: unseen mugs, hole pose B, or disjoint seeds."""
    per_attempt: bool = False
    """Scored per stacking attempt (stack-rect), not per episode."""
    also: tuple[str, ...] = ()
    """Further robot-test conditions, each a ``deictic robot`` flag reported beside the
    main one (block-align: ``--off-lattice``, the condition stage 8 trains in)."""


TASKS = {
    "cubes-in-row": PaperTask(0.94, "paper Table 2 (UR5, 50 trials)"),
    "stack-3": PaperTask(0.90, "paper Table 2 (UR5, 50 trials)"),
    "stack-4": PaperTask(0.84, "paper Table 2 (UR5, 50 trials)"),
    "stack-rect": PaperTask(0.80, "paper Table 2 (UR5, 83 attempts)", per_attempt=True),
    "cube-in-mug": PaperTask(0.94, "paper Table 2 (UR5, novel mugs, 50 trials)"),
    "peg-in-hole": PaperTask(0.90, "ours (paper Figure 1 has no figure): hole pose B"),
    "block-align": PaperTask(
        0.95, "ours (paper Table 1 has no success figure): stage 8", also=("--off-lattice",)
    ),
}
TEST_SEED = STREAMS.index("test") * SPAN + 700_000_000
"""Episode i of a robot test run resets the sim with TEST_SEED + seed * 10_000 + i: in
the test stream's range, which training and validation never draw from."""
WINDOW = 100


def train_command(task: str, arm: str, seed: int, d: Path) -> list[str]:
    return [
        *deictic_cmd(), "train", "--task", task, "--algo", arm, "--seed", str(seed),
        "--threads", "1", "--out", str(d), "--resume", "--no-progress",
    ]  # fmt: skip


def robot_test(
    task: str,
    d: Path,
    seed: int,
    episodes: int,
    condition: str = "--no-off-lattice",
    retest: bool = False,
) -> dict[str, object]:
    """Serve the run's shipped policy and run the sim UR5 client on the test split, objects
    on the lattice as in every learning result unless ``condition`` says otherwise; the
    figures are kept in ``robot_test[_<condition>].json`` and read back while the policy
    is unchanged, unless ``retest`` (the client or the simulator changed)."""
    name = "robot_test"
    if condition != "--no-off-lattice":
        name += "_" + condition.strip("-").replace("-", "_")
    ckpt, out = d / "best.safetensors", d / name
    done, policy = d / f"{name}.json", run_dirs.sha256(ckpt)
    kept = None if retest else run_dirs.kept_result(done, episodes, policy)
    if kept is not None:
        return kept
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    serve = [*deictic_cmd(), "serve", "--checkpoint", str(ckpt), "--port", str(port)]
    serve += ["--threads", "1"]
    first = TEST_SEED + seed * 10_000
    robot = [
        *deictic_cmd(), "robot", "--server", url, "--backend", "sim", "--task", task,
        "--split", TASKS[task].split, "--episodes", str(episodes), "--seed", str(first),
        condition, "--out", str(out),
    ]  # fmt: skip
    with open(d / "serve_test.log", "w") as log:
        server = subprocess.Popen(serve, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_ready(url, server, timeout=120)
            proc = subprocess.run(robot, capture_output=True, text=True, check=False)
        finally:
            server.terminate()
            server.wait(30)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(robot)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    eps = read_csv(out / "episodes.csv")
    if TASKS[task].per_attempt:
        steps = read_csv(out / "steps.csv")
        places = [s for s in steps if s["action"] == "place" and s["executed"] == "True"]
        trials, wins = len(places), sum(float(s["reward"]) > 0 for s in places)
    else:
        trials, wins = len(eps), sum(e["success"] == "True" for e in eps)
    low, high = wilson_interval(wins, trials)
    res: dict[str, object] = {
        "success": wins / max(trials, 1),
        "ci_low": round(low, 4),
        "ci_high": round(high, 4),
        "trials": trials,
        "episodes": len(eps),
        "robot_command": " ".join(robot),
        "serve_command": " ".join(serve),
        "policy_sha256": policy,
    }
    done.write_text(json.dumps(res, indent=1) + "\n")
    return res


def run_one(task: str, arm: str, seed: int, a: argparse.Namespace) -> dict[str, object]:
    d = runs_of(task, a) / f"{arm}-seed{seed}"
    cmd = train_command(task, arm, seed, d)
    if a.eval_only:
        summary = dict(json.loads((d / "train.json").read_text()))
    else:
        summary = run_dirs.train(cmd, d)
    last, first, wall_last = stage_reached(d)
    res = robot_test(task, d, seed, a.test_episodes, retest=a.retest)
    also: dict[str, object] = {}
    for condition in TASKS[task].also if a.also else ():
        more = robot_test(task, d, seed, a.test_episodes, condition, retest=a.retest)
        key = condition.strip("-").replace("-", "_")
        also[f"{key}_success"] = more["success"]
        also[f"{key}_ci"] = [more["ci_low"], more["ci_high"]]
    best = json.loads((d / "best.json").read_text())
    return {
        "task": task,
        "arm": arm,
        "seed": seed,
        **{k: res[k] for k in ("success", "ci_low", "ci_high", "trials", "episodes")},
        "paper": TASKS[task].figure,
        "last_stage": last,
        "chosen_stage": best["stage"],
        "chosen_validation": best["validation_success"],
        "stage_starts": " ".join(f"{k}:{v}" for k, v in sorted(first.items())),
        "wall_s_to_last_stage": round(wall_last),
        "train_episodes": summary.get("episodes_done"),
        "env_steps": summary.get("env_steps"),
        "train_wall_s": summary.get("wall_s"),
        "train_command": summary.get("command", " ".join(cmd)),
        "robot_command": res["robot_command"],
        **also,
    }


def runs_of(task: str, a: argparse.Namespace) -> Path:
    """The folder of a task's runs: ``--task-runs TASK=DIR`` or ``--runs/<task>``."""
    return Path(a.task_runs[task]) if task in a.task_runs else a.runs / task


def summarise(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    out = []
    for (task, arm), mine in groups(rows, "task", "arm"):
        vals = [float(str(r["success"])) for r in mine]
        out.append(
            {
                "task": task,
                "arm": arm,
                **across_seeds(vals),
                "trials_per_seed": mine[0]["trials"],
                "paper": TASKS[task].figure,
                "source": TASKS[task].source,
                "mean_env_steps": round(np.mean([float(str(r["env_steps"])) for r in mine])),
                "mean_train_wall_s": round(np.mean([float(str(r["train_wall_s"])) for r in mine])),
            }
        )
    return out


def plot(task: str, runs: Path, seeds: dict[str, list[int]], out: Path) -> None:
    """Training success (moving average), mean and min-max band over seeds, per arm."""
    plot_curves(runs, seeds, task, out / f"curves_{task}.png", WINDOW, TASKS[task].figure)


def ship(task: str, rows: list[dict[str, object]], runs: Path) -> dict[str, object]:
    """Ship the deictic policy of the seed best on validation as shared/shipped_policies/<task>,
    its card holding that run's test figures."""
    mine = [r for r in rows if (r["task"], r["arm"]) == (task, "deictic")]
    pick = max(
        mine, key=lambda r: (r["chosen_stage"], r["chosen_validation"], -int(str(r["seed"])))
    )
    seed = int(str(pick["seed"]))
    test: dict[str, object] = {
        "train_command": pick["train_command"],
        "test_success": pick["success"],
        "test_ci95": [pick["ci_low"], pick["ci_high"]],
        "test_episodes": pick["episodes"],
        "test_trials": pick["trials"],
        "test_condition": f"split {TASKS[task].split}, test stream, deictic serve + "
        "deictic robot --backend sim (UR5 twin, stitched wrist views)",
        "test_command": pick["robot_command"],
        "train_episodes": pick["train_episodes"],
        "env_steps": pick["env_steps"],
    }
    return run_dirs.ship_policy(runs / f"deictic-seed{seed}", task, seed, test)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=list(TASKS), choices=list(TASKS))
    ap.add_argument("--seeds", nargs="*", type=int, default=[0, 1])
    ap.add_argument("--dqn-seeds", nargs="*", type=int, default=[0])
    ap.add_argument("--runs", type=Path, default=Path("benchmarks/out/paper_tasks/runs"))
    ap.add_argument(
        "--task-runs",
        nargs="*",
        default=[],
        metavar="TASK=DIR",
        help="a task whose runs live elsewhere (block-align's Table 1 runs)",
    )
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/paper_tasks"))
    ap.add_argument("--test-episodes", type=int, default=100)
    ap.add_argument("--jobs", type=int, default=2, help="runs at once (one core each)")
    ap.add_argument("--eval-only", action="store_true", help="test finished runs; train none")
    ap.add_argument("--ship", action="store_true", help="ship each task's deictic policy")
    ap.add_argument(
        "--retest",
        action="store_true",
        help="run the robot tests again where figures of the same policy are kept "
        "(the client or the simulator changed)",
    )
    ap.add_argument(
        "--also",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also test a task's further conditions (block-align: off the lattice)",
    )
    a = ap.parse_args()
    a.task_runs = dict(kv.split("=", 1) for kv in a.task_runs)
    a.out.mkdir(parents=True, exist_ok=True)
    arms = {"deictic": a.seeds, "dqn": a.dqn_seeds}
    jobs = [(t, arm, s) for t in a.tasks for arm, seeds in arms.items() for s in seeds]
    with ThreadPoolExecutor(a.jobs) as pool:
        rows = list(pool.map(lambda j: run_one(j[0], j[1], j[2], a), jobs))
    write_csv(a.out / "runs.csv", rows)
    summary = summarise(rows)
    write_csv(a.out / "summary.csv", summary)
    for task in a.tasks:
        plot(task, runs_of(task, a), arms, a.out)
    headline: dict[str, object] = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        **{
            f"{s['task']}/{s['arm']}": [s["mean"], s["t95_low"], s["t95_high"], s["paper"]]
            for s in summary
        },
    }
    if a.ship:
        headline["shipped"] = {t: ship(t, rows, runs_of(t, a)) for t in a.tasks}
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
