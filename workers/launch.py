"""Embedded distributed training: one learner with an in-process router, N worker processes.

``deictic train --task T --workers N`` lands here. The learner's Zenoh session
is a router listening on a free loopback port (multicast scouting off), and
each worker is a real ``deictic worker`` process connected to it, exactly as
on many hosts, only closer together. Worker logs go to ``out/worker-<i>.log``.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, replace
from pathlib import Path

from shared import seeding
from shared.net import free_port
from workers.learner import LearnerConfig, run_learner
from workers.train import TrainResult
from workers.transport import TransportConfig

STOP_GRACE_S = 15.0
"""How long workers get to exit after the learner says stop."""


@dataclass(frozen=True)
class LaunchConfig:
    """An embedded run: the learner's settings plus how many workers to start."""

    learner: LearnerConfig
    """The learner; its transport is replaced by a loopback router."""
    workers: int = 2
    """Worker processes to start."""
    port: int = 0
    """Loopback port of the router (0: pick a free one)."""


def worker_command(endpoint: str, run: str, worker_id: str, seed: int) -> list[str]:
    """The ``deictic worker`` command line of one embedded worker."""
    return [
        sys.executable,
        "-m",
        "cli.main",
        "worker",
        "--connect",
        endpoint,
        "--run",
        run,
        "--id",
        worker_id,
        "--seed",
        str(seed),
    ]


def launch(cfg: LaunchConfig) -> TrainResult:
    """Start the learner and the workers; train; stop the workers; return the learner's result."""
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    endpoint = f"tcp/127.0.0.1:{cfg.port or free_port()}"
    lcfg = replace(cfg.learner, transport=TransportConfig(mode="router", listen=(endpoint,)))
    out = Path(lcfg.train.out)
    out.mkdir(parents=True, exist_ok=True)
    procs: list[subprocess.Popen[bytes]] = []
    logs = []
    grace = 0.0  # on failure the workers are stopped at once
    try:
        for i in range(cfg.workers):
            log = open(out / f"worker-{i}.log", "wb")  # noqa: SIM115 (closed below)
            logs.append(log)
            seed = seeding.int_seed(lcfg.train.seed, "worker", i) % 2**31
            cmd = worker_command(endpoint, lcfg.run, f"w{i}", seed)
            procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT))
        result = run_learner(lcfg)
        grace = STOP_GRACE_S
        return result
    finally:
        for p in procs:
            try:
                p.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                p.terminate()
                p.wait(timeout=5)
        for log in logs:
            log.close()
