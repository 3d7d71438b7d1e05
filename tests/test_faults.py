"""Faults with real processes: kill -9 a worker, kill -9 the learner, restart the router.

One scenario, in order, on grid-disk-3: a stand-alone router process, a learner
and two workers as ``deictic`` processes connected to it, and this test's own
Zenoh client watching the run's keys (control and every worker's transitions).
"""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh

from shared.episode_writer import UNACKED_MAX
from shared.net import free_port, wait_for
from shared.procfs import resident_mb
from shared.transport import Keys, TransportConfig, open_session
from shared.wire import ControlMeta, TransitionsMeta, decode_control, decode_transitions
from workers.audit import AuditReport, Fault, audit, read_learner, read_ledgers
from workers.run_state import STATE_FILE, load_run_state

DEICTIC = str(Path(sys.executable).parent / "deictic")
RUN = "faults"
ROUTER = """
import sys, time
from shared.transport import TransportConfig, open_session
s = open_session(TransportConfig(mode="router", listen=(sys.argv[1],)))
print("router up", flush=True)
while True:
    time.sleep(1)
"""


@dataclass
class Watch:
    """What this test's own Zenoh session has seen of the run."""

    lock: threading.Lock = field(default_factory=threading.Lock)
    control: ControlMeta | None = None
    controls: int = 0
    episodes: list[TransitionsMeta] = field(default_factory=list)
    raw: dict[str, bytes] = field(default_factory=dict)

    def on_control(self, sample: object) -> None:
        c = decode_control(sample.payload.to_bytes())  # type: ignore[attr-defined]
        with self.lock:
            self.control, self.controls = c, self.controls + 1

    def on_transitions(self, sample: object) -> None:
        raw = sample.payload.to_bytes()  # type: ignore[attr-defined]
        m = decode_transitions(raw).meta
        with self.lock:
            self.episodes.append(m)
            self.raw[m.worker_id] = raw

    def since(self, n: int, worker: str) -> list[TransitionsMeta]:
        with self.lock:
            return [m for m in self.episodes[n:] if m.worker_id == worker]


def spawn(args: list[str], log: Path) -> subprocess.Popen[bytes]:
    with open(log, "ab") as f:
        return subprocess.Popen(args, stdout=f, stderr=subprocess.STDOUT)


def kill9(p: subprocess.Popen[bytes]) -> None:
    os.kill(p.pid, signal.SIGKILL)
    p.wait(timeout=10)


@pytest.mark.timeout(180)
@pytest.mark.slow
def test_worker_learner_and_router_faults(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    out = tmp_path / "run"
    router_cmd = [sys.executable, "-c", ROUTER, endpoint]
    learner_cmd = [
        DEICTIC, "learner", "--connect", endpoint, "--run", RUN, "--task", "grid-disk-3",
        "--episodes", "1000000", "--eval-every", "0", "--publish-every", "10",
        "--checkpoint-every", "50", "--resume", "--no-progress", "--no-tensorboard",
        "--out", str(out),
    ]  # fmt: skip

    def worker_cmd(wid: str) -> list[str]:
        ledger = str(tmp_path / f"{wid}.ledger.csv")
        return [
            DEICTIC,
            "worker",
            "--connect",
            endpoint,
            "--run",
            RUN,
            "--id",
            wid,
            "--ledger",
            ledger,
        ]

    faults: list[Fault] = []  # what may take an episode in flight with it

    procs: list[subprocess.Popen[bytes]] = []
    watch = Watch()
    keys = Keys(RUN)
    me: zenoh.Session | None = None
    subs: list[zenoh.Subscriber[None]] = []
    try:
        router = spawn(router_cmd, tmp_path / "router.log")
        procs.append(router)
        time.sleep(0.5)
        learner = spawn(learner_cmd, tmp_path / "learner.log")
        workers = {w: spawn(worker_cmd(w), tmp_path / f"{w}.log") for w in ("wa", "wb")}
        procs += [learner, *workers.values()]
        me = open_session(TransportConfig(connect=(endpoint,)))
        subs = [  # kept referenced for the whole test
            me.declare_subscriber(keys.control, watch.on_control),
            me.declare_subscriber(keys.all_transitions, watch.on_transitions),
        ]

        def updates() -> int:
            return -1 if watch.control is None else watch.control.updates

        wait_for("both workers delivering", lambda: watch.since(0, "wa") and watch.since(0, "wb"))
        wait_for("training", lambda: updates() > 100, 60)

        # 1. kill -9 a worker mid-episode: the learner trains on; the restarted one rejoins.
        faults.append(Fault(time.time(), "wa", "kill -9 wa"))
        kill9(workers["wa"])
        u = updates()
        wait_for("updates without wa", lambda: updates() > u + 50)
        assert watch.control is not None
        version = watch.control.weights_version
        n = len(watch.episodes)
        workers["wa"] = spawn(worker_cmd("wa"), tmp_path / "wa.log")
        procs.append(workers["wa"])
        wait_for("restarted wa delivering", lambda: watch.since(n, "wa"))
        fresh = watch.since(n, "wa")[0]
        assert fresh.incarnation != watch.since(0, "wa")[0].incarnation and fresh.seq == 0
        assert fresh.weights_version >= version  # current weights, not none

        # 2. kill -9 the learner: workers act on; the restart resumes its checkpoint.
        wait_for("a checkpoint", lambda: (out / STATE_FILE).is_file())
        faults.append(Fault(time.time(), None, "kill -9 learner"))
        kill9(learner)
        state = load_run_state(out, with_replay=False)
        core = state.section("core")
        saved_updates, saved_episodes = core["updates"], core["episodes"]
        saved_version = state.section("learner")["weights_version"]
        assert any(k.startswith("optim/q/") for k in state.tensors)
        with watch.lock:
            published = sum(m.steps for m in watch.episodes)
        # Without a learner the workers stop acting (an episode in hand waits for the next
        # learner) and idle at near-zero CPU instead of burning a core.
        time.sleep(3.0)  # control goes stale after 2 s
        n = len(watch.episodes)
        idle = cpu_share(workers["wb"].pid)
        assert len(watch.since(n, "wb")) == 0, "wb acted without a learner"
        assert idle < 0.05, f"wb used {100 * idle:.1f} % of a core without a learner"
        learner = spawn(learner_cmd, tmp_path / "learner.log")
        procs.append(learner)
        dead = watch.control.learner_id if watch.control else ""
        wait_for(
            "the resumed learner",
            lambda: (
                watch.control is not None
                and watch.control.learner_id != dead  # not the dead one's last word
                and watch.control.weights_version > saved_version
            ),
            60,
        )
        assert watch.control is not None and watch.control.updates >= saved_updates
        assert watch.control.episodes >= saved_episodes
        # Replay came back with the checkpoint: only what arrived after it is lost.
        restored = re.findall(r"restored (\d+) transitions", (tmp_path / "learner.log").read_text())
        assert restored, "the resumed learner did not restore replay"
        lost = published - int(restored[-1])
        print(f"kill -9 of the learner: {published} transitions published, "
              f"{restored[-1]} restored, {lost} lost")  # fmt: skip
        assert 0 <= lost <= 1000
        n = len(watch.episodes)
        wait_for(
            "wb on new weights",
            lambda: any(m.weights_version > saved_version for m in watch.since(n, "wb")),
        )

        # 3. restart the router: every session reconnects by itself.
        wa_seq = watch.since(0, "wa")[-1].seq
        faults.append(Fault(time.time(), None, "kill -9 router"))
        kill9(router)
        time.sleep(1.0)
        router = spawn(router_cmd, tmp_path / "router.log")
        procs.append(router)
        n, c = len(watch.episodes), watch.controls
        wait_for("control after the router restart", lambda: watch.controls > c + 2)
        wait_for("wa after the router restart", lambda: watch.since(n, "wa"))
        assert watch.since(n, "wa")[-1].seq > wa_seq  # same process, same incarnation
        wait_for("wb after the router restart", lambda: watch.since(n, "wb"))
        u = updates()
        wait_for("training after the router restart", lambda: updates() > u + 20)

        # 4. a duplicated batch is dropped and counted.
        pub = me.declare_publisher(keys.transitions("wb"))
        pub.put(watch.raw["wb"])
        wait_for("the duplicate counted", lambda: _last_row(out).get("duplicates", "0") != "0", 10)

        # 5. the books balance: every episode a worker had published by now reaches a
        # learner (a resend covers the learner and router faults), except those the
        # killed worker had in flight, and none is accepted twice.
        until = time.time()

        def books() -> AuditReport:
            published = [p for p in read_ledgers(tmp_path.glob("w*.ledger.csv")) if p.time <= until]
            return audit(published, read_learner(out / "episodes.csv"), faults)

        try:
            wait_for("the learner's books to balance", lambda: books().lost == 0, 30)
        finally:
            print(f"faults: {faults}\naudit: {books()}")
        rep = books()
        assert rep.accepted_twice == 0, rep
        # Only the killed worker's unacknowledged episodes (past the credit window after a
        # credit timeout, so bounded by what a worker keeps for a resend).
        assert rep.lost_in_flight <= UNACKED_MAX, rep
        assert rep.outcomes.get("duplicates", 0) >= 1, rep  # the one this test sent again
        assert rep.received > 50, rep

    finally:
        if me is not None:  # an open session left to interpreter exit can hang it
            for sub in subs:
                sub.undeclare()
            me.close()
        for p in procs:
            if p.poll() is None:
                p.kill()
                p.wait(timeout=10)


def cpu_share(pid: int, seconds: float = 3.0) -> float:
    """The share of one core ``pid`` used over the next ``seconds``."""

    def cpu() -> float:
        stat = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(stat[11]) + int(stat[12])) / os.sysconf("SC_CLK_TCK")

    c0, t0 = cpu(), time.monotonic()
    time.sleep(seconds)
    return (cpu() - c0) / (time.monotonic() - t0)


def _last_row(out: Path) -> dict[str, str]:
    lines = (out / "learner.csv").read_text().strip().splitlines()
    header = lines[0].split(",")
    return dict(zip(header, lines[-1].split(","), strict=True))


CHURNER = """
import os, sys, time
from shared.transport import TransportConfig, open_session
s = open_session(TransportConfig(connect=(sys.argv[1],)))
pub = s.declare_publisher("faults/churn/transitions/x")
blob = os.urandom(400_000)  # a large message: Zenoh fragments it
for _ in range(5):
    pub.put(blob)
    time.sleep(0.1)
print("sent", flush=True)
time.sleep(60)
"""


@pytest.mark.timeout(120)
@pytest.mark.slow
def test_a_router_keeps_no_memory_for_clients_that_come_and_go(tmp_path: Path) -> None:
    """With Zenoh's shared memory on, a router kept about 19 MB for every client
    session that had sent it large messages, killed or closed alike; a router whose
    workers restart grew without bound (benchmarks/router_memory.py)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = spawn([DEICTIC, "router", "--listen", endpoint], tmp_path / "router.log")
    got: list[int] = []
    watch = None
    try:
        time.sleep(1.0)
        watch = open_session(TransportConfig(connect=(endpoint,)))
        watch.declare_subscriber("faults/*/transitions/*", lambda s: got.append(1))
        sizes = []
        for i in range(6):
            p = subprocess.Popen(
                [sys.executable, "-c", CHURNER, endpoint], stdout=subprocess.PIPE, text=True
            )
            assert p.stdout is not None and p.stdout.readline().strip() == "sent"
            wait_for("the messages", lambda i=i: len(got) >= 5 * (i + 1))
            kill9(p)  # type: ignore[arg-type]
            time.sleep(0.5)
            rss = resident_mb(router.pid, digits=None)
            assert rss is not None, f"no VmRSS for {router.pid}"
            sizes.append(rss)
        # After the first client (the router's steady size), five more cost < 8 MB:
        # with shared memory on they cost about 95.
        assert sizes[-1] - sizes[0] < 8.0, sizes
    finally:
        if watch is not None:
            watch.close()
        router.kill()
        router.wait()
