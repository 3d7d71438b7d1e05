"""The Zenoh router's memory under the actor-learner's traffic, with workers killed.

The soak (benchmarks/soak.py) saw each ``deictic router`` process grow 28-64 % from
a third into its life to its end, in steps. This isolates the router: a real
``deictic router`` on loopback, one learner-like client publishing weights
(``--weights-kb`` every ``--weights-every-s``) and control, and ``--workers``
worker-like clients that subscribe to both and publish transitions
(``--transitions-kb`` every ``--transitions-every-s``). Every ``--kill-every-s`` a
random worker gets SIGKILL and a new one starts at once, as the launcher does.

Each arm runs the same schedule for ``--duration-s`` against a fresh router:

- ``shm-kills``: as above, with Zenoh's shared memory on in every session (Zenoh's
  own default, and the project's before it turned it off);
- ``shm-steady``: the same traffic, no kills (what the traffic alone costs);
- ``shm-arena2``: shm-kills, router with ``MALLOC_ARENA_MAX=2`` (fewer glibc
  arenas: if the growth were the allocator keeping freed memory, this curbs it);
- ``shm-graceful``: shm-kills with SIGTERM, the worker closing its session first;
- ``kills``: the project's transport (``TransportConfig.shared_memory`` off).

Writes ``memory.csv`` (arm, t_s, rss_mb), ``memory.png`` and prints one JSON
object last: per arm the RSS a third in and at the end, the growth between (the
soak's measure), and the slope over the second half (MB/min; a leak keeps a
slope, a high-water mark flattens).

    python benchmarks/router_memory.py --duration-s 600
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from run_dirs import deictic_cmd, saved_figure

from shared.net import free_port
from shared.procfs import resident_mb
from shared.tables import write_csv

RUN = "deictic/rmem"
ARMS = ("shm-kills", "shm-steady", "shm-arena2", "shm-graceful", "kills")


def _session(a: argparse.Namespace) -> Any:
    from shared.transport import TransportConfig, open_session

    connect = (f"tcp/127.0.0.1:{a.port}",)
    return open_session(TransportConfig(mode="client", connect=connect, shared_memory=a.shm))


def role_learner(a: argparse.Namespace) -> None:
    """Publish weights and control; take transitions."""
    s = _session(a)
    s.declare_subscriber(f"{RUN}/*/transitions/*", lambda _s: None)  # the router routes them
    weights = s.declare_publisher(f"{RUN}/learner/weights")
    control = s.declare_publisher(f"{RUN}/learner/control")
    blob = os.urandom(a.weights_kb * 1024)
    next_w = time.monotonic()
    while True:
        control.put(b"c" * 120)
        if time.monotonic() >= next_w:
            weights.put(blob)
            next_w += a.weights_every_s
        time.sleep(0.2)


def role_worker(a: argparse.Namespace) -> None:
    """Take weights and control; publish transitions."""
    s = _session(a)
    s.declare_subscriber(f"{RUN}/*/weights", lambda _s: None)
    s.declare_subscriber(f"{RUN}/*/control", lambda _s: None)
    pub = s.declare_publisher(f"{RUN}/w{a.index}/transitions/x")
    blob = os.urandom(a.transitions_kb * 1024)
    stop = [False]
    signal.signal(signal.SIGTERM, lambda *_: stop.__setitem__(0, True))
    while not stop[0]:
        pub.put(blob)
        time.sleep(a.transitions_every_s)
    s.close()  # the graceful arm: the router hears the session end


def spawn_role(
    a: argparse.Namespace, role: str, port: int, shm: bool, index: int = 0
) -> subprocess.Popen:
    args = [sys.executable, __file__, "--role", role, "--port", str(port), "--index", str(index)]
    args += ["--shm"] if shm else []
    for name in ("weights_kb", "weights_every_s", "transitions_kb", "transitions_every_s"):
        args += [f"--{name.replace('_', '-')}", str(getattr(a, name))]
    return subprocess.Popen(args, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def run_arm(arm: str, a: argparse.Namespace, rng: random.Random) -> list[tuple[float, float]]:
    port = free_port()
    shm = arm.startswith("shm-")
    env = dict(os.environ)
    if arm == "shm-arena2":
        env["MALLOC_ARENA_MAX"] = "2"
    router = subprocess.Popen(
        [
            *deictic_cmd(),
            "router",
            "--listen",
            f"tcp/127.0.0.1:{port}",
            *(["--shared-memory"] if shm else []),
            *(["--zenoh-config", str(a.router_config)] if a.router_config else []),
        ],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    procs: list[subprocess.Popen] = []
    samples: list[tuple[float, float]] = []
    try:
        time.sleep(1.0)
        procs.append(spawn_role(a, "learner", port, shm))
        workers = [spawn_role(a, "worker", port, shm, i) for i in range(a.workers)]
        t0 = time.monotonic()
        next_kill = t0 + a.kill_every_s
        while (now := time.monotonic()) - t0 < a.duration_s:
            if router.poll() is not None:
                raise RuntimeError(f"the router exited {router.returncode}")
            rss = resident_mb(router.pid, digits=2)
            if rss is None:
                raise RuntimeError(f"no VmRSS for {router.pid}")
            samples.append((round(now - t0, 1), rss))
            if arm != "shm-steady" and now >= next_kill:
                i = rng.randrange(len(workers))
                workers[i].send_signal(signal.SIGTERM if arm == "shm-graceful" else signal.SIGKILL)
                workers[i].wait()
                workers[i] = spawn_role(a, "worker", port, shm, i)
                next_kill += a.kill_every_s
            time.sleep(1.0)
        procs += workers
    finally:
        for p in [*procs, router]:
            p.kill()
            p.wait()
    return samples


def summarise(samples: list[tuple[float, float]]) -> dict[str, float]:
    t = np.array([s[0] for s in samples])
    r = np.array([s[1] for s in samples])
    third = r[np.searchsorted(t, t[-1] / 3)]
    half = t >= t[-1] / 2
    slope = float(np.polyfit(t[half] / 60, r[half], 1)[0])
    return {
        "rss_third_mb": round(float(third), 1),
        "rss_end_mb": round(float(r[-1]), 1),
        "rss_max_mb": round(float(r.max()), 1),
        "growth_pct": round(100 * (float(r[-1]) / float(third) - 1), 1),
        "slope_second_half_mb_per_min": round(slope, 3),
    }


def plot(out: Path, curves: dict[str, list[tuple[float, float]]]) -> None:
    with saved_figure(out, "s", "router RSS (MB)") as ax:
        for arm, s in curves.items():
            ax.plot([x[0] for x in s], [x[1] for x in s], label=arm)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--role", choices=("learner", "worker"), help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--index", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--shm", action="store_true", help=argparse.SUPPRESS)
    ap.add_argument("--arms", nargs="+", choices=ARMS, default=list(ARMS))
    ap.add_argument("--duration-s", type=float, default=600.0)
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--kill-every-s", type=float, default=20.0)
    ap.add_argument("--weights-kb", type=int, default=600)
    ap.add_argument("--weights-every-s", type=float, default=2.0)
    ap.add_argument("--transitions-kb", type=int, default=400)
    ap.add_argument("--transitions-every-s", type=float, default=1.0)
    ap.add_argument("--router-config", type=Path, help="zenohd JSON5 for the router")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("bench_out/router_memory"))
    a = ap.parse_args()
    if a.role == "learner":
        return role_learner(a)
    if a.role == "worker":
        return role_worker(a)
    a.out.mkdir(parents=True, exist_ok=True)
    rng = random.Random(a.seed)
    curves = {arm: run_arm(arm, a, rng) for arm in a.arms}
    rows = [{"arm": arm, "t_s": t, "rss_mb": r} for arm, s in curves.items() for t, r in s]
    write_csv(a.out / "memory.csv", rows, ("arm", "t_s", "rss_mb"))
    plot(a.out / "memory.png", curves)
    result = {arm: summarise(s) for arm, s in curves.items()}
    config = {k: v for k, v in vars(a).items() if k not in ("role", "port", "index", "shm")}
    print(json.dumps({"config": {**config, "out": str(a.out)}, **result}, default=str))


if __name__ == "__main__":
    main()
