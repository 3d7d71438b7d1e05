"""Embedded distributed training: one learner with an in-process router, N supervised workers.

``deictic train --task T --workers N`` lands here. The learner's Zenoh session
is a router listening on a free loopback port (multicast scouting off), and
each worker is a real worker process (``python -m workers.actor``) connected to it, as
on many hosts, only closer together. Worker logs go to ``out/worker-<i>.log``.

The launcher is the workers' supervisor (:class:`WorkerSupervisor`). A worker that
dies (any exit but 0, which a worker gives only when the learner said stop) is
restarted after a back-off that doubles with each quick death, logged, and
counted in the learner's status (``worker_restarts`` in ``learner.csv`` and the
progress bar). Workers run in their own process group, so a Ctrl-C in the
terminal reaches only the launcher, which then stops them itself; and no
worker outlives it: each is started with ``PR_SET_PDEATHSIG`` (Linux) and also
exits by itself once its parent is gone (``ActorConfig.parent_pid``).
SIGTERM and Ctrl-C end the run as the single-process one ends: the learner
stops, writes its checkpoint and logs, the workers are stopped, exit 130.
"""

from __future__ import annotations

import ctypes
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import IO

from tqdm import tqdm

from shared import seeding
from shared.net import free_port
from shared.transport import TransportConfig
from workers.config import ActorConfig, LearnerConfig, TrainResult
from workers.learner import Learner
from workers.signals import stop_on_signals

STOP_GRACE_S = 15.0
"""How long workers get to exit after the learner says stop (then SIGTERM, SIGKILL)."""
STOP_REPEAT_S = 0.25
"""While workers remain, the learner repeats stop this often (a restarted one hears it)."""
_PR_SET_PDEATHSIG = 1


@dataclass(frozen=True)
class RestartPolicy:
    """When a dead worker is started again."""

    first_s: float = 0.5
    """Delay before restarting a worker that died."""
    max_s: float = 30.0
    """Longest delay: a worker that keeps dying is retried this often."""
    healthy_s: float = 30.0
    """A worker that lived this long starts its back-off afresh."""

    def delay(self, quick_deaths: int) -> float:
        """The delay after ``quick_deaths`` deaths in a row, each before ``healthy_s``."""
        return float(min(self.first_s * 2 ** max(quick_deaths - 1, 0), self.max_s))


@dataclass(frozen=True)
class LaunchConfig:
    """An embedded run: the learner's settings plus how many workers to start."""

    learner: LearnerConfig
    """The learner; its transport is replaced by a loopback router."""
    workers: int = 2
    """Worker processes to start."""
    port: int = 0
    """Loopback port of the router (0: pick a free one)."""
    restart: RestartPolicy = RestartPolicy()
    """Back-off for restarting dead workers."""


def worker_seed(run_seed: int, index: int) -> int:
    """The ``--seed`` of embedded worker ``index``: its own streams, from the run's seed."""
    return seeding.int_seed(run_seed, "worker", index) % 2**31


def worker_command(endpoint: str, run: str, worker_id: str, seed: int) -> list[str]:
    """The command line of one embedded worker: the workers' own entry point
    (``python -m workers.actor``) with its ActorConfig as JSON."""
    cfg = ActorConfig(
        transport=TransportConfig(mode="client", connect=(endpoint,)),
        run=run,
        worker_id=worker_id,
        seed=seed,
        parent_pid=os.getpid(),
    )
    return [sys.executable, "-m", "workers.actor", cfg.to_json()]


def _die_with_parent() -> None:
    """In the child before exec: SIGTERM when the parent goes; not our terminal's signals."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):  # not Linux: the worker's parent check remains
        pass


@dataclass(frozen=True)
class WorkerSpec:
    """One supervised worker: its name, command line and log file."""

    name: str
    cmd: list[str]
    log: Path


@dataclass
class _Slot:
    """One worker's place: its spec, open log, current process and restart book-keeping."""

    spec: WorkerSpec
    log: IO[bytes]
    proc: subprocess.Popen[bytes] | None = None
    started: float = 0.0
    quick_deaths: int = 0
    due: float = 0.0
    """When a dead worker is to be started again (0: it is running)."""


class WorkerSupervisor:
    """Keeps worker processes alive: one thread starts them, restarts the dead, stops them.

    The same thread forks every worker, so ``PR_SET_PDEATHSIG`` (which follows the
    forking thread) fires only when supervision ends or the process dies.
    """

    def __init__(
        self,
        workers: list[WorkerSpec],
        policy: RestartPolicy,
        say: Callable[[str], None] = lambda m: tqdm.write(m, file=sys.stderr),
    ) -> None:
        self.policy = policy
        self.say = say
        self.restarts = 0
        self.errors = 0
        self._slots = [_Slot(w, open(w.log, "ab")) for w in workers]  # noqa: SIM115
        self._stopping = threading.Event()
        self._grace = 0.0
        self._lock = threading.Lock()
        self._thread = threading.Thread(target=self._loop, name="supervisor", daemon=True)

    def start(self) -> None:
        self._thread.start()

    def counters(self) -> dict[str, int]:
        """``workers_alive`` and ``worker_restarts``, for the learner's status."""
        with self._lock:
            alive = sum(s.proc is not None and s.proc.poll() is None for s in self._slots)
            return {"workers_alive": alive, "worker_restarts": self.restarts}

    def running(self) -> int:
        """Workers whose process is alive right now."""
        return self.counters()["workers_alive"]

    def stop(self, grace: float) -> None:
        """Give the workers ``grace`` seconds to exit, then terminate, then kill them."""
        self._grace = grace
        self._stopping.set()
        if self._thread.is_alive():
            self._thread.join()
        else:  # never started, or the loop failed: stop what is there from here
            self._shutdown()

    def _spawn(self, slot: _Slot) -> None:
        slot.proc = subprocess.Popen(
            slot.spec.cmd,
            stdout=slot.log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            preexec_fn=_die_with_parent,
        )
        slot.started, slot.due = time.monotonic(), 0.0
        self.say(f"worker {slot.spec.name} started (pid {slot.proc.pid})")

    def _check(self, slot: _Slot, now: float) -> None:
        p = slot.proc
        if slot.due == 0.0 and p is not None and p.poll() is not None:
            if p.returncode == 0:  # it was told to stop: the run is over for it
                return
            lived = now - slot.started
            slot.quick_deaths = 1 if lived >= self.policy.healthy_s else slot.quick_deaths + 1
            wait = self.policy.delay(slot.quick_deaths)
            slot.due = now + wait
            self.say(
                f"worker {slot.spec.name} (pid {p.pid}) died with exit code {p.returncode} "
                f"after {lived:.1f} s; restarting in {wait:.1f} s"
            )
        if slot.due and now >= slot.due:
            with self._lock:
                self._spawn(slot)
                self.restarts += 1

    def _loop(self) -> None:
        try:
            with self._lock:
                for slot in self._slots:
                    self._spawn(slot)
            while not self._stopping.wait(0.1):
                now = time.monotonic()
                for slot in self._slots:
                    try:
                        self._check(slot, now)
                    except Exception as e:  # e.g. fork failed: count, say, retry later
                        self.errors += 1
                        slot.due = now + self.policy.max_s
                        self.say(f"supervisor: restarting worker {slot.spec.name} failed: {e!r}")
        finally:
            self._shutdown()

    def _shutdown(self) -> None:
        procs = [s.proc for s in self._slots if s.proc is not None]
        deadline = time.monotonic() + self._grace
        for p in procs:
            try:
                p.wait(timeout=max(deadline - time.monotonic(), 0.0))
            except subprocess.TimeoutExpired:
                p.terminate()
        for p in procs:
            try:
                p.wait(timeout=5)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(timeout=5)
        for s in self._slots:
            s.log.close()


def launch(cfg: LaunchConfig) -> TrainResult:
    """Start the learner and the supervised workers; train; stop the workers; the result.

    Call from the main thread (signal handlers). ``result.interrupted`` tells a run
    that SIGTERM or Ctrl-C ended early.
    """
    if cfg.workers < 1:
        raise ValueError(f"workers must be >= 1, got {cfg.workers}")
    endpoint = f"tcp/127.0.0.1:{cfg.port or free_port()}"
    lcfg = replace(cfg.learner, transport=TransportConfig(mode="router", listen=(endpoint,)))
    out = Path(lcfg.train.out)
    out.mkdir(parents=True, exist_ok=True)
    workers = [
        WorkerSpec(
            f"w{i}",
            worker_command(endpoint, lcfg.run, f"w{i}", worker_seed(lcfg.train.seed, i)),
            out / f"worker-{i}.log",
        )
        for i in range(cfg.workers)
    ]
    learner = Learner(lcfg)
    supervisor = WorkerSupervisor(workers, cfg.restart)
    grace = 0.0  # on failure the workers are stopped at once
    with stop_on_signals(learner):  # also while the workers are stopped
        try:
            learner.report(supervisor.counters)
            supervisor.start()
            result = learner.run()
            grace = STOP_GRACE_S
            return result
        finally:
            try:
                deadline = time.monotonic() + grace
                while supervisor.running() and time.monotonic() < deadline:
                    learner.publish_control(stop=True)
                    time.sleep(STOP_REPEAT_S)
                supervisor.stop(0.0)
            finally:
                learner.close()
