"""block-align under the evaluation protocol: Table 1's curriculum, the pose study, ablations.

Every run is ``deictic train --task block-align --algo ARM --seed S`` with the
task's recipe (``deictic recipes``) plus the condition's few flags, in its own
directory ``--runs/<condition>/<arm>-seed<S>``, resumable (``--resume``). The
policy a run ships is its ``best.safetensors``, chosen on validation episodes;
this script evaluates it on the ``test`` stream only (docs/evaluation.md):

- ``table1``: the recipe through all eight stages (paper Figure 4). Evaluated at
  stage 8 on the ``test`` split, on the lattice and off it (objects at
  continuous poses and yaws). Stability: the standard deviation of the periodic
  validation evaluations in the last third of the run after stage 8 was reached.
- ``pose``: trained on ``pose-train`` through stage 6 (paper §5: the patch
  abstraction should carry what it learned to poses it never saw), evaluated at
  stage 6 on ``pose-train`` and ``pose-test``.
- ``scratch4`` / ``scratch5``: stage 4 or 5 from a fresh network without the
  curriculum (Figure 5a); ``hier`` / ``nohier``: stage 5 with the Q1'/Q2'
  hierarchy (eta 0.2, as the paper) and without, on the crop-and-batch path
  (Figure 5b).

A flat-DQN arm (``dqn``) runs the same recipe minus what needs patches, so the
two arms differ in the representation only. Writes ``runs.csv`` (one row per
run and test condition), ``summary.csv`` (mean over seeds with a t-interval),
``curves_<condition>.png`` (training success, moving average, band over seeds)
under ``--out`` and prints one JSON object last.

    python benchmarks/block_align.py --conditions table1 pose --seeds 0 1 2 --jobs 2
    python benchmarks/block_align.py --conditions table1 --arms deictic --eval-only
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import run_dirs
from run_dirs import across_seeds, deictic_cmd, groups, plot_curves, stage_reached

from shared.tables import read_csv, write_csv


@dataclass(frozen=True)
class Condition:
    """What a run trains on, beyond the recipe, and where its policy is tested."""

    train_args: tuple[str, ...]
    """``deictic train`` flags on top of the recipe."""
    tests: tuple[tuple[str, tuple[str, ...]], ...]
    """(name, ``deictic eval`` flags) of each test condition."""


CONDITIONS = {
    "table1": Condition(
        (),
        (
            ("on-lattice", ("--split", "test", "--stage", "8", "--no-off-lattice")),
            ("off-lattice", ("--split", "test", "--stage", "8", "--off-lattice")),
        ),
    ),
    "pose": Condition(
        ("--split", "pose-train", "--last-stage", "6", "--episodes", "2000"),
        (
            ("pose-train", ("--split", "pose-train", "--stage", "6")),
            ("pose-test", ("--split", "pose-test", "--stage", "6")),
        ),
    ),
    "scratch4": Condition(
        ("--no-curriculum", "--stage", "4", "--episodes", "1000"),
        (("stage4", ("--split", "test", "--stage", "4")),),
    ),
    "scratch5": Condition(
        ("--no-curriculum", "--stage", "5", "--episodes", "1000"),
        (("stage5", ("--split", "test", "--stage", "5")),),
    ),
    "hier": Condition(
        ("--no-curriculum", "--stage", "5", "--episodes", "1000", "--no-dense", "--eta", "0.2"),
        (("stage5", ("--split", "test", "--stage", "5")),),
    ),
    "nohier": Condition(
        ("--no-curriculum", "--stage", "5", "--episodes", "1000", "--no-dense"),
        (("stage5", ("--split", "test", "--stage", "5")),),
    ),
}
WINDOW = 100


def train_command(cond: str, arm: str, seed: int, d: Path) -> list[str]:
    """The ``deictic train`` command line of one run."""
    return [
        *deictic_cmd(), "train", "--task", "block-align", "--algo", arm, "--seed", str(seed),
        *CONDITIONS[cond].train_args,
        "--threads", "1", "--out", str(d), "--resume", "--no-progress",
    ]  # fmt: skip


def train(cond: str, arm: str, seed: int, d: Path) -> dict[str, object]:
    """Train one run unless it finished before (``train.json``); its summary."""
    return run_dirs.train(train_command(cond, arm, seed, d), d)


def evaluate(d: Path, seed: int, flags: tuple[str, ...], episodes: int) -> dict[str, object]:
    """``deictic eval`` of the run's shipped policy on the test stream."""
    cmd = [
        *deictic_cmd(), "eval", "--checkpoint", str(d / "best.safetensors"),
        "--stream", "test", "--seed", str(seed), "--episodes", str(episodes), *flags,
        "--threads", "1",
    ]  # fmt: skip
    name = "_".join(f.lstrip("-") for f in flags)
    res = run_dirs.last_json([*cmd, "--episodes-csv", str(d / f"test_{name}.csv")])
    return {**res, "command": " ".join(cmd)}


def stability(d: Path, final_stage: int) -> tuple[float | None, float | None, int | None]:
    """(mean, sd, first episode) of the validation evaluations in the last third of the
    run after ``final_stage`` was reached; Nones if it never was."""
    rows = [r for r in read_csv(d / "eval.csv") if r["stage"] == str(final_stage)]
    if len(rows) < 3:
        return None, None, None
    tail = rows[len(rows) - max(len(rows) // 3, 2) :]
    vals = [float(r["greedy_success"]) for r in tail]
    return statistics.fmean(vals), statistics.stdev(vals), int(tail[0]["episode"])


def judged_at(flags: tuple[str, ...], last: int) -> tuple[str, ...]:
    """The test flags with ``--stage`` no later than the run's last stage: a run that
    stopped short (the flat DQN) is judged where it got to, on the lattice it knows."""
    out = list(flags)
    if "--stage" in out:
        i = out.index("--stage") + 1
        out[i] = str(min(int(out[i]), last))
    return tuple(out)


def run_one(cond: str, arm: str, seed: int, a: argparse.Namespace) -> list[dict[str, object]]:
    """Train (or read back) one run and test its policy under each test condition."""
    d = a.runs / cond / f"{arm}-seed{seed}"
    summary = (
        dict(json.loads((d / "train.json").read_text()))
        if a.eval_only
        else train(cond, arm, seed, d)
    )
    last, first, wall_last = stage_reached(d)
    mean, sd, since = stability(d, last)
    rows = []
    for test, flags in CONDITIONS[cond].tests:
        res = evaluate(d, seed, judged_at(flags, last), a.test_episodes)
        rows.append(
            {
                "condition": cond,
                "arm": arm,
                "seed": seed,
                "test": test,
                "success": res["success_rate"],
                "ci_low": round(float(str(res["ci_low"])), 4),
                "ci_high": round(float(str(res["ci_high"])), 4),
                "episodes": res["episodes"],
                "last_stage": last,
                "stage_starts": " ".join(f"{k}:{v}" for k, v in sorted(first.items())),
                "wall_s_to_last_stage": round(wall_last),
                "train_wall_s": summary.get("wall_s"),
                "train_episodes": summary.get("episodes_done"),
                "env_steps": summary.get("env_steps"),
                "late_validation_mean": None if mean is None else round(mean, 4),
                "late_validation_sd": None if sd is None else round(sd, 4),
                "late_from_episode": since,
                "train_command": summary.get("command"),
                "eval_command": res["command"],
            }
        )
    return rows


def summarise(rows: list[dict[str, object]]) -> list[dict[str, object]]:
    out = []
    for (cond, arm, test), mine in groups(rows, "condition", "arm", "test"):
        vals = [float(str(r["success"])) for r in mine]
        sds = [float(str(r["late_validation_sd"])) for r in mine if r["late_validation_sd"]]
        out.append(
            {
                "condition": cond,
                "arm": arm,
                "test": test,
                **across_seeds(vals),
                "episodes_per_seed": mine[0]["episodes"],
                "max_late_validation_sd": round(max(sds), 4) if sds else None,
            }
        )
    return out


def plot(cond: str, runs: Path, arms: list[str], seeds: list[int], out: Path) -> None:
    """Training success (moving average over WINDOW episodes), mean and band over seeds."""
    group = {arm: seeds for arm in arms}
    plot_curves(runs / cond, group, f"block-align, {cond}", out / f"curves_{cond}.png", WINDOW)


def ship(rows: list[dict[str, object]], runs: Path) -> dict[str, object]:
    """Ship the table1 deictic policy chosen on validation as shared/shipped_policies/block-align,
    its card holding its test figures; returns the card."""
    seeds = sorted({int(str(r["seed"])) for r in rows if r["condition"] == "table1"})
    best = {
        s: json.loads((runs / "table1" / f"deictic-seed{s}" / "best.json").read_text())
        for s in seeds
    }
    seed = max(seeds, key=lambda s: (best[s]["stage"], best[s]["validation_success"], -s))
    d = runs / "table1" / f"deictic-seed{seed}"
    mine = {
        str(r["test"]): r
        for r in rows
        if (r["condition"], r["arm"], r["seed"]) == ("table1", "deictic", seed)
    }
    on, off = mine["on-lattice"], mine["off-lattice"]
    test: dict[str, object] = {
        "train_command": on["train_command"],
        "test_success": on["success"],
        "test_ci95": [on["ci_low"], on["ci_high"]],
        "test_episodes": on["episodes"],
        "test_condition": "split test, stream test, stage 8, objects on the lattice",
        "off_lattice_success": off["success"],
        "off_lattice_ci95": [off["ci_low"], off["ci_high"]],
        "train_episodes": on["train_episodes"],
        "env_steps": on["env_steps"],
    }
    return run_dirs.ship_policy(d, "block-align", seed, test)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--conditions", nargs="+", default=["table1", "pose"], choices=CONDITIONS)
    ap.add_argument("--arms", nargs="+", default=["deictic", "dqn"], choices=["deictic", "dqn"])
    ap.add_argument("--seeds", nargs="+", type=int, default=[0, 1, 2])
    ap.add_argument("--runs", type=Path, default=Path("benchmarks/out/block_align/runs"))
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/block_align"))
    ap.add_argument("--test-episodes", type=int, default=200)
    ap.add_argument("--jobs", type=int, default=2, help="runs at once (one core each)")
    ap.add_argument("--eval-only", action="store_true", help="test finished runs; train none")
    ap.add_argument(
        "--ship",
        action="store_true",
        help="ship table1's deictic policy in shared/shipped_policies",
    )
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = [(c, arm, s) for c in a.conditions for arm in a.arms for s in a.seeds]
    with ThreadPoolExecutor(a.jobs) as pool:
        results = list(pool.map(lambda j: run_one(j[0], j[1], j[2], a), jobs))
    rows = [r for rs in results for r in rs]
    write_csv(a.out / "runs.csv", rows)
    summary = summarise(rows)
    write_csv(a.out / "summary.csv", summary)
    for cond in a.conditions:
        plot(cond, a.runs, a.arms, a.seeds, a.out)
    headline = {
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        **{
            f"{s['condition']}/{s['arm']}/{s['test']}": [s["mean"], s["t95_low"], s["t95_high"]]
            for s in summary
        },
        "max_late_validation_sd": {
            f"{s['condition']}/{s['arm']}": s["max_late_validation_sd"] for s in summary
        },
    }
    if a.ship:
        headline["shipped"] = ship(rows, a.runs)
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
