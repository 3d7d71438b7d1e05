"""Block alignment through the Table 1 curriculum: the paper's Figures 4, 5a and 5b.

Arms (each a ``deictic train`` run in its own directory under ``--out``):

- ``deictic``: deictic DQN through all 8 stages (Figure 4), with dense exact
  evaluation of every action, a V' target network, prioritized replay, the
  height heuristic, the hand mask and epsilon from 0.5; then 200 greedy
  episodes at stage 8.
- ``flat``: the flat dueling DQN on the same curriculum (a new output head per
  stage), beside it.
- ``scratch-4`` / ``scratch-5``: stage 4 and stage 5 from a fresh network
  (Figure 5a), compared with the ``deictic`` arm's episodes in those stages.
- ``hier`` / ``nohier``: stage 5 from scratch with the Q1'/Q2' hierarchy (eta)
  and without it, both on the crop-and-batch path (Figure 5b).

Writes ``summary.csv``, ``fig4_curriculum.png``, ``fig5a_scratch.png`` and
``fig5b_hierarchy.png`` under ``--out`` and prints one JSON object last. Arms
that already finished (``result.json`` present) are read back, not rerun, so
an interrupted benchmark resumes where it stopped.

    python benchmarks/block_align.py                       # all arms (hours on 2 cores)
    python benchmarks/block_align.py --arms deictic flat   # Figure 4 only
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from workers.curves import moving_average  # noqa: E402

COMMON = ("--task", "block-align", "--prioritized", "--eps-start", "0.5", "--no-progress")
DEICTIC = ("--dense", "--value-target", "--hand-mask", "--min-patch-height", "0.01")
HEURISTICS = ("--value-target", "--hand-mask", "--min-patch-height", "0.01")
"""The hierarchy arms: as DEICTIC, on the crop-and-batch path."""
WINDOW = 100


@dataclass(frozen=True)
class Arm:
    """One training run of the benchmark."""

    name: str
    args: tuple[str, ...]
    """``deictic train`` arguments besides task, seed, out and episodes."""
    episodes: int
    final_stage: int
    """Stage of the closing greedy evaluation."""


def arms(a: argparse.Namespace) -> dict[str, Arm]:
    """The benchmark's arms with this invocation's episode budgets."""
    cur = (
        *("--curriculum", "--stage-threshold", "0.8", "--stage-window", "50"),
        *("--eval-every", "250", "--eval-episodes", "50"),
    )
    one = ("--eval-every", "100", "--eval-episodes", "50")
    return {
        "deictic": Arm("deictic", (*DEICTIC, *cur), a.episodes, 8),
        "flat": Arm("flat", ("--algo", "dqn", *cur), a.flat_episodes, 8),
        "scratch-4": Arm("scratch-4", (*DEICTIC, "--stage", "4", *one), a.ablation_episodes, 4),
        "scratch-5": Arm("scratch-5", (*DEICTIC, "--stage", "5", *one), a.ablation_episodes, 5),
        "hier": Arm(
            "hier",
            (*HEURISTICS, "--eta", "0.1", "--stage", "5", *one),
            a.ablation_episodes,
            5,
        ),
        "nohier": Arm(
            "nohier",
            (*HEURISTICS, "--stage", "5", *one),
            a.ablation_episodes,
            5,
        ),
    }


def deictic_cmd() -> list[str]:
    """The console script next to this interpreter (the venv's), else on PATH."""
    exe = Path(sys.executable).parent / "deictic"
    return [str(exe)] if exe.exists() else ["deictic"]


def run_arm(arm: Arm, out: Path, seed: int, eval_episodes: int) -> dict[str, object]:
    """Train one arm (unless already done) and evaluate it greedily; returns its result."""
    d = out / arm.name
    done = d / "result.json"
    if done.exists():
        return dict(json.loads(done.read_text()))
    d.mkdir(parents=True, exist_ok=True)
    cmd = [
        *deictic_cmd(),
        "train",
        *COMMON,
        *arm.args,
        "--episodes",
        str(arm.episodes),
        "--seed",
        str(seed),
        "--out",
        str(d),
    ]
    summary = d / "train.json"
    if summary.exists():  # trained before, not yet evaluated: evaluate only
        train_s = float(json.loads(summary.read_text())["train_wall_s"])
    else:
        t0 = time.perf_counter()
        with open(d / "train.log", "w") as log:
            subprocess.run(cmd, check=True, stdout=log, stderr=subprocess.STDOUT)
        train_s = time.perf_counter() - t0
        summary.write_text(json.dumps({"train_wall_s": round(train_s, 1)}))
    # A run that stopped short of its final stage (the flat DQN) is judged where it got to:
    # its policy only acts on the lattice of the stage it was trained on last.
    stage = min(arm.final_stage, int(read_metrics(d)[2].max()))
    ev = [
        *deictic_cmd(),
        "eval",
        "--checkpoint",
        str(d / "checkpoint.safetensors"),
        "--task",
        "block-align",
        "--stage",
        str(stage),
        "--episodes",
        str(eval_episodes),
        "--seed",
        "1000",
    ]
    proc = subprocess.run(ev, check=True, capture_output=True, text=True)
    greedy = json.loads(proc.stdout.strip().splitlines()[-1])
    result: dict[str, object] = {
        "arm": arm.name,
        "command": " ".join(cmd),
        "eval_command": " ".join(ev),
        "train_wall_s": round(train_s, 1),
        "final_stage": stage,
        "greedy_success": greedy["success_rate"],
        "greedy_episodes": greedy["episodes"],
    }
    done.write_text(json.dumps(result, indent=1))
    return result


def read_metrics(d: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(episode, success, stage) of every training episode of a run."""
    with open(d / "metrics.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    ep = np.array([int(r["episode"]) for r in rows])
    ok = np.array([float(r["success"]) for r in rows])
    st = np.array([int(r["stage"]) for r in rows])
    return ep, ok, st


def read_switches(d: Path) -> list[tuple[int, int]]:
    """(episode, new stage) of each curriculum switch of a run."""
    p = d / "stages.csv"
    if not p.exists():
        return []
    with open(p, newline="") as f:
        return [(int(r["episode"]), int(r["to_stage"])) for r in csv.DictReader(f)]


def stage_curve(d: Path, stage: int) -> np.ndarray:
    """Training success of the episodes a run spent in ``stage``, in order."""
    _, ok, st = read_metrics(d)
    return ok[st == stage]


def episodes_to(curve: np.ndarray, level: float) -> int | None:
    """First episode count whose trailing-window success reaches ``level``."""
    if curve.size < WINDOW:
        return None
    ma = moving_average(curve, WINDOW)
    hit = np.nonzero((ma >= level) & (np.arange(1, curve.size + 1) >= WINDOW))[0]
    return int(hit[0]) + 1 if hit.size else None


def fig4(out: Path, done: Sequence[str]) -> None:
    fig, ax = plt.subplots(figsize=(8, 4.2))
    for name, color in (("deictic", "tab:blue"), ("flat", "tab:orange")):
        if name not in done:
            continue
        ep, ok, _ = read_metrics(out / name)
        ax.plot(ep, moving_average(ok, WINDOW), color=color, label=f"{name} ({WINDOW}-ep mean)")
        for e, s in read_switches(out / name):
            ax.axvline(e, color=color, lw=0.7, ls=":")
            ax.text(e, 1.03, str(s), color=color, fontsize=7, ha="center")
    ax.set_xlabel("training episode (dotted: curriculum switch to the stage above it)")
    ax.set_ylabel("training success rate (ε-greedy)")
    ax.set_ylim(-0.02, 1.08)
    ax.set_title("block-align, Table 1 curriculum (Figure 4)")
    ax.legend(loc="center right")
    fig.tight_layout()
    fig.savefig(out / "fig4_curriculum.png", dpi=120)
    plt.close(fig)


def fig_pairs(out: Path, name: str, title: str, pairs: Sequence[tuple[str, np.ndarray]]) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, curve in pairs:
        if curve.size:
            ax.plot(np.arange(1, curve.size + 1), moving_average(curve, WINDOW), label=label)
    ax.set_xlabel("training episode in the stage")
    ax.set_ylabel(f"training success rate ({WINDOW}-ep mean)")
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(out / name, dpi=120)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench/block_align"))
    ap.add_argument("--arms", nargs="+", default=None, help="subset of arms to run")
    ap.add_argument("--episodes", type=int, default=6000, help="deictic curriculum budget")
    ap.add_argument("--flat-episodes", type=int, default=3000)
    ap.add_argument("--ablation-episodes", type=int, default=1500)
    ap.add_argument("--eval-episodes", type=int, default=200)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--jobs", type=int, default=1, help="arms trained at once")
    a = ap.parse_args()
    table = arms(a)
    chosen = a.arms or list(table)
    unknown = [n for n in chosen if n not in table]
    if unknown:
        ap.error(f"unknown arms {unknown}; choose from {list(table)}")
    a.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with ThreadPoolExecutor(max_workers=max(1, a.jobs)) as pool:
        futures = {
            n: pool.submit(run_arm, table[n], a.out, a.seed, a.eval_episodes) for n in chosen
        }
        results = {n: f.result() for n, f in futures.items()}
    wall = time.perf_counter() - t0

    done = list(results)
    with open(a.out / "summary.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["arm", "train_wall_s", "final_stage", "stage_reached", "greedy_success"])
        for n, r in results.items():
            _, _, st = read_metrics(a.out / n)
            w.writerow([n, r["train_wall_s"], r["final_stage"], int(st.max()), r["greedy_success"]])
    fig4(a.out, done)
    headline: dict[str, object] = {"machine": platform.processor() or platform.machine()}
    if "deictic" in results:
        r = results["deictic"]
        _, _, st = read_metrics(a.out / "deictic")
        headline |= {
            "deictic_stage_reached": int(st.max()),
            "deictic_stage8_greedy_success": r["greedy_success"],
            "deictic_greedy_episodes": r["greedy_episodes"],
            "deictic_train_wall_min": round(float(str(r["train_wall_s"])) / 60, 1),
            "deictic_switch_episodes": [e for e, _ in read_switches(a.out / "deictic")],
        }
    if "flat" in results:
        _, ok, st = read_metrics(a.out / "flat")
        headline |= {
            "flat_stage_reached": int(st.max()),
            "flat_greedy_success": results["flat"]["greedy_success"],
            "flat_greedy_stage": results["flat"]["final_stage"],
            "flat_last_window_success": round(float(ok[-WINDOW:].mean()), 3),
        }
    for s in (4, 5):
        if f"scratch-{s}" in results and "deictic" in results:
            cur = stage_curve(a.out / "deictic", s)
            scr = stage_curve(a.out / f"scratch-{s}", s)
            fig_pairs(
                a.out,
                f"fig5a_stage{s}.png",
                f"stage {s}: curriculum vs from scratch (Figure 5a)",
                [(f"after stages 1-{s - 1}", cur), ("from scratch", scr)],
            )
            headline[f"stage{s}_episodes_to_0.8_curriculum"] = episodes_to(cur, 0.8)
            headline[f"stage{s}_episodes_to_0.8_scratch"] = episodes_to(scr, 0.8)
    if "hier" in results and "nohier" in results:
        h, nh = stage_curve(a.out / "hier", 5), stage_curve(a.out / "nohier", 5)
        fig_pairs(
            a.out,
            "fig5b_hierarchy.png",
            "stage 5: with vs without the Q1'/Q2' hierarchy (Figure 5b)",
            [("hierarchy (eta 0.1)", h), ("no hierarchy", nh)],
        )
        headline |= {
            "hier_greedy_success": results["hier"]["greedy_success"],
            "nohier_greedy_success": results["nohier"]["greedy_success"],
            "hier_last_window_success": round(float(h[-WINDOW:].mean()), 3),
            "nohier_last_window_success": round(float(nh[-WINDOW:].mean()), 3),
        }
    headline["benchmark_wall_min"] = round(wall / 60, 1)
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
