"""Training throughput against the number of Zenoh workers on this machine.

For each worker count N: ``deictic train --task T --workers N`` (the embedded
launcher: learner and router in one process, N worker processes) at one fixed
curriculum stage with the task's recipe otherwise, for ``--seconds``, then SIGTERM
(the graceful stop). The learner's ``learner.csv`` (one row a second) gives
environment steps and updates over the window after ``--warmup`` seconds: the
rates are their differences over that window, not the rows' instantaneous rates.
Beside them, the one-process run of the same settings (``--workers 0``) for the
ratio, from the counters and wall clock its summary gives at the stop.

Writes ``scaling.csv`` and ``scaling.png`` and prints one JSON object last.

    python benchmarks/worker_scaling.py --task block-align --stage 8 --workers 1 2 4
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import tempfile
from pathlib import Path

from run_dirs import deictic_cmd, saved_figure

from shared.tables import read_csv, write_csv


def train_cmd(a: argparse.Namespace, out: Path, workers: int) -> list[str]:
    cmd = [*deictic_cmd(), "train", "--task", a.task, "--no-curriculum", "--stage", str(a.stage)]
    cmd += ["--episodes", "1000000", "--eval-every", "0", "--eval-episodes", "1"]
    cmd += ["--no-progress", "--threads", "1", "--out", str(out)]
    return [*cmd, "--workers", str(workers)] if workers else cmd


def run_for(cmd: list[str], seconds: float, log: Path) -> dict[str, object]:
    """Run ``cmd`` for ``seconds``, then SIGTERM it; the run's JSON summary (stdout)."""
    with log.open("w") as err:
        p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=err, text=True)
        try:
            p.wait(seconds)
            raise RuntimeError(f"{' '.join(cmd)} ended early ({p.returncode}); see {log}")
        except subprocess.TimeoutExpired:
            p.send_signal(signal.SIGTERM)
            out, _ = p.communicate(timeout=180)
    summary: dict[str, object] = json.loads(out.strip().splitlines()[-1])
    return summary


def window(rows: list[dict[str, str]], warmup: float) -> dict[str, float]:
    """Rates from the learner's counters between ``warmup`` and the last row."""
    rows = [r for r in rows if r["wall_s"]]
    first = next(r for r in rows if float(r["wall_s"]) >= warmup)
    last = rows[-1]
    dt = float(last["wall_s"]) - float(first["wall_s"])

    def rate(name: str) -> float:
        return round((float(last[name]) - float(first[name])) / dt, 2)

    return {
        "window_s": round(dt, 1),
        "env_steps_per_s": rate("env_steps"),
        "updates_per_s": rate("updates"),
        "episodes_per_s": rate("episodes"),
    }


def one_process(a: argparse.Namespace, d: Path) -> dict[str, float]:
    """The same settings in one process: its counters over its whole wall clock
    (start-up included, so a slight underestimate)."""
    res = run_for(train_cmd(a, d / "workers-0", 0), a.seconds, d / "workers-0.log")
    wall = float(str(res["wall_s"]))
    return {
        "window_s": round(wall, 1),
        "env_steps_per_s": round(float(str(res["env_steps"])) / wall, 2),
        "updates_per_s": round(float(str(res["updates"])) / wall, 2),
        "episodes_per_s": round(float(str(res["episodes_done"])) / wall, 2),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="block-align")
    ap.add_argument("--stage", type=int, default=8)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--seconds", type=float, default=150.0)
    ap.add_argument("--warmup", type=float, default=45.0)
    ap.add_argument("--out", type=Path, default=Path("bench_out/worker_scaling"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, object]] = []
    with tempfile.TemporaryDirectory() as tmp:
        d = Path(tmp)
        base = one_process(a, d)
        rows.append({"workers": 0, **base})
        for n in a.workers:
            out = d / f"workers-{n}"
            run_for(train_cmd(a, out, n), a.seconds, d / f"workers-{n}.log")
            rows.append({"workers": n, **window(read_csv(out / "learner.csv"), a.warmup)})
    for r in rows:
        r["env_steps_vs_one_process"] = round(
            float(str(r["env_steps_per_s"])) / base["env_steps_per_s"], 2
        )
    write_csv(a.out / "scaling.csv", rows)
    with saved_figure(a.out / "scaling.png", "workers (0: one process)", "per second") as ax:
        xs = [int(str(r["workers"])) for r in rows]
        ax.plot(xs, [float(str(r["env_steps_per_s"])) for r in rows], "o-", label="env steps")
        ax.plot(xs, [float(str(r["updates_per_s"])) for r in rows], "s-", label="updates")
    print(
        json.dumps(
            {
                "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "task": a.task,
                "stage": a.stage,
                "rows": rows,
            }
        )
    )


if __name__ == "__main__":
    main()
