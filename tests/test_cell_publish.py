"""The cell as an actor: publish, spool and drain, with the learner killed once mid-run.

A real ``deictic learner`` (fine-tuning the shipped cube-in-mug policy) and the robot
client's :class:`CellPublisher` on real Zenoh over loopback; the episodes are the
oracle's on the simulated task, published exactly as the client publishes its own.
"""

from __future__ import annotations

import csv
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from robot_client.publish import CellPublisher, PublishConfig
from shared.abstraction import HistoryTracker
from shared.episode import run_episode
from shared.learning.action_selection import OraclePolicy
from shared.learning.checkpoint import read_checkpoint
from shared.net import free_port
from shared.shipped_policies import shipped_policy
from shared.spool import Spool
from shared.tasks import make_task

DEICTIC = str(Path(sys.executable).with_name("deictic"))
TASK = "cube-in-mug"


def _learner(out: Path, port: int, resume: bool = False) -> subprocess.Popen[bytes]:
    cmd = [DEICTIC, "learner", "--task", TASK, "--init-from", TASK]
    cmd += ["--listen", f"tcp/127.0.0.1:{port}", "--out", str(out), "--episodes", "100000"]
    cmd += ["--learning-starts", "1000000", "--no-progress", "--no-tensorboard"]
    cmd += ["--threads", "1", *(["--resume"] if resume else [])]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)


def _until(what: str, cond: Callable[[], Any], timeout: float = 90.0) -> None:
    end = time.monotonic() + timeout
    while not cond():
        if time.monotonic() > end:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.1)


def _rows(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_cell_episodes_survive_a_dead_learner_and_are_accepted_once(tmp_path: Path) -> None:
    _, meta = read_checkpoint(shipped_policy(TASK))
    task = make_task(TASK, **meta.task_options)
    oracle = OraclePolicy(task, task.lattice)
    port = free_port()
    spool, out = tmp_path / "spool", tmp_path / "learner"
    cfg = PublishConfig(connect=(f"tcp/127.0.0.1:{port}",), spool=spool, drain_timeout_s=60)
    pub = CellPublisher(cfg, meta.k, meta.crop_size)
    seed = iter(range(9000, 10000))

    def play(n: int) -> None:
        for _ in range(n):
            tracker = HistoryTracker(meta.k, meta.crop_size)
            run_episode(task, oracle, tracker, [pub], seed=next(seed))

    learner: subprocess.Popen[bytes] | None = None
    try:
        play(3)  # no learner yet: spooled, not lost
        assert pub.pending() == 3 and len(Spool(spool, "cell")) == 3
        learner = _learner(out, port)
        _until("the learner to take the spooled episodes", lambda: pub.pending() == 0)
        play(3)
        _until("the next three", lambda: pub.pending() == 0)
        learner.send_signal(signal.SIGKILL)
        learner.wait(timeout=30)
        play(3)  # while the learner is dead
        assert pub.pending() == 3
        learner = _learner(out, port, resume=True)
        _until("the restarted learner to take the rest", lambda: pub.pending() == 0)
        assert pub.close() == {"submitted": 9, "unacknowledged": 0}
        stored = {(r["incarnation"], r["seq"]) for r in _rows(out / "cells.csv")}
        published = {(r["incarnation"], r["seq"]) for r in _rows(spool / "ledger.csv")}
        assert len(_rows(out / "cells.csv")) == 9 == len(stored)  # none accepted twice
        assert stored == published
        assert len(list((out / "cell").glob("*.msg"))) == 9
        assert len(Spool(spool, "cell")) == 0  # all acknowledged: the spool is empty
        # A client restarted on its spool goes on with the same identity.
        again = Spool(spool, "cell")
        assert str(again.incarnation) == next(iter(stored))[0] and again.reserve() == 9
    finally:
        task.close()
        if learner is not None and learner.poll() is None:
            learner.send_signal(signal.SIGTERM)
            try:
                learner.wait(timeout=60)
            except subprocess.TimeoutExpired:
                learner.kill()


@pytest.mark.slow
@pytest.mark.timeout(120)
def test_a_fresh_learner_refuses_an_out_holding_cell_episodes(tmp_path: Path) -> None:
    """Accepted cell episodes are never silently dropped by a run that starts afresh."""
    (tmp_path / "cell").mkdir()
    (tmp_path / "cell" / "00000000.msg").write_bytes(b"an accepted episode")
    res = subprocess.run(
        [DEICTIC, "learner", "--task", TASK, "--init-from", TASK, "--out", str(tmp_path)]
        + ["--listen", f"tcp/127.0.0.1:{free_port()}", "--no-progress", "--episodes", "5"],
        capture_output=True,
        text=True,
        timeout=100,
    )
    assert res.returncode == 2, res.stderr
    assert "holds 1 accepted cell episodes: --resume" in res.stderr
