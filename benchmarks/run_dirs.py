"""What the learning benchmarks share: resumable run directories, intervals, figures.

A run is one ``deictic train`` in its own directory. :func:`train` runs it unless
``train.json`` says it finished (``--resume`` continues an interrupted one), so a
benchmark can be stopped and started again and only redoes what is missing.
Imported by the benchmarks (run as scripts, this directory is on ``sys.path``).
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import statistics
import subprocess
import sys
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from shared.tables import read_csv

T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262}
"""Two-sided 95% Student t quantiles by degrees of freedom (seeds - 1)."""


def deictic_cmd() -> list[str]:
    """The console script next to this interpreter (the venv's), else on PATH."""
    exe = Path(sys.executable).parent / "deictic"
    return [str(exe)] if exe.exists() else ["deictic"]


def train(cmd: Sequence[str], d: Path) -> dict[str, object]:
    """Run ``deictic train`` command ``cmd`` into ``d`` unless it finished before
    (``train.json``); its summary (the command's last JSON line, the command, wall)."""
    done = d / "train.json"
    if done.exists():
        return dict(json.loads(done.read_text()))
    d.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    with open(d / "train.log", "a") as log:
        proc = subprocess.run(list(cmd), stdout=subprocess.PIPE, stderr=log, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode} (see {d / 'train.log'})")
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    summary = {**result, "command": " ".join(cmd), "run_wall_s": round(time.perf_counter() - t0)}
    done.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def sha256(path: Path) -> str:
    """The file's SHA-256: a kept result is reused only while its policy is unchanged."""
    return hashlib.sha256(path.read_bytes()).hexdigest()


def last_json(cmd: Sequence[str], tree: Path | None = None) -> dict[str, Any]:
    """Run a ``deictic`` command and return the JSON object its last line prints;
    RuntimeError with the end of its stderr when it fails. With ``tree``, the command
    runs in that source tree and imports the project from it (an older commit's
    worktree, for a before-and-after in one run)."""
    env = None if tree is None else {**os.environ, "PYTHONPATH": str(tree.resolve())}
    proc = subprocess.run(list(cmd), cwd=tree, env=env, capture_output=True, text=True, check=False)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    return dict(json.loads(proc.stdout.strip().splitlines()[-1]))


def kept_result(done: Path, episodes: int, policy: str) -> dict[str, object] | None:
    """A test's figures kept in ``done``, while they are of ``episodes`` episodes of the
    policy whose SHA-256 is ``policy``; else None (the test must run again)."""
    if not done.exists():
        return None
    kept = dict(json.loads(done.read_text()))
    if kept.get("episodes") == episodes and kept.get("policy_sha256") == policy:
        return kept
    return None


def t_interval(values: Sequence[float], rate: bool = True) -> tuple[float, float, float]:
    """(mean, low, high): a 95% t-interval across seeds (a point with one seed), kept
    within [0, 1] for a ``rate`` (a success rate), not for a difference of two."""
    m = statistics.fmean(values)
    if len(values) < 2:
        return m, m, m
    h = T95[min(len(values) - 1, max(T95))] * statistics.stdev(values) / math.sqrt(len(values))
    return (m, max(m - h, 0.0), min(m + h, 1.0)) if rate else (m, m - h, m + h)


def across_seeds(values: Sequence[float]) -> dict[str, object]:
    """One arm's success rates over its seeds, for a summary row: how many seeds, the
    mean with its 95% t-interval (:func:`t_interval`) and the worst seed, rounded."""
    m, lo, hi = t_interval(values)
    return {
        "seeds": len(values),
        "mean": round(m, 4),
        "t95_low": round(lo, 4),
        "t95_high": round(hi, 4),
        "min_seed": round(min(values), 4),
    }


def groups(
    rows: Sequence[dict[str, object]], *columns: str
) -> list[tuple[tuple[str, ...], list[dict[str, object]]]]:
    """``rows`` grouped by their values in ``columns`` (as text), the groups sorted."""

    def key(r: dict[str, object]) -> tuple[str, ...]:
        return tuple(str(r[c]) for c in columns)

    return [(k, [r for r in rows if key(r) == k]) for k in sorted({key(r) for r in rows})]


def stage_reached(d: Path) -> tuple[int, dict[int, int], float]:
    """(last stage, first episode of each stage, wall seconds when the last was reached,
    from its first evaluation)."""
    first: dict[int, int] = {}
    for r in read_csv(d / "metrics.csv"):
        first.setdefault(int(r["stage"] or 0), int(r["episode"]))
    last = max(first)
    evals = [r for r in read_csv(d / "eval.csv") if int(r["stage"] or 0) == last]
    wall = float(evals[0]["wall_s"]) if evals else float("nan")
    return last, first, wall


@contextmanager
def saved_figure(
    png: Path, xlabel: str, ylabel: str, size: tuple[float, float] = (7, 4)
) -> Iterator[Any]:
    """Axes to draw on, labelled, saved to ``png`` with a legend when the block ends."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=size)
    try:
        yield ax
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        ax.legend()
        fig.tight_layout()
        fig.savefig(png, dpi=120)
    finally:
        plt.close(fig)


def plot_curves(
    group: Path,
    seeds: dict[str, list[int]],
    title: str,
    png: Path,
    window: int = 100,
    target: float | None = None,
) -> None:
    """Training success of the runs ``group/<arm>-seed<S>`` (moving average over
    ``window`` episodes): per arm, the mean over seeds with the min-max band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    from workers.curves import moving_average

    fig, ax = plt.subplots(figsize=(8, 4))
    for arm, arm_seeds in seeds.items():
        curves = []
        for seed in arm_seeds:
            p = group / f"{arm}-seed{seed}" / "metrics.csv"
            if p.exists():
                curves.append(moving_average([float(r["success"]) for r in read_csv(p)], window))
        if not curves:
            continue
        n = min(len(c) for c in curves)
        y = np.stack([c[:n] for c in curves])
        x = np.arange(1, n + 1)
        ax.plot(x, y.mean(0), label=f"{arm} ({len(curves)} seeds)")
        ax.fill_between(x, y.min(0), y.max(0), alpha=0.25)
    if target is not None:
        ax.axhline(target, color="k", ls=":", lw=1, label="target")
    ax.set_xlabel("training episode")
    ax.set_ylabel(f"success (moving average, {window})")
    ax.set_ylim(0, 1.02)
    ax.set_title(f"{title}: mean over seeds, band = min-max")
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=120)
    plt.close(fig)


def ship_policy(d: Path, task: str, seed: int, test: dict[str, object]) -> dict[str, object]:
    """Ship run ``d``'s ``best.safetensors`` as ``shared/shipped_policies/<task>.safetensors``
    with a card: what its metadata, ``settings.json`` and ``best.json`` say, then ``test``
    (the run's held-out figures); returns the card."""
    from shared.learning.checkpoint import read_checkpoint, with_card
    from shared.shipped_policies import POLICY_DIR

    meta = read_checkpoint(d / "best.safetensors")[1]
    settings = json.loads((d / "settings.json").read_text())
    best = json.loads((d / "best.json").read_text())
    card: dict[str, object] = {
        "task": task,
        "stage": meta.task_options.get("stage"),
        "recipe": settings["recipe"]["name"],
        "seed": seed,
        "code_version": meta.code_version,
        "chosen_on": f"validation: {json.dumps(best)}",
        **test,
    }
    with_card(d / "best.safetensors", POLICY_DIR / f"{task}.safetensors", card)
    return card
