"""The flywheel: a served, shipped policy on a gap twin learns from its own cell episodes.

For each task (with the gap named for it) and seed, all through the product's own
processes on loopback:

1. **No gap, and the gap, before.** ``deictic serve --task T`` (the shipped policy)
   and ``deictic robot --backend sim`` on ``--baseline`` episodes, without the gap
   and then with it, on the same reset seeds: the figure to come back to, and how
   far the gap drops it.
2. **The loop.** A fresh server with a store and a canary; ``deictic learner
   --init-from T`` (no sim workers: cell episodes only) behind it, pushing a new
   version every ``--push-every`` accepted cell episodes once it passes the gate
   (``--gate-episodes`` sim validation episodes, ``--gate-margin``); and the cell,
   ``deictic robot --gap G --publish``, run after run of ``--chunk`` episodes on
   fresh seeds (every run a client restart on the same spool). The twin plays far
   faster than an arm, so a run waits until the learner made
   ``--updates-per-episode`` updates per cell episode so far: the pace of a real
   cell, where an episode takes tens of seconds. Once, after
   ``--kill-after`` cell episodes, the learner is killed with SIGKILL, one run of
   the cell goes on without it (its episodes wait in the spool), and the learner
   comes back with ``--resume``.
3. **The canary.** With the learner stopped, the last version it pushed plays
   ``--settle`` more episodes (its record: the canary's baseline), then a
   deliberately bad version (the same model, every weight zero) is pushed, and the
   cell plays ``--bad-episodes`` more; the server's canary must roll it back by
   itself within its window.

Per run it audits: episodes published (the cell's ledger) against accepted (the
learner's ``cells.csv``), none accepted twice, every robot run's exit code (a
failed ``/v1/act`` ends a run with 1), and the server's ``/v1/policy`` (versions,
live records, the rollback and why).

Writes, under ``--out``: ``flywheel.csv`` (one row per cell episode: task, seed,
episode, success, the version that acted, whether a hot swap came before it),
``runs.csv`` (one row per task and seed: figures and audit), ``flywheel.png``
(success against cell episodes, a rolling window, every swap marked, the no-gap
figure and its 3-point band), and each run's raw files. The last stdout line is
one JSON object of the headline figures. A finished (task, seed) is kept
(``summary.json``) and not run again.

    python benchmarks/flywheel.py --runs block-align=heavy-objects \
        peg-in-hole=hand-eye-3mm --seeds 0 1 --out /tmp/flywheel
"""

from __future__ import annotations

import argparse
import json
import shutil
import signal
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from run_dirs import deictic_cmd

from shared.net import free_port, wait_ready
from shared.spool import Spool
from shared.stats import wilson
from shared.tables import read_csv, write_csv

TOKEN = "flywheel-management-token"
SEED_BASE = 700_000
"""Reset seeds of the cell's episodes start here (train split; seed s adds s * 100,000)."""


def _args(argv: Sequence[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--runs", nargs="+", required=True, metavar="TASK=GAP")
    p.add_argument("--seeds", nargs="+", type=int, default=[0, 1])
    p.add_argument("--cell-episodes", type=int, default=300, help="cell episodes of the loop")
    p.add_argument("--chunk", type=int, default=25, help="episodes per robot run")
    p.add_argument("--baseline", type=int, default=50, help="episodes of each baseline")
    p.add_argument("--kill-after", type=int, default=100, help="cell episodes, then SIGKILL")
    p.add_argument("--settle", type=int, default=25, help="episodes of the last version")
    p.add_argument("--bad-episodes", type=int, default=30)
    p.add_argument("--push-every", type=int, default=25)
    p.add_argument("--gate-episodes", type=int, default=20)
    p.add_argument("--gate-margin", type=float, default=0.05)
    p.add_argument("--spi", type=float, default=160.0, help="learner samples per insert")
    p.add_argument(
        "--updates-per-episode",
        type=int,
        default=20,
        help="the cell's pace: a run starts once the learner made this many updates per "
        "cell episode it took (the twin is far faster than an arm)",
    )
    p.add_argument("--lr", type=float, default=1e-4, help="the fine-tuning's learning rate")
    p.add_argument("--double", action="store_true", help="the fine-tuning's targets: double DQN")
    p.add_argument(
        "--cell-demos",
        action="store_true",
        help="the cell's successful episodes are demonstrations too (DQfD's margin loss)",
    )
    p.add_argument(
        "--sim-workers",
        type=int,
        default=0,
        help="sim workers beside the cell (their episodes fill the sim replay; with none, "
        "every batch is the cell's)",
    )
    p.add_argument("--cell-fraction", type=float, default=0.5, help="with sim workers")
    p.add_argument("--epsilon", type=float, default=0.1, help="the sim workers' exploration (from)")
    p.add_argument("--window", type=int, default=50, help="rolling window of the curve")
    p.add_argument("--out", type=Path, required=True)
    return p.parse_args(argv)


def _get(url: str) -> dict[str, Any]:
    with urllib.request.urlopen(url, timeout=30) as r:
        doc: dict[str, Any] = json.loads(r.read())
    return doc


@contextmanager
def _server(d: Path, task: str, log_name: str) -> Iterator[str]:
    """``deictic serve --task`` with a store and the management token; its URL."""
    port = free_port()
    token = d / "token"
    token.write_text(TOKEN)
    cmd = [*deictic_cmd(), "serve", "--task", task, "--port", str(port), "--threads", "1"]
    cmd += ["--token-file", str(token), "--store-dir", str(d / "store")]
    url = f"http://127.0.0.1:{port}"
    with open(d / log_name, "a") as log:
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_ready(url, proc, timeout=180)
            yield url
        finally:
            proc.terminate()
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()


def _robot(
    d: Path,
    url: str,
    task: str,
    gap: str,
    seed: int,
    episodes: int,
    publish: list[str] | None = None,
    drain_s: float = 60.0,
) -> dict[str, Any]:
    """One ``deictic robot`` run into ``d``; its summary JSON plus the exit code."""
    cmd = [*deictic_cmd(), "robot", "--server", url, "--backend", "sim", "--task", task]
    cmd += ["--gap", gap, "--episodes", str(episodes), "--seed", str(seed), "--out", str(d)]
    cmd += publish or []
    if publish:
        cmd += ["--drain-timeout", str(drain_s)]
    d.mkdir(parents=True, exist_ok=True)
    with open(d / "robot.log", "w") as log:
        proc = subprocess.run(cmd, stdout=subprocess.PIPE, stderr=log, text=True, check=False)
    lines = proc.stdout.strip().splitlines()
    got: dict[str, Any] = json.loads(lines[-1]) if proc.returncode == 0 and lines else {}
    return {**got, "rc": proc.returncode, "command": " ".join(cmd)}


class Learner:
    """``deictic learner --init-from TASK`` with the flywheel's settings, started and killed."""

    def __init__(self, d: Path, task: str, seed: int, url: str, a: argparse.Namespace) -> None:
        self.d, self.port = d, free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.cmd = [*deictic_cmd(), "learner", "--task", task, "--init-from", task]
        self.cmd += ["--seed", str(seed), "--listen", self.endpoint, "--out", str(d / "learner")]
        self.cmd += ["--episodes", "100000", "--threads", "1", "--no-progress", "--lr", str(a.lr)]
        self.cmd += ["--learning-starts", "10", "--spi", str(a.spi), "--eval-every", "0"]
        self.cmd += ["--publish-to", url, "--publish-token-file", str(d / "token")]
        fraction = a.cell_fraction if a.sim_workers else 1.0
        self.cmd += ["--push-every-cells", str(a.push_every), "--cell-fraction", str(fraction)]
        self.cmd += ["--eps-start", str(a.epsilon)]  # eps_end is 0.1 too: constant
        self.workers = [
            [*deictic_cmd(), "worker", "--connect", self.endpoint, "--id", f"sim{i}"]
            + ["--seed", str(1000 * seed + i), "--threads", "1"]
            for i in range(a.sim_workers)
        ]
        self.worker_procs: list[subprocess.Popen[bytes]] = []
        self.cmd += ["--gate-episodes", str(a.gate_episodes), "--gate-margin", str(a.gate_margin)]
        self.cmd += ["--double"] if a.double else []
        self.cmd += ["--cell-demos"] if a.cell_demos else []
        self.proc: subprocess.Popen[bytes] | None = None
        self.starts = 0

    def start(self) -> None:
        resume = ["--resume"] if self.starts else []
        log = open(self.d / "learner.log", "ab")  # noqa: SIM115 (the process holds it)
        self.proc = subprocess.Popen([*self.cmd, *resume], stdout=log, stderr=log)
        self.starts += 1
        if not self.worker_procs:  # they wait for a learner, and outlive its restart
            self.worker_procs = [
                subprocess.Popen(w, stdout=log, stderr=log, start_new_session=True)
                for w in self.workers
            ]

    def updates(self) -> tuple[int, int]:
        """(updates now, updates at the start) from ``learner.csv``; (0, 0) before a row."""
        rows = read_csv(self.d / "learner" / "learner.csv")
        return (int(rows[-1]["updates"]), int(rows[0]["updates"])) if rows else (0, 0)

    def keep_pace(self, cells: int, per_episode: int, timeout: float = 900.0) -> None:
        """Wait until the learner made ``per_episode`` updates for each of ``cells``."""
        end = time.monotonic() + timeout
        while time.monotonic() < end and self.proc is not None and self.proc.poll() is None:
            now, start = self.updates()
            if now - start >= per_episode * cells:
                return
            time.sleep(1.0)

    def stop_workers(self) -> None:
        for w in self.worker_procs:
            w.terminate()
        for w in self.worker_procs:
            try:
                w.wait(60)
            except subprocess.TimeoutExpired:
                w.kill()
        self.worker_procs = []

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(120)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(30)
        self.proc = None


def _episodes(d: Path, cell_from: int) -> list[dict[str, Any]]:
    """A robot run's episodes with the version that acted in each (its last step's)."""
    steps = read_csv(d / "steps.csv")
    version = {int(s["episode"]): s["policy_version"] for s in steps}
    return [
        {
            "episode": cell_from + int(e["episode"]),
            "success": int(e["success"] == "True"),
            "policy_version": version.get(int(e["episode"]), ""),
        }
        for e in read_csv(d / "episodes.csv")
    ]


def _bad_checkpoint(src: Path, dst: Path) -> None:
    """The deliberately bad version: ``src``'s model with every weight zero."""
    import torch

    from shared.learning.checkpoint import load_model, save_checkpoint

    model, meta = load_model(src)
    with torch.no_grad():
        for p in model.parameters():
            p.zero_()
    save_checkpoint(dst, model, meta)


def _rate(rows: Sequence[dict[str, Any]]) -> float:
    return sum(r["success"] for r in rows) / max(len(rows), 1)


def run_one(task: str, gap: str, seed: int, a: argparse.Namespace) -> dict[str, Any]:
    d = a.out / task / f"seed{seed}"
    done = d / "summary.json"
    if done.exists():
        return dict(json.loads(done.read_text()))
    if d.exists():
        shutil.rmtree(d)  # an unfinished run starts over: its learner and spool with it
    d.mkdir(parents=True)
    t0 = time.perf_counter()
    base_seed = SEED_BASE + 100_000 * seed
    # 1. The shipped policy without the gap and with it, on the same seeds.
    with _server(d, task, "serve_baseline.log") as url:
        nogap = _robot(d / "baseline_nogap", url, task, "none", base_seed, a.baseline)
        before = _robot(d / "baseline_gap", url, task, gap, base_seed, a.baseline)
    for run in (nogap, before):
        if run["rc"] != 0:
            raise RuntimeError(f"baseline robot run failed: {run}")
    # 2. The loop, on fresh seeds.
    spool = d / "spool"
    rows: list[dict[str, Any]] = []
    robot_runs: list[dict[str, Any]] = []
    with _server(d, task, "serve.log") as url:
        learner = Learner(d, task, seed, url, a)
        learner.start()
        killed_at = None
        publish = ["--publish", learner.endpoint, "--spool", str(spool), "--cell-id", "cell"]
        try:
            chunk_seed = base_seed + 10_000
            while len(rows) < a.cell_episodes:
                n = min(a.chunk, a.cell_episodes - len(rows))
                # The run after the kill goes without a learner; the next drains it.
                left = a.cell_episodes - len(rows)
                down = killed_at is None and len(rows) >= a.kill_after and left > a.chunk
                if down:
                    learner.kill()
                    killed_at = len(rows)
                if not down:
                    learner.keep_pace(len(rows), a.updates_per_episode)
                rd = d / "cell" / f"run{len(robot_runs):03d}"
                got = _robot(rd, url, task, gap, chunk_seed, n, publish, 3.0 if down else 60.0)
                got["learner_down"] = down
                robot_runs.append(got)
                rows += _episodes(rd, len(rows))
                chunk_seed += n
                if down:
                    learner.start()  # --resume: the spool drains into it
        finally:
            learner.kill(signal.SIGTERM)  # its outputs; the last run drained into it
            learner.stop_workers()
        # The last version the learner pushed serves on (nothing published), so the
        # canary has its record to compare the bad version with.
        fine_tuned = _get(f"{url}/v1/policy")
        settle = _robot(d / "cell" / "settle", url, task, gap, chunk_seed, a.settle)
        robot_runs.append({**settle, "settle": True})
        settled = _episodes(d / "cell" / "settle", 0)
        chunk_seed += a.settle
        # 3. The canary: a bad version pushed over the fine-tuned one.
        from shared.api_client import publish_checkpoint

        bad = d / "bad.safetensors"
        _bad_checkpoint(d / "learner" / "checkpoint.safetensors", bad)
        bad_version = publish_checkpoint(url, bad, TOKEN)["version"]
        bd = d / "cell" / "bad"
        got = _robot(bd, url, task, gap, chunk_seed, a.bad_episodes)
        robot_runs.append({**got, "bad_version": bad_version})
        bad_rows = _episodes(bd, len(rows))
        after_bad = _get(f"{url}/v1/policy")
    # Audit and figures.
    ledger = {(r["incarnation"], r["seq"]) for r in read_csv(spool / "ledger.csv")}
    cells = read_csv(d / "learner" / "cells.csv")
    accepted = [(r["incarnation"], r["seq"]) for r in cells]
    gates = read_csv(d / "learner" / "gate.csv")
    versions, prev = [], None
    for r in rows:
        r["swap"] = int(prev is not None and r["policy_version"] != prev)
        prev = r["policy_version"]
        versions.append(prev)
    swaps = [r["episode"] for r in rows if r["swap"]]
    w = a.window
    target = _rate(_episodes(d / "baseline_nogap", 0))
    gap_rate = _rate(_episodes(d / "baseline_gap", 0))
    rolling = [_rate(rows[max(0, i + 1 - w) : i + 1]) for i in range(len(rows))]
    back = next((i + 1 for i in range(w - 1, len(rows)) if rolling[i] >= target - 0.03), None)
    on_bad = [r for r in bad_rows if r["policy_version"] == bad_version]
    rollback = after_bad.get("canary_rollback")
    good_rollbacks = 0 if rollback is None else int(rollback.get("from_version") != bad_version)
    last = rows[-w:]
    lo, hi = wilson(sum(r["success"] for r in last), len(last))
    summary = {
        "task": task,
        "gap": gap,
        "seed": seed,
        "nogap_success": target,
        "gap_success_before": gap_rate,
        "drop_points": round(100 * (target - gap_rate), 1),
        "cell_episodes": len(rows),
        "back_within_3_points_at": back,
        "last_window_success": _rate(last),
        "last_window_ci95": [lo, hi],
        "after_loop_success": _rate(settled),
        "after_loop_episodes": len(settled),
        "hot_swaps": len(swaps),
        "swap_episodes": swaps,
        "gate_checks": len(gates),
        "gate_refused": sum(1 for g in gates if g["passed"] == "0"),
        "published": len(ledger),
        "spooled_at_end": len(Spool(spool, "cell")),
        "accepted": len(accepted),
        "played_not_accepted": len(rows) - len(set(accepted)),
        "accepted_twice": len(accepted) - len(set(accepted)),
        "published_not_accepted": len(ledger - set(accepted)),
        "learner_killed_at": a.kill_after,
        "failed_robot_runs": sum(1 for r in robot_runs if r["rc"] != 0),
        "bad_version": bad_version,
        "bad_episodes_served": len(on_bad),
        "canary_rollback": rollback,
        "good_versions_rolled_back": good_rollbacks,
        "fine_tuned_version": fine_tuned.get("version"),
        "live": after_bad.get("live"),
        "wall_s": round(time.perf_counter() - t0),
    }
    curve = [{**r, "rolling": round(x, 4)} for r, x in zip(rows, rolling, strict=True)]
    write_csv(d / "episodes.csv", curve)
    fields = ("rc", "episodes", "success_rate", "learner_down", "settle", "bad_version")
    runs = [{k: r.get(k, "") for k in (*fields, "publish", "command")} for r in robot_runs]
    write_csv(d / "robot_runs.csv", runs)
    done.write_text(json.dumps(summary, indent=1) + "\n")
    return summary


def _plot(out: Path, summaries: list[dict[str, Any]], window: int) -> Path:
    """Rolling success against cell episodes, one panel per task, swaps marked."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = sorted({s["task"] for s in summaries})
    fig, axes = plt.subplots(1, len(tasks), figsize=(6 * len(tasks), 4), squeeze=False)
    try:
        for ax, task in zip(axes[0], tasks, strict=True):
            runs = [s for s in summaries if s["task"] == task]
            for s in runs:
                rows = read_csv(out / task / f"seed{s['seed']}" / "episodes.csv")
                x = [int(r["episode"]) + 1 for r in rows]
                y = [float(r["rolling"]) for r in rows]
                (line,) = ax.plot(x, y, label=f"seed {s['seed']}")
                c = line.get_color()
                for e in s["swap_episodes"]:
                    ax.axvline(e + 1, color=c, alpha=0.35, lw=0.8)
                ax.axhline(s["nogap_success"], color=c, ls="--", lw=0.8)
                ax.axhspan(s["nogap_success"] - 0.03, s["nogap_success"], color=c, alpha=0.08)
            ax.set_title(f"{task}, gap {runs[0]['gap']} (dashed: no gap; lines: hot swaps)")
            ax.set_xlabel("cell episodes")
            ax.set_ylabel(f"success over the last {window} episodes")
            ax.set_ylim(0, 1.02)
            ax.legend(fontsize=8)
        fig.tight_layout()
        fig.savefig(out / "flywheel.png", dpi=120)
    finally:
        plt.close(fig)
    return out / "flywheel.png"


def main(argv: Sequence[str] | None = None) -> int:
    a = _args(argv)
    a.out.mkdir(parents=True, exist_ok=True)
    pairs = [r.split("=", 1) for r in a.runs]
    if any(len(p) != 2 for p in pairs):
        raise SystemExit("--runs takes TASK=GAP pairs")
    summaries = []
    for task, gap in pairs:
        for seed in a.seeds:
            s = run_one(task, gap, seed, a)
            print(json.dumps({k: s[k] for k in ("task", "seed", "nogap_success",
                  "gap_success_before", "back_within_3_points_at", "last_window_success")}),
                  file=sys.stderr)  # fmt: skip
            summaries.append(s)
    flat = [{k: v for k, v in s.items() if not isinstance(v, list | dict)} for s in summaries]
    write_csv(a.out / "runs.csv", flat)
    rows = []
    for s in summaries:
        for r in read_csv(a.out / s["task"] / f"seed{s['seed']}" / "episodes.csv"):
            rows.append({"task": s["task"], "seed": s["seed"], **r})
    write_csv(a.out / "flywheel.csv", rows)
    _plot(a.out, summaries, a.window)
    head = {
        f"{s['task']}/seed{s['seed']}": {
            "nogap": s["nogap_success"],
            "gap_before": s["gap_success_before"],
            "back_at": s["back_within_3_points_at"],
            "last_window": s["last_window_success"],
            "played": s["cell_episodes"],
            "published": s["published"],
            "accepted": s["accepted"],
            "accepted_twice": s["accepted_twice"],
            "failed_robot_runs": s["failed_robot_runs"],
            "bad_rolled_back_after": s["bad_episodes_served"]
            if s["canary_rollback"] is not None
            else None,
            "good_versions_rolled_back": s["good_versions_rolled_back"],
        }
        for s in summaries
    }
    print(json.dumps(head))
    return 0


if __name__ == "__main__":
    sys.exit(main())
