"""Soak test of an embedded run: kill -9 workers on a schedule, then SIGTERM the launcher.

Runs ``deictic train --task T --workers N`` for ``--duration`` seconds (default
600). Every ``--kill-every`` seconds one worker, in turn, gets SIGKILL; the
launcher must restart it (its stderr says so). Each second it samples the
launcher's and the workers' CPU and resident memory from ``/proc``. At the end
it sends SIGTERM and checks the issue's promises: exit 130, a checkpoint, no
worker left. Writes ``soak.json`` under ``--out`` and prints it last.

    python benchmarks/soak.py                                  # 10 minutes, block-align
    python benchmarks/soak.py --duration 60 --task grid-disk-3 # a quick look
"""

from __future__ import annotations

import argparse
import json
import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

STARTED = re.compile(r"worker (w\d+) started \(pid (\d+)\)")
TICK = os.sysconf("SC_CLK_TCK")
PAGE = os.sysconf("SC_PAGE_SIZE")


@dataclass(frozen=True)
class SoakConfig:
    """One soak run."""

    task: str = "block-align"
    """Task to train on."""
    workers: int = 2
    """Worker processes."""
    duration_s: float = 600.0
    """How long to train before SIGTERM."""
    kill_every_s: float = 60.0
    """Seconds between two SIGKILLs of a worker (0: none)."""
    out: Path = Path("benchmarks/out/soak")
    """Where the run and soak.json go."""


@dataclass
class Report:
    """What the soak measured."""

    kills: int = 0
    restarts_seen: int = 0
    restart_latency_s: list[float] = field(default_factory=list)
    """SIGKILL to the launcher's ``started`` line of the replacement, per kill."""
    launcher_cpu_pct: float = 0.0
    launcher_rss_mb_max: float = 0.0
    worker_rss_mb_max: float = 0.0
    learner_episodes: int = 0
    exit_code: int | None = None
    stop_s: float = 0.0
    checkpoint: bool = False
    orphans: list[int] = field(default_factory=list)


def _stat(pid: int) -> tuple[float, float] | None:
    """(CPU seconds, RSS MB) of a live process, None when it is gone or a zombie."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    if fields[0] == "Z":
        return None
    return (int(fields[11]) + int(fields[12])) / TICK, int(fields[21]) * PAGE / 2**20


def soak(cfg: SoakConfig) -> Report:
    run = cfg.out / "run"
    cmd = [sys.executable, "-m", "cli.main", "train", "--task", cfg.task]
    cmd += ["--workers", str(cfg.workers), "--episodes", "100000000", "--eval-every", "0"]
    cmd += ["--eval-episodes", "5", "--no-progress", "--out", str(run)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    lines: list[tuple[float, str]] = []
    lock = threading.Lock()

    def read() -> None:
        assert p.stderr is not None
        for raw in iter(p.stderr.readline, b""):
            with lock:
                lines.append((time.monotonic(), raw.decode(errors="replace")))

    threading.Thread(target=read, daemon=True).start()

    def started() -> list[tuple[float, str, int]]:
        with lock:
            found = [(t, STARTED.search(s)) for t, s in lines]
        return [(t, m[1], int(m[2])) for t, m in found if m is not None]

    rep = Report()
    t0 = time.monotonic()
    next_kill = t0 + cfg.kill_every_s if cfg.kill_every_s else float("inf")
    turn = 0
    cpu0 = None
    try:
        while time.monotonic() - t0 < cfg.duration_s and p.poll() is None:
            time.sleep(1.0)
            launcher = _stat(p.pid)
            if launcher is not None:
                cpu0 = cpu0 or (launcher[0], time.monotonic())
                rep.launcher_rss_mb_max = max(rep.launcher_rss_mb_max, launcher[1])
            current = {w: pid for _, w, pid in started()}
            for pid in current.values():
                s = _stat(pid)
                if s is not None:
                    rep.worker_rss_mb_max = max(rep.worker_rss_mb_max, s[1])
            if time.monotonic() >= next_kill and len(current) == cfg.workers:
                name = f"w{turn % cfg.workers}"
                turn += 1
                victim, before = current[name], len(started())
                os.kill(victim, signal.SIGKILL)
                killed = time.monotonic()
                rep.kills += 1
                deadline = killed + 60
                while len(started()) == before and time.monotonic() < deadline:
                    time.sleep(0.05)
                if len(started()) > before:
                    rep.restarts_seen += 1
                    rep.restart_latency_s.append(round(started()[-1][0] - killed, 2))
                next_kill = time.monotonic() + cfg.kill_every_s
        end = _stat(p.pid)
        if end is not None and cpu0 is not None:
            rep.launcher_cpu_pct = round(100 * (end[0] - cpu0[0]) / (time.monotonic() - cpu0[1]))
        pids = [pid for _, _, pid in started()]
        stop = time.monotonic()
        p.send_signal(signal.SIGTERM)
        stdout, _ = p.communicate(timeout=120)
        rep.stop_s = round(time.monotonic() - stop, 1)
        rep.exit_code = p.returncode
        rep.checkpoint = (run / "checkpoint.safetensors").is_file()
        rep.orphans = [pid for pid in pids if _stat(pid) is not None]
        summary = stdout.decode().strip().splitlines()
        if summary:
            rep.learner_episodes = int(json.loads(summary[-1]).get("episodes_done", 0))
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)
    return rep


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=SoakConfig.task)
    ap.add_argument("--workers", type=int, default=SoakConfig.workers)
    ap.add_argument("--duration", type=float, default=SoakConfig.duration_s)
    ap.add_argument("--kill-every", type=float, default=SoakConfig.kill_every_s)
    ap.add_argument("--out", type=Path, default=SoakConfig.out)
    a = ap.parse_args()
    cfg = SoakConfig(a.task, a.workers, a.duration, a.kill_every, a.out)
    cfg.out.mkdir(parents=True, exist_ok=True)
    rep = soak(cfg)
    text = json.dumps({"config": {**asdict(cfg), "out": str(cfg.out)}, **asdict(rep)})
    (cfg.out / "soak.json").write_text(text + "\n")
    print(text)
    ok = rep.exit_code == 130 and rep.checkpoint and not rep.orphans
    return 0 if ok and rep.restarts_seen == rep.kills else 1


if __name__ == "__main__":
    sys.exit(main())
