"""The Zenoh actor-learner: rate limiter, resumable state, the receive path, embedded training."""

from __future__ import annotations

import json
import subprocess
import sys
import threading
import time
from dataclasses import replace
from pathlib import Path

import msgpack
import numpy as np
import pytest
import torch
import zenoh

from shared.learning.configs import DQNConfig
from shared.learning.replay import Transitions
from shared.net import free_port
from shared.transport import Keys, TransportConfig, open_session
from shared.wire import TransitionsMeta, encode_transitions
from workers.config import TrainConfig
from workers.learner import Learner, LearnerConfig
from workers.rate_limit import RateLimitConfig, RateLimiter

DEICTIC = str(Path(sys.executable).parent / "deictic")


def test_rate_limiter_holds_samples_per_insert_within_the_buffer() -> None:
    lim = RateLimiter(RateLimitConfig(samples_per_insert=2.0, min_inserts=5, error_buffer=10), 4)
    assert not lim.can_sample()  # fewer than min_inserts
    lim.inserted(5)
    assert lim.can_sample()  # diff = 0
    lim.sampled(4)
    assert lim.can_sample()  # diff = -4; one more batch reaches -8 >= -10
    lim.sampled(4)
    assert not lim.can_sample() and not lim.await_sample(0.01)  # -12 would pass -10
    lim.inserted(9)  # diff = 18 - 8 = 10
    assert lim.can_insert()
    lim.inserted(1)  # diff = 12 > 10: actors wait
    assert not lim.can_insert() and not lim.await_insert(0.01)
    done = threading.Event()

    def insert() -> None:
        lim.await_insert(5.0)
        done.set()

    threading.Thread(target=insert).start()
    time.sleep(0.05)
    assert not done.is_set()
    lim.sampled(4)  # the learner catches up: the waiting insert goes ahead
    assert done.wait(2.0)
    lim.close()
    assert not lim.await_sample(1.0)


def small_train(out: Path, **over: object) -> TrainConfig:
    base = TrainConfig(
        task="grid-disk-3",
        episodes=1000,
        out=out,
        progress=False,
        eval_every=0,
        eval_episodes=5,
        dqn=DQNConfig(prioritized=True, learning_starts=10),
        resume=True,
    )
    return replace(base, **over)  # type: ignore[arg-type]


def learner(out: Path, port: int) -> Learner:
    transport = TransportConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",))
    cfg = LearnerConfig(small_train(out), transport, run="t", tensorboard=False)
    return Learner(cfg)


def message(seq: int, t: Transitions, epsilon: float = 1.0, episode_return: float = 0.0) -> bytes:
    """Worker w9's episode ``seq`` of transitions ``t`` (success when it returned 1)."""
    steps = len(t)
    meta = TransitionsMeta(
        worker_id="w9",
        incarnation=1,
        seq=seq,
        weights_version=0,
        epsilon=epsilon,
        episode_return=episode_return,
        success=episode_return >= 1.0,
        steps=steps,
    )
    return encode_transitions(meta, t, np.ones(steps, np.float32))


def episode_msg(seq: int, image_side: int = 9, steps: int = 2) -> bytes:
    z = np.zeros((steps, image_side, image_side), np.float32)
    zero = np.zeros(steps, np.float32)
    return message(
        seq, Transitions(z, zero, None, np.zeros(steps, np.int64), zero, z, zero, None, zero)
    )


def worker_publisher(port: int) -> tuple[zenoh.Session, zenoh.Publisher]:
    """A client session on the learner's router and a reliable, blocking publisher on
    worker w9's transitions key, as a worker declares it."""
    client = open_session(TransportConfig(connect=(f"tcp/127.0.0.1:{port}",)))
    pub = client.declare_publisher(
        Keys("t").transitions("w9"),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    return client, pub


def test_receive_path_drops_and_counts_bad_messages(tmp_path: Path) -> None:
    port = free_port()
    lrn = learner(tmp_path, port)
    settings = json.loads((tmp_path / "settings.json").read_text())
    assert settings["flywheel"]["cell_fraction"] == lrn.cfg.flywheel.cell_fraction
    try:
        side = lrn.core.spec.heightmap.shape[0]
        client, pub = worker_publisher(port)
        time.sleep(0.5)
        good = [episode_msg(i, side) for i in range(3)]
        future = msgpack.unpackb(good[0], raw=False)
        future["v"] = 99
        for raw in [
            *good,
            good[1],  # duplicate
            b"\x93\x01\x02",  # msgpack, not an envelope
            good[2][:-7],  # truncated
            msgpack.packb(future, use_bin_type=True),
            episode_msg(5, side + 1),  # wrong heightmap shape
        ]:
            pub.put(raw)
        deadline = time.monotonic() + 10
        while lrn.stats["received"] < 8 and time.monotonic() < deadline:
            time.sleep(0.05)
        s = lrn.stats
        assert (s["received"], s["accepted"], s["duplicates"], s["unknown_version"]) == (8, 3, 1, 1)
        assert s["malformed"] == 3
        assert lrn.episodes == 3 and len(lrn.core.replay) == 6
        client.close()
    finally:
        lrn.close()


def test_checkpoint_resumes_weights_optimizer_and_counters(tmp_path: Path) -> None:
    port = free_port()
    lrn = learner(tmp_path, port)
    try:
        side = lrn.core.spec.heightmap.shape[0]
        for i in range(20):
            assert lrn.handle(episode_msg(i, side, steps=5))
        for _ in range(30):
            lrn.update()
        lrn.checkpoint()
        online = {k: v.clone() for k, v in lrn.core.dqn.online.state_dict().items()}
        adam = lrn.core.dqn.optimizer.state_dict()["state"]
        counters = (lrn.core.dqn.updates, lrn.episodes, lrn.core.env_steps)
        version = lrn.weights_version
        replay = lrn.core.replay.state_dict()
        assert lrn.handle(episode_msg(20, side, steps=5))  # after the checkpoint: lost below
    finally:
        lrn.close()
    again = learner(tmp_path, free_port())
    try:
        assert again.resumed
        assert (again.core.dqn.updates, again.episodes, again.core.env_steps) == counters
        assert again.weights_version == version
        for k, v in again.core.dqn.online.state_dict().items():
            torch.testing.assert_close(v, online[k])
        got = again.core.dqn.optimizer.state_dict()["state"]
        assert got.keys() == adam.keys()
        for pid in adam:
            torch.testing.assert_close(got[pid]["exp_avg_sq"], adam[pid]["exp_avg_sq"])
            torch.testing.assert_close(got[pid]["step"], adam[pid]["step"])
        # Replay came back with the checkpoint: every row and its PER priority.
        assert again.replay_restored == len(again.core.replay) == 100
        restored = again.core.replay.state_dict()
        assert restored.keys() == replay.keys()
        for k, v in replay.items():
            np.testing.assert_array_equal(restored[k], v)
        again.core.replay.sample(10, np.random.default_rng(0))
        # A worker resends what it has no ack for: the restored replay's episodes are
        # duplicates, the one taken after the checkpoint (lost with it) is taken again.
        assert not again.handle(episode_msg(19, side, steps=5))
        assert again.stats["duplicates"] == 1
        assert again.handle(episode_msg(20, side, steps=5))
    finally:
        again.close()
    # The episode log goes on from the checkpoint: episode 21 again, once.
    episodes = [r.split(",")[0] for r in (tmp_path / "metrics.csv").read_text().splitlines()]
    assert episodes == ["episode", *map(str, range(1, 22))]


def varied_msg(seq: int, side: int, steps: int = 3) -> bytes:
    """An episode of worker w9 whose heightmaps, actions and rewards depend on ``seq``."""
    rng = np.random.default_rng(seq)
    img = rng.random((steps, side, side), dtype=np.float32) * 0.05
    nxt = rng.random((steps, side, side), dtype=np.float32) * 0.05
    act = rng.integers(0, 9, steps)
    r = (rng.random(steps) < 0.3).astype(np.float32)
    zero = np.zeros(steps, np.float32)
    t = Transitions(img, zero, None, act, r, nxt, zero, None, zero)
    return message(seq, t, epsilon=0.5, episode_return=float(seq % 3 == 0))


def test_a_killed_and_resumed_learner_writes_the_metrics_of_an_unbroken_one(
    tmp_path: Path,
) -> None:
    """The one resume format, through the learner: 40 episodes with two updates after
    each, unbroken, against the same killed after a checkpoint at 20 (two more episodes
    taken after it and lost) and resumed with the workers' resends."""

    def feed(lrn: Learner, seqs: range) -> None:
        side = lrn.core.spec.heightmap.shape[0]
        for i in seqs:
            assert lrn.handle(varied_msg(i, side))
            for _ in range(2):
                lrn.update()

    whole = learner(tmp_path / "whole", free_port())
    try:
        feed(whole, range(40))
    finally:
        whole.close()
    parts = learner(tmp_path / "parts", free_port())
    try:
        feed(parts, range(20))
        parts.checkpoint(wait=True)
        feed(parts, range(20, 22))  # lost with the kill
    finally:
        parts.close()
    again = learner(tmp_path / "parts", free_port())
    try:
        assert again.resumed and again.episodes == 20
        feed(again, range(20, 40))  # the resends
    finally:
        again.close()
    metrics = (tmp_path / "whole" / "metrics.csv").read_text()
    assert len(metrics.splitlines()) == 41
    assert (tmp_path / "parts" / "metrics.csv").read_text() == metrics


def test_replay_state_round_trips_a_wrapped_ring_into_any_capacity() -> None:
    from shared.learning.prioritized import PrioritizedReplay

    def rows(n: int, start: int) -> Transitions:
        img = np.repeat(np.arange(start, start + n, dtype=np.float32), 4).reshape(n, 2, 2)
        v = np.arange(start, start + n, dtype=np.float32)
        return Transitions(img, v, None, v.astype(np.int64), v, img, v, None, v * 0)

    full = PrioritizedReplay(5, (2, 2), None)
    full.add(rows(7, 0), np.arange(7, dtype=np.float32))  # wraps: holds rows 2..6
    state = full.state_dict()
    np.testing.assert_array_equal(state["action"], [2, 3, 4, 5, 6])  # oldest first
    small = PrioritizedReplay(3, (2, 2), None)
    small.load_state_dict(state)  # keeps the newest three
    np.testing.assert_array_equal(small.state_dict()["action"], [4, 5, 6])
    np.testing.assert_allclose(small.state_dict()["priority"], state["priority"][-3:])
    assert small._tree.total == pytest.approx(state["priority"][-3:].sum())
    newest = full.state_dict(max_rows=2)
    np.testing.assert_array_equal(newest["action"], [5, 6])
    with pytest.raises(ValueError):
        PrioritizedReplay(3, (4, 4), None).load_state_dict(state)


def test_an_exception_while_ingesting_is_logged_counted_and_survived(tmp_path: Path) -> None:
    port = free_port()
    lrn = learner(tmp_path, port)
    try:
        side = lrn.core.spec.heightmap.shape[0]
        real = lrn._insert
        calls = []

        def flaky(msg: object) -> None:
            calls.append(msg)
            if len(calls) == 1:
                raise RuntimeError("boom")
            real(msg)  # type: ignore[arg-type]

        lrn._insert = flaky  # type: ignore[method-assign]
        client, pub = worker_publisher(port)
        time.sleep(0.5)
        for i in range(3):
            pub.put(episode_msg(i, side))
        deadline = time.monotonic() + 10
        while lrn.stats["accepted"] < 2 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert lrn.stats["ingest_errors"] == 1 and lrn.stats["accepted"] == 2
        assert all(t.is_alive() for t in lrn._ingests)
        client.close()
    finally:
        lrn.close()


@pytest.mark.timeout(240)
@pytest.mark.slow
def test_embedded_train_with_two_workers_learns_grid_disk(tmp_path: Path) -> None:
    out = tmp_path / "run"
    p = subprocess.run(
        [
            DEICTIC,
            "train",
            "--task",
            "grid-disk-5",
            "--workers",
            "2",
            # 600, not 300: at 300 the greedy policy still fails one scene in ten on some
            # schedules of the two workers (0.88-0.90 in 2 of 6 runs); at 600, 1.00 in 5 of 5.
            "--episodes",
            "600",
            "--eval-every",
            "100",
            "--out",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=220,
    )
    assert p.returncode == 0, p.stderr[-2000:]
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["success_rate"] >= 0.9, summary
    for shown in ("stage=", "success=", "upd/s=", "env/s="):
        assert shown in p.stderr
    for name in ("checkpoint.safetensors", "state.safetensors", "learner.csv", "eval.csv"):
        assert (out / name).is_file()
    assert list((out / "tb").glob("events.out.tfevents.*"))
    for i in range(2):
        done = json.loads((out / f"worker-{i}.log").read_text().strip().splitlines()[-1])
        assert done["worker"] == f"w{i}" and done["episodes"] > 0
    p = subprocess.run(
        # The shipped policy: the best on validation episodes, scored on the test stream.
        [DEICTIC, "eval", "--checkpoint", str(out / "best.safetensors"), "--episodes", "50"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert p.returncode == 0 and json.loads(p.stdout)["success_rate"] >= 0.9


@pytest.mark.slow
def test_embedded_curriculum_advances_on_the_workers_greedy_episodes(tmp_path: Path) -> None:
    """Block-align stage 1 -> 2 through Zenoh: workers play every 4th episode greedily and
    only those fill the curriculum's window."""
    import csv

    out = tmp_path / "run"
    cmd = [DEICTIC, "train", "--task", "block-align", "--curriculum", "--last-stage", "2"]
    cmd += ["--stage-window", "10", "--stage-threshold", "0.8", "--dense", "--hand-mask"]
    cmd += ["--min-patch-height", "0.01", "--prioritized", "--eps-start", "0.5"]
    cmd += ["--workers", "2", "--episodes", "240", "--eval-every", "0", "--eval-episodes", "10"]
    p = subprocess.run([*cmd, "--out", str(out)], capture_output=True, text=True, timeout=300)
    assert p.returncode == 0, p.stderr[-2000:]
    with open(out / "stages.csv", newline="") as f:
        switches = list(csv.DictReader(f))
    assert [(s["from_stage"], s["to_stage"]) for s in switches] == [("1", "2")]
    with open(out / "metrics.csv", newline="") as f:
        eps = [float(r["epsilon"]) for r in csv.DictReader(f)]
    greedy = sum(e == 0.0 for e in eps) / len(eps)
    assert 0.15 <= greedy <= 0.35, greedy  # every 4th episode of each worker
    assert json.loads(p.stdout.strip().splitlines()[-1])["success_rate"] >= 0.8
