"""Issue 27.6's ablation: which training recipe holds up under each robustness axis.

Each run is ``deictic train --task T --seed S`` with the task's recipe plus one
variant's flags (``VARIANTS``; ``LAST`` stands for the task's last curriculum
stage), resumable, in ``--runs/<task>/<variant>-seed<S>``. The policy each run
chose on validation is then evaluated in process (``deictic eval``, floating
gripper) on **validation** scenes, objects at continuous poses, under every
condition of ``CONDITIONS`` (each axis alone, all combined, and on the lattice
for comparison), and with ``--refine`` nominal, on and off the lattice.
Validation only: this ablation chooses recipes, so none of its figures may be a
held-out one (those come from ``benchmarks/release.py`` and
``benchmarks/robustness.py`` on the sealed split).

For every run it also records what the variant cost: environment steps and wall
seconds to the run's end, and the stage reached.

Writes under ``--out``: ``runs.csv`` (one row per run, condition and refine),
``summary.csv`` (mean over seeds with 95 % t-intervals, and each condition's
drop from the same arm's nominal figure), ``robust_recipes.png``; prints one
JSON object last (per task and variant: nominal, the worst single axis's drop,
the combined drop, env steps).

    python benchmarks/robust_recipes.py --tasks stack-3 --variants recipe dr --seeds 0
    python benchmarks/robust_recipes.py --tasks block-align cube-in-mug --episodes 50
"""

from __future__ import annotations

import argparse
import json
import platform
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import run_dirs
from run_dirs import deictic_cmd, groups, last_json, sha256, t_interval

from shared.stats import wilson
from shared.tables import write_csv
from shared.tasks import task_layout

DR = ("--dr-distractors", "2", "--dr-size-jitter", "0.1")
VARIANTS: dict[str, tuple[str, ...]] = {
    "recipe": (),
    "offlat": ("--off-lattice-from", "LAST"),
    "dr": DR,
    "offlat+dr": ("--off-lattice-from", "LAST", *DR),
}
"""Training variants on top of the task's recipe."""

STITCHED = ("--observation", "stitched", "--sensor")
CONDITIONS: dict[str, tuple[str, ...]] = {
    "nominal": ("--off-lattice",),
    "lattice": ("--no-off-lattice",),
    "sensor-d415": ("--off-lattice", *STITCHED, "d415"),
    "sensor-d435": ("--off-lattice", *STITCHED, "d435"),
    "calibration": ("--off-lattice", *STITCHED, "calibration"),
    "distractors": ("--off-lattice", "--distractors", "2"),
    "unseen": ("--off-lattice", "--objects", "unseen"),
    "size": ("--off-lattice", "--size-jitter", "0.15"),
    "combined": (
        "--off-lattice", *STITCHED, "d435-miscalibrated",
        "--distractors", "2", "--objects", "unseen", "--size-jitter", "0.15",
    ),
}  # fmt: skip
"""Evaluation conditions: issue 27's axes (each alone and combined) off the lattice."""
AXES = [c for c in CONDITIONS if c not in ("nominal", "lattice", "combined")]
REFINED_CONDITIONS = ("nominal", "lattice")
"""The conditions also evaluated with ``--refine`` (the others with the lattice's best)."""
VALIDATION_SEED = 5
"""Root of the validation episode seeds every evaluation uses (the same scenes)."""


def variant_flags(task: str, variant: str) -> list[str]:
    """The variant's flags for ``task`` (``LAST``: its last stage, or 1 without stages)."""
    stages = task_layout(task).stages
    last = str(len(stages)) if stages else "1"
    out: list[str] = []
    for part in variant.split("+"):
        out += [last if f == "LAST" else f for f in VARIANTS[part]]
    return out


def last_stage_flags(task: str) -> list[str]:
    stages = task_layout(task).stages
    return ["--stage", str(len(stages))] if stages else []


def train_run(task: str, variant: str, seed: int, runs: Path) -> dict[str, Any]:
    d = runs / task / f"{variant}-seed{seed}"
    cmd = [
        *deictic_cmd(), "train", "--task", task, "--seed", str(seed), "--threads", "1",
        "--out", str(d), "--resume", "--no-progress", *variant_flags(task, variant),
    ]  # fmt: skip
    summary = run_dirs.train(cmd, d)
    return {"dir": d, "summary": summary}


def evaluate(d: Path, task: str, condition: str, refine: str, episodes: int) -> dict[str, Any]:
    """``deictic eval`` of the run's chosen policy under ``condition``, kept in ``d``
    while its policy and episode count are unchanged."""
    ckpt = d / "best.safetensors"
    done = d / f"robust-{condition}-{refine}.json"
    kept = run_dirs.kept_result(done, episodes, sha256(ckpt))
    if kept is not None:
        return kept
    cmd = [
        *deictic_cmd(), "eval", "--checkpoint", str(ckpt), "--task", task,
        "--stream", "validation", "--episodes", str(episodes), "--seed", str(VALIDATION_SEED),
        "--threads", "1", "--refine", refine, *last_stage_flags(task), *CONDITIONS[condition],
    ]  # fmt: skip
    got = last_json(cmd)
    result = {**got, "command": " ".join(cmd), "policy_sha256": sha256(ckpt)}
    done.write_text(json.dumps(result, indent=1) + "\n")
    return result


def one_run(task: str, variant: str, seed: int, a: argparse.Namespace) -> list[dict[str, Any]]:
    run = train_run(task, variant, seed, a.runs)
    s = run["summary"]
    rows = []
    for refine in a.refine:
        # Refinement is weighed where precision shows: on and off the lattice, nominal.
        plain = refine == "off"
        for condition in [c for c in a.conditions if plain or c in REFINED_CONDITIONS]:
            got = evaluate(run["dir"], task, condition, refine, a.episodes)
            n = int(got["episodes"])
            k = round(float(got["success_rate"]) * n)
            low, high = wilson(k, n)
            rows.append(
                {
                    "task": task, "variant": variant, "seed": seed, "refine": refine,
                    "condition": condition, "successes": k, "episodes": n, "rate": k / n,
                    "wilson_low": low, "wilson_high": high,
                    "env_steps": s.get("env_steps"), "train_wall_s": s.get("wall_s"),
                    "train_episodes": s.get("episodes_done"), "solved": s.get("solved"),
                }
            )  # fmt: skip
    print(
        json.dumps({"task": task, "variant": variant, "seed": seed, "rows": len(rows)}), flush=True
    )
    return rows


def _num(value: Any) -> float:
    return float(value or 0)


def summarise(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    out = []
    nominal = {
        k: t_interval([_num(r["rate"]) for r in g])[0]
        for k, g in groups(
            [r for r in rows if r["condition"] == "nominal"], "task", "variant", "refine"
        )
    }
    for (task, variant, refine, condition), g in groups(
        rows, "task", "variant", "refine", "condition"
    ):
        m, lo, hi = t_interval([_num(r["rate"]) for r in g])
        base = nominal.get((task, variant, refine))
        out.append(
            {
                "task": task, "variant": variant, "refine": refine, "condition": condition,
                "seeds": len(g), "mean": round(m, 4), "t95_low": round(lo, 4),
                "t95_high": round(hi, 4),
                "drop_points": None if base is None else round(100 * (base - m), 1),
                "env_steps": round(sum(_num(r["env_steps"]) for r in g) / len(g)),
                "train_wall_s": round(sum(_num(r["train_wall_s"]) for r in g) / len(g), 1),
            }
        )  # fmt: skip
    return out


def plot(summary: list[dict[str, Any]], png: Path, refine: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({r["task"] for r in summary})
    fig, axes = plt.subplots(len(tasks), 1, figsize=(10, 2.6 * len(tasks)), squeeze=False)
    for ax, task in zip(axes[:, 0], tasks, strict=True):
        rows = [r for r in summary if r["task"] == task and r["refine"] == refine]
        variants = sorted({r["variant"] for r in rows})
        conditions = [c for c in CONDITIONS if any(r["condition"] == c for r in rows)]
        width = 0.8 / max(len(variants), 1)
        for j, v in enumerate(variants):
            xs, ys = [], []
            for i, c in enumerate(conditions):
                r = next((r for r in rows if r["variant"] == v and r["condition"] == c), None)
                if r is not None:
                    xs.append(i + (j - (len(variants) - 1) / 2) * width)
                    ys.append(r["mean"])
            ax.bar(xs, ys, width, label=v, color=f"C{j}")
        ax.set_xticks(range(len(conditions)), conditions, fontsize=8)
        ax.set_ylim(0, 1.05)
        ax.set_title(f"{task} (validation, refine {refine})", fontsize=9)
        ax.set_ylabel("success")
    axes[0, 0].legend(fontsize=8, ncol=len(VARIANTS))
    fig.tight_layout()
    fig.savefig(png, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--tasks", nargs="+", default=["stack-3", "block-align", "cube-in-mug"])
    p.add_argument("--variants", nargs="+", default=list(VARIANTS))
    p.add_argument("--seeds", nargs="+", type=int, default=[0])
    p.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    p.add_argument("--refine", nargs="+", default=["off", "3x5x5"])
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--jobs", type=int, default=2, help="runs at once (each one thread)")
    p.add_argument("--runs", type=Path, default=Path("runs/robust_recipes"))
    p.add_argument("--out", type=Path, default=Path("runs/bench/robust_recipes"))
    a = p.parse_args(argv)
    for v in a.variants:
        if any(part not in VARIANTS for part in v.split("+")):
            p.error(f"unknown variant {v!r}; known: {', '.join(VARIANTS)}")
    a.out.mkdir(parents=True, exist_ok=True)
    jobs = [(t, v, s) for t in a.tasks for v in a.variants for s in a.seeds]
    with ThreadPoolExecutor(a.jobs) as pool:
        done = pool.map(lambda j: one_run(j[0], j[1], j[2], a), jobs)
        rows = [r for rs in done for r in rs]
    write_csv(a.out / "runs.csv", rows)
    summary = summarise(rows)
    write_csv(a.out / "summary.csv", summary)
    plot(summary, a.out / "robust_recipes.png", a.refine[0])
    head: dict[str, Any] = {"stream": "validation", "episodes": a.episodes, "seeds": a.seeds,
                            "machine": platform.node()}  # fmt: skip
    for r in summary:
        if r["condition"] != "nominal":
            continue
        key = f"{r['task']}/{r['variant']}/refine-{r['refine']}"
        same = [
            s for s in summary
            if (s["task"], s["variant"], s["refine"]) == (r["task"], r["variant"], r["refine"])
        ]  # fmt: skip
        drops = {s["condition"]: s["drop_points"] for s in same if s["condition"] in AXES}
        combined = next((s["drop_points"] for s in same if s["condition"] == "combined"), None)
        head[key] = {
            "nominal": r["mean"],
            "worst_axis": max(drops, key=lambda c: drops[c] or 0) if drops else None,
            "worst_axis_drop": max((d or 0 for d in drops.values()), default=None),
            "combined_drop": combined,
            "env_steps": r["env_steps"],
        }
    print(json.dumps(head))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
