"""Soak: train for real while a scheduler kills workers, the learner and the router.

The stack of ``docker-compose.yml``, on loopback: a ``deictic router``, a
``deictic learner`` (checkpointing, pushing each checkpoint to the policy
server), N ``deictic worker`` processes kept alive by the launcher's own
:class:`workers.launch.WorkerSupervisor`, and a ``deictic serve`` policy server. All
are separate processes, so each can be killed alone. Meanwhile:

- workers get SIGKILL at random moments (exponential gaps); the supervisor
  restarts them, and the time until the new incarnation publishes its first
  episode is measured;
- the learner gets SIGKILL once and is restarted (it resumes from its
  checkpoint and replay), and the router is killed and restarted once;
- client threads post ``/v1/act`` throughout while the learner pushes its
  checkpoints and a manager thread rolls back now and then;
- every process's resident memory is sampled each second.

At the end the run is stopped as a user would (SIGTERM to the learner, which
tells the workers to stop) and the books are balanced with
:mod:`workers.audit`: every episode in the workers' ledgers against the
learner's ``episodes.csv``. Writes ``soak.json`` and ``memory.csv`` under
``--out`` and prints the report last; exits 1 if a promise failed.

    python benchmarks/soak.py                                   # 10 minutes
    python benchmarks/soak.py --duration 120 --task grid-disk-3 # a quick look
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import random
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from shared.api_client import ApiClient, ApiClientConfig, PolicyServerError
from shared.net import free_port, wait_for
from shared.procfs import resident_mb
from shared.tables import read_csv, write_csv
from shared.tasks import make_task
from workers.audit import Fault, audit, read_learner, read_ledgers
from workers.launch import RestartPolicy, WorkerSpec, WorkerSupervisor, worker_command, worker_seed

TICK = os.sysconf("SC_CLK_TCK")
STARTED = re.compile(r"worker (\S+) started \(pid (\d+)\)")
RUN = "soak"


@dataclass(frozen=True)
class SoakConfig:
    """One soak run."""

    task: str = "block-align"
    workers: int = 3
    duration_s: float = 600.0
    """Training time before the stop."""
    worker_kill_mean_s: float = 45.0
    """Mean gap between two worker SIGKILLs (exponential, so at random moments)."""
    learner_kill_at: float = 0.35
    router_restart_at: float = 0.65
    """When (share of the duration) the learner is killed and the router restarted."""
    clients: int = 2
    client_hz: float = 4.0
    """Requests per second per client."""
    rollback_every_s: float = 50.0
    checkpoint_every: int = 150
    """Learner updates between checkpoints (each one pushed to the server)."""
    seed: int = 0
    stage: int = 0
    """Train one stage without the curriculum (a constant workload, for memory); 0: the
    recipe's curriculum, whose growing lattices legitimately grow every process."""
    out: Path = Path("benchmarks/out/soak")


@dataclass
class Requests:
    sent: int = 0
    answered: int = 0
    failed: int = 0
    errors: list[str] = field(default_factory=list)
    versions: set[str] = field(default_factory=set)


@dataclass
class Report:
    """What the soak measured (the issue's promises are the ``ok_*`` fields)."""

    duration_s: float = 0.0
    worker_kills: int = 0
    worker_back_s: list[float] = field(default_factory=list)
    """SIGKILL of a worker to the first episode its restarted incarnation published."""
    learner_kills: int = 0
    router_restarts: int = 0
    published: int = 0
    received: int = 0
    accepted_twice: int = 0
    """Episodes one learner process accepted twice."""
    recovered: int = 0
    """Episodes a restarted learner took again: the dead one had them after its last
    checkpoint (so not in the restored replay) and their workers sent them again."""
    lost_in_flight: int = 0
    lost: int = 0
    outcomes: dict[str, int] = field(default_factory=dict)
    replay_lost_at_learner_kill: int = 0
    """Episodes the killed learner had accepted after its last checkpoint (not in the
    replay it restored)."""
    requests_sent: int = 0
    requests_answered: int = 0
    requests_failed: int = 0
    request_errors: list[str] = field(default_factory=list)
    versions_served: int = 0
    final_version: str = ""
    """The content digest served at the end."""
    rollbacks: int = 0
    rollbacks_failed: int = 0
    ingest_errors: int = 0
    worker_tracebacks: int = 0
    server_ready_at_end: bool = False
    orphans: list[int] = field(default_factory=list)
    learner_exit: int | None = None
    faults: list[str] = field(default_factory=list)
    """Each kill and restart, seconds into the run."""
    memory_growth_pct: dict[str, float] = field(default_factory=dict)
    """Per long-lived process: RSS at the end against RSS once warm (a third in)."""
    ok_no_loss: bool = False
    ok_no_duplicates: bool = False
    ok_no_failed_requests: bool = False
    ok_no_thread_deaths: bool = False
    ok_workers_back_within_10s: bool = False
    ok_no_orphans: bool = False
    ok_memory_within_10pct: bool = False


def deictic() -> list[str]:
    return [sys.executable, "-m", "cli.main"]


class Stack:
    """The processes of the soak and how to start each."""

    def __init__(self, cfg: SoakConfig) -> None:
        self.cfg = cfg
        self.dir = cfg.out / "run"
        self.dir.mkdir(parents=True, exist_ok=True)
        self.zport, self.sport = free_port(), free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zport}"
        self.url = f"http://127.0.0.1:{self.sport}"
        self.token = secrets.token_hex(16)
        self.token_file = self.dir / "token"
        self.token_file.write_text(self.token + "\n")
        self.learner_dir = self.dir / "learner"
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self.seen_pids: set[int] = set()
        self.worker_pids: dict[str, int] = {}
        self.worker_started: dict[str, list[float]] = defaultdict(list)
        self.lock = threading.Lock()

    def spawn(self, name: str, cmd: list[str]) -> None:
        log = open(self.dir / f"{name}.log", "ab")  # noqa: SIM115 (the child holds it)
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        self.procs[name] = p
        self.seen_pids.add(p.pid)

    def router(self) -> None:
        self.spawn("router", [*deictic(), "router", "--listen", self.endpoint])

    def learner(self) -> None:
        c = self.cfg
        self.spawn(
            "learner",
            [
                *deictic(), "learner", "--task", c.task, "--seed", str(c.seed),
                "--connect", self.endpoint, "--run", RUN, "--out", str(self.learner_dir),
                "--episodes", "100000000", "--eval-every", "0",
                "--checkpoint-every", str(c.checkpoint_every), "--no-tensorboard",
                "--resume", "--no-progress", "--publish-to", self.url,
                "--publish-token-file", str(self.token_file),
                *(("--no-curriculum", "--stage", str(c.stage)) if c.stage else ()),
            ],
        )  # fmt: skip

    def server(self) -> None:
        self.spawn(
            "server",
            [
                *deictic(), "serve",
                "--checkpoint", str(self.learner_dir / "checkpoint.safetensors"),
                "--port", str(self.sport), "--token-file", str(self.token_file),
                "--store-dir", str(self.dir / "store"), "--threads", "1",
            ],
        )  # fmt: skip

    def say(self, line: str) -> None:
        """The supervisor's log lines: which worker runs as which pid."""
        m = STARTED.search(line)
        if m is not None:
            with self.lock:
                self.worker_pids[m[1]] = int(m[2])
                self.worker_started[m[1]].append(time.time())
                self.seen_pids.add(int(m[2]))
        with (self.dir / "supervisor.log").open("a") as f:
            f.write(line + "\n")

    def supervisor(self) -> WorkerSupervisor:
        specs = []
        for i in range(self.cfg.workers):
            wid = f"w{i}"
            cmd = worker_command(self.endpoint, RUN, wid, worker_seed(self.cfg.seed, i))
            cmd += ["--ledger", str(self.dir / f"{wid}.ledger.csv")]
            specs.append(WorkerSpec(wid, cmd, self.dir / f"{wid}.log"))
        return WorkerSupervisor(specs, RestartPolicy(), say=self.say)


def clients(
    stack: Stack, cfg: SoakConfig, stop: threading.Event, req: Requests
) -> list[threading.Thread]:
    task = make_task(cfg.task)
    hm = task.reset(seed=cfg.seed).heightmap
    task.close()
    lock = threading.Lock()

    def client(k: int) -> None:
        rng = random.Random(k)
        with ApiClient(ApiClientConfig(stack.url, timeout=30.0)) as c:
            while not stop.is_set():
                with lock:
                    req.sent += 1
                try:
                    r = c.act(hm, holding=False, state_token=None)
                    with lock:
                        req.answered += 1
                        req.versions.add(r.policy_version)
                except PolicyServerError as e:
                    with lock:
                        req.failed += 1
                        if len(req.errors) < 10:
                            req.errors.append(str(e))
                stop.wait(rng.expovariate(cfg.client_hz))

    return [threading.Thread(target=client, args=(k,), daemon=True) for k in range(cfg.clients)]


def soak(cfg: SoakConfig) -> Report:
    stack = Stack(cfg)
    rep = Report()
    faults: list[Fault] = []
    req = Requests()
    stop = threading.Event()
    memory: list[tuple[float, str, int, float]] = []
    rng = random.Random(cfg.seed)
    sup: WorkerSupervisor | None = None
    try:
        stack.router()
        time.sleep(1.0)
        stack.learner()
        sup = stack.supervisor()
        sup.start()
        ckpt = stack.learner_dir / "checkpoint.safetensors"
        wait_for("the learner's first checkpoint", ckpt.is_file, 300, every=0.2)
        stack.server()
        with ApiClient(ApiClientConfig(stack.url, timeout=5.0)) as probe:
            wait_for("the policy server", lambda: _alive(probe), 120, every=0.2)
        threads = clients(stack, cfg, stop, req)
        for t in threads:
            t.start()
        manager = ApiClient(ApiClientConfig(stack.url, timeout=30.0, token=stack.token))
        t0 = time.monotonic()
        next_kill = t0 + rng.expovariate(1 / cfg.worker_kill_mean_s)
        next_rollback = t0 + cfg.rollback_every_s
        learner_due, router_due = True, True
        quiet_until = 0.0  # no worker kill right after a learner or router fault
        pending: list[tuple[str, float, int]] = []  # (worker, kill time, starts before)
        while (now := time.monotonic()) - t0 < cfg.duration_s:
            time.sleep(1.0)
            wall = time.time()
            for name, p in list(stack.procs.items()):
                mb = resident_mb(p.pid, digits=None)
                if mb is not None:
                    memory.append((wall, name, p.pid, mb))
            with stack.lock:
                workers = dict(stack.worker_pids)
            for wid, pid in workers.items():
                mb = resident_mb(pid, digits=None)
                if mb is not None:
                    memory.append((wall, wid, pid, mb))
            frac = (now - t0) / cfg.duration_s
            if learner_due and frac >= cfg.learner_kill_at:
                learner_due = False
                faults.append(Fault(time.time(), None, "kill -9 learner"))
                stack.procs["learner"].kill()
                stack.procs["learner"].wait(timeout=10)
                rep.learner_kills += 1
                time.sleep(2.0)
                stack.learner()
                quiet_until = time.monotonic() + 60
            if router_due and frac >= cfg.router_restart_at:
                router_due = False
                faults.append(Fault(time.time(), None, "kill -9 router"))
                stack.procs["router"].kill()
                stack.procs["router"].wait(timeout=10)
                rep.router_restarts += 1
                time.sleep(1.0)
                stack.router()
                quiet_until = time.monotonic() + 30
            if now >= next_kill:
                next_kill = now + rng.expovariate(1 / cfg.worker_kill_mean_s)
                if now >= quiet_until and workers:
                    wid = rng.choice(sorted(workers))
                    with stack.lock:
                        before = len(stack.worker_started[wid])
                    faults.append(Fault(time.time(), wid, f"kill -9 {wid}"))
                    os.kill(workers[wid], signal.SIGKILL)
                    rep.worker_kills += 1
                    pending.append((wid, time.time(), before))
            if now >= next_rollback:
                next_rollback = now + cfg.rollback_every_s
                try:
                    manager.rollback()
                    rep.rollbacks += 1
                except PolicyServerError:
                    rep.rollbacks_failed += 1
            for item in list(pending):
                back = _first_publish_after(stack, *item)
                if back is not None:
                    rep.worker_back_s.append(round(back, 2))
                    pending.remove(item)
        rep.duration_s = round(time.monotonic() - t0, 1)
        start = time.time() - rep.duration_s
        rep.faults = [f"{f.time - start:.0f} s: {f.what}" for f in faults]
        # The books: everything published by now must reach the learner.
        until = time.time()

        def books() -> Any:
            published = [
                p for p in read_ledgers(stack.dir.glob("w*.ledger.csv")) if p.time <= until
            ]
            return audit(published, read_learner(stack.learner_dir / "episodes.csv"), faults)

        with contextlib.suppress(TimeoutError):  # what is still missing is reported below
            wait_for("the learner's books to balance", lambda: books().lost == 0, 60, every=0.2)
        books_now = books()
        names = ("published", "received", "accepted_twice", "recovered", "lost_in_flight", "lost")
        for name in names:
            setattr(rep, name, getattr(books_now, name))
        rep.outcomes = books_now.outcomes
        rep.worker_back_s += [float("inf")] * len(pending)
        stop.set()
        for t in threads:
            t.join(timeout=35)
        rep.requests_sent, rep.requests_answered = req.sent, req.answered
        rep.requests_failed, rep.request_errors = req.failed, req.errors
        rep.versions_served = len(req.versions)
        rep.server_ready_at_end = manager.ready()
        rep.final_version = _version(manager)
        manager.close()
        rep.replay_lost_at_learner_kill = _replay_lost(stack, faults)
        rep.ingest_errors = _ingest_errors(stack)
        # Stop as a user would: SIGTERM to the learner, which tells the workers to stop.
        learner = stack.procs["learner"]
        learner.send_signal(signal.SIGTERM)
        try:
            rep.learner_exit = learner.wait(timeout=120)
        except subprocess.TimeoutExpired:
            learner.kill()
        sup.stop(grace=30)
        sup = None
        for name in ("server", "router"):
            stack.procs[name].send_signal(signal.SIGTERM)
            try:
                stack.procs[name].wait(timeout=30)
            except subprocess.TimeoutExpired:
                stack.procs[name].kill()
        time.sleep(1.0)
        rep.orphans = sorted(pid for pid in stack.seen_pids if resident_mb(pid) is not None)
        rep.worker_tracebacks = sum(
            (stack.dir / f"w{i}.log").read_text(errors="replace").count("Traceback")
            for i in range(cfg.workers)
        )
        rep.memory_growth_pct = {
            **_growth([m for m in memory if m[1] != "learner"]),
            "learner (net of replay)": _learner_growth(stack),
        }
    finally:
        stop.set()
        if sup is not None:
            sup.stop(grace=0)
        for p in stack.procs.values():
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)
    _write_memory(cfg.out / "memory.csv", memory)
    rep.ok_no_loss = rep.lost == 0
    rep.ok_no_duplicates = rep.accepted_twice == 0
    rep.ok_no_failed_requests = rep.requests_failed == 0 and rep.requests_answered > 0
    rep.ok_no_thread_deaths = rep.ingest_errors == 0 and rep.worker_tracebacks == 0
    rep.ok_no_thread_deaths &= rep.server_ready_at_end
    rep.ok_workers_back_within_10s = bool(rep.worker_back_s) and max(rep.worker_back_s) <= 10
    rep.ok_no_orphans = not rep.orphans
    rep.ok_memory_within_10pct = all(g <= 10 for g in rep.memory_growth_pct.values())
    return rep


def _alive(c: ApiClient) -> bool:
    try:
        c.policy()
        return True
    except PolicyServerError:
        return False


def _first_publish_after(stack: Stack, wid: str, killed: float, before: int) -> float | None:
    """Seconds from the kill to the restarted incarnation's first publish, once it did."""
    with stack.lock:
        if len(stack.worker_started[wid]) <= before:
            return None
    path = stack.dir / f"{wid}.ledger.csv"
    rows = read_ledgers([path])
    if not rows:
        return None
    incarnations: dict[int, float] = {}
    for r in rows:
        incarnations.setdefault(r.id[1], r.time)
    after = [t for t in incarnations.values() if t > killed]
    return min(after) - killed if after else None


def _replay_lost(stack: Stack, faults: list[Fault]) -> int:
    """Accepted by the killed learner after the checkpoint its successor restored."""
    log = (stack.dir / "learner.log").read_text(errors="replace")
    saved = [int(m) for m in re.findall(r"saved at episode (\d+)\)", log)]
    kills = [f.time for f in faults if f.what == "kill -9 learner"]
    if not kills:
        return 0
    rows = [r for r in read_csv(stack.learner_dir / "episodes.csv") if r["outcome"] == "accepted"]
    before = [r for r in rows if float(r["time"]) <= kills[0]]
    restored_at = saved[-1] if saved else 0
    return sum(int(r["episode"]) > restored_at for r in before)


def _ingest_errors(stack: Stack) -> int:
    rows = read_csv(stack.learner_dir / "learner.csv")
    # The counters restart with each learner process: add each run's last value.
    total, prev = 0, 0
    for r in rows:
        v = int(r.get("ingest_errors") or 0)
        if v < prev:
            total += prev
        prev = v
    return total + prev


def _version(c: ApiClient) -> str:
    """The version (content digest) the server serves now."""
    try:
        return c.policy().version
    except PolicyServerError:
        return ""


def _growth(memory: list[tuple[float, str, int, float]]) -> dict[str, float]:
    """Per (name, pid) that lived over 120 s: RSS at the end against RSS a third in."""
    by: dict[tuple[str, int], list[tuple[float, float]]] = defaultdict(list)
    for t, name, pid, mb in memory:
        by[(name, pid)].append((t, mb))
    out = {}
    for (name, pid), pts in by.items():
        if pts[-1][0] - pts[0][0] < 120:
            continue
        warm = pts[len(pts) // 3][1]
        out[f"{name}:{pid}"] = round(100 * (pts[-1][1] - warm) / warm, 1)
    return out


def _learner_growth(stack: Stack) -> float:
    """The last learner's resident memory net of its replay rows (learner.csv), at the
    end against a third into its life: the replay fills by design, anything else leaks."""
    rows = [r for r in read_csv(stack.learner_dir / "learner.csv") if r.get("rss_mb")]
    starts = [
        i for i in range(1, len(rows)) if float(rows[i]["wall_s"]) < float(rows[i - 1]["wall_s"])
    ]
    last = rows[starts[-1] if starts else 0 :]
    net = [float(r["rss_mb"]) - float(r["replay_mb"] or 0) for r in last]
    warm = net[len(net) // 3]
    return round(100 * (net[-1] - warm) / warm, 1)


def _write_memory(path: Path, memory: list[tuple[float, str, int, float]]) -> None:
    rows = [
        {"time": round(t, 1), "process": n, "pid": p, "rss_mb": round(m, 1)}
        for t, n, p, m in memory
    ]
    write_csv(path, rows, ("time", "process", "pid", "rss_mb"))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default=SoakConfig.task)
    ap.add_argument("--workers", type=int, default=SoakConfig.workers)
    ap.add_argument("--duration", dest="duration_s", type=float, default=SoakConfig.duration_s)
    ap.add_argument(
        "--worker-kill-mean",
        dest="worker_kill_mean_s",
        type=float,
        default=SoakConfig.worker_kill_mean_s,
    )
    ap.add_argument("--stage", type=int, default=SoakConfig.stage)
    ap.add_argument("--out", type=Path, default=SoakConfig.out)
    cfg = SoakConfig(**vars(ap.parse_args()))  # each flag's dest is a SoakConfig field
    cfg.out.mkdir(parents=True, exist_ok=True)
    rep = soak(cfg)
    doc = {"config": {**asdict(cfg), "out": str(cfg.out)}, **asdict(rep)}
    text = json.dumps(doc, default=str)
    (cfg.out / "soak.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")
    print(text)
    return 0 if all(v for k, v in asdict(rep).items() if k.startswith("ok_")) else 1


if __name__ == "__main__":
    sys.exit(main())
