"""Supervision with real processes: the embedded launcher restarts a killed worker, stops
cleanly on SIGTERM (exit 130, checkpoint, no child left), and a worker without a learner
idles instead of burning a core."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from shared.net import free_port, wait_for

DEICTIC = str(Path(sys.executable).parent / "deictic")
STARTED = re.compile(r"worker (w\d) started \(pid (\d+)\)")


class Lines:
    """A process's stderr, read line by line in the background (tqdm's \\r counts as one)."""

    def __init__(self, stream: object) -> None:
        self.lines: list[tuple[float, str]] = []
        self._lock = threading.Lock()
        threading.Thread(target=self._read, args=(stream,), daemon=True).start()

    def _read(self, stream: object) -> None:
        for raw in iter(stream.readline, b""):  # type: ignore[attr-defined]
            for part in raw.decode(errors="replace").replace("\r", "\n").splitlines():
                with self._lock:
                    self.lines.append((time.monotonic(), part))

    def matches(self, pattern: re.Pattern[str]) -> list[tuple[float, re.Match[str]]]:
        with self._lock:
            found = [(t, pattern.search(s)) for t, s in self.lines]
        return [(t, m) for t, m in found if m is not None]

    def text(self) -> str:
        with self._lock:
            return "\n".join(s for _, s in self.lines)


def alive(pid: int) -> bool:
    """Whether ``pid`` is a live process (a zombie counts as gone)."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return False
    return stat.rsplit(")", 1)[1].split()[0] != "Z"


def cpu_seconds(pid: int) -> float:
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def last_row(out: Path) -> dict[str, str]:
    """The newest status row of ``learner.csv`` ({} before the first)."""
    path = out / "learner.csv"
    lines = path.read_text().strip().splitlines() if path.is_file() else []
    if len(lines) < 2:
        return {}
    return dict(zip(lines[0].split(","), lines[-1].split(","), strict=True))


@pytest.mark.timeout(150)
@pytest.mark.slow
def test_embedded_run_restarts_a_killed_worker_and_stops_cleanly_on_sigterm(
    tmp_path: Path,
) -> None:
    out = tmp_path / "run"
    cmd = [DEICTIC, "train", "--task", "grid-disk-3", "--workers", "2", "--episodes", "1000000"]
    cmd += ["--eval-every", "0", "--eval-episodes", "3", "--checkpoint-every", "100000"]
    cmd += ["--port", str(free_port()), "--out", str(out)]
    p = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE)
    err = Lines(p.stderr)
    try:
        wait_for("both workers started", lambda: len(err.matches(STARTED)) >= 2, 60)
        wait_for(
            "episodes from the workers",
            lambda: int(last_row(out).get("episodes", 0)) > 10,
            60,
        )
        first = {m[1]: int(m[2]) for _, m in err.matches(STARTED)}
        os.kill(first["w0"], signal.SIGKILL)
        killed_at = time.monotonic()
        again = re.compile(rf"worker w0 started \(pid (?!{first['w0']}\b)(\d+)\)")
        wait_for("w0 restarted", lambda: err.matches(again), 10)
        restart_s = err.matches(again)[0][0] - killed_at
        assert "worker w0 (pid" in err.text() and "died with exit code -9" in err.text()
        wait_for("the restart counted", lambda: last_row(out).get("worker_restarts") == "1", 10)
        wait_for("two workers alive", lambda: last_row(out).get("workers_alive") == "2", 30)
        print(f"restart latency of a kill -9'd worker: {restart_s:.2f} s")
        pids = [int(m[2]) for _, m in err.matches(STARTED)]
        assert len(pids) == 3

        t0 = time.monotonic()
        p.send_signal(signal.SIGTERM)
        stdout, _ = p.communicate(timeout=60)
        print(f"SIGTERM to exit: {time.monotonic() - t0:.1f} s")
        assert p.returncode == 130, err.text()[-2000:]
        summary = stdout.decode().strip().splitlines()[-1]
        assert '"interrupted": true' in summary
        assert (out / "checkpoint.safetensors").is_file()
        assert (out / "state.safetensors").is_file()
        assert (out / "state_replay.npz").is_file()
        assert not [pid for pid in pids if alive(pid)], "a worker outlived its launcher"
    finally:
        if p.poll() is None:
            p.kill()
            p.wait(timeout=10)


ROUTER = """
import sys, time
from shared.transport import TransportConfig, open_session
s = open_session(TransportConfig(mode="router", listen=(sys.argv[1],)))
print("router up", flush=True)
while True:
    time.sleep(1)
"""


def cpu_share(pid: int, seconds: float = 3.0) -> float:
    c0, t0 = cpu_seconds(pid), time.monotonic()
    time.sleep(seconds)
    return (cpu_seconds(pid) - c0) / (time.monotonic() - t0)


@pytest.mark.timeout(90)
@pytest.mark.slow
def test_a_worker_without_a_learner_idles(tmp_path: Path) -> None:
    """No learner behind the router, then no router either: under 5 % of a core."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with open(tmp_path / "router.log", "wb") as log:
        router = subprocess.Popen([sys.executable, "-c", ROUTER, endpoint], stdout=log)
    cmd = [DEICTIC, "worker", "--connect", endpoint, "--id", "lonely"]
    p = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    err = Lines(p.stderr)
    try:
        waiting = re.compile("waiting for the learner")
        wait_for("the worker waiting", lambda: err.matches(waiting), 60)
        time.sleep(0.5)  # let start-up settle
        no_learner = cpu_share(p.pid)
        router.kill()
        router.wait(timeout=10)
        time.sleep(0.5)
        no_router = cpu_share(p.pid)
        print(f"worker CPU: no learner {100 * no_learner:.1f} %, no router {100 * no_router:.1f} %")
        assert no_learner < 0.05 and no_router < 0.05
        assert p.poll() is None  # still waiting, not crashed
    finally:
        for proc in (p, router):
            if proc.poll() is None:
                proc.kill()
                proc.wait(timeout=10)
