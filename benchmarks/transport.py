"""Transitions/s from synthetic producers into the real learner receive path over Zenoh.

Each producer is its own process with a Zenoh client session, publishing
block-align-sized episodes (10 transitions, two 100 x 100 float32 heightmaps
each, actor priorities) on its transitions key as fast as the reliable,
blocking publisher lets it. The learner is the real :class:`Learner` (router on
loopback, bounded queue, ingest thread, decode, dedupe, prioritized replay
insert) with the rate limiter opened wide, so the figure is the transport and
receive path alone. Loss = sent - accepted; duplicates = what dedupe counted.

Baseline, same run: the learner's decode + insert of the same messages called
in-process without Zenoh. Also the learner's updates/s on that replay. Each
producer count runs with Zenoh's shared memory off (the project's transport)
and, with ``--shared-memory-too``, on in every session, for the ratio.

    .venv/bin/python benchmarks/transport.py --out runs/bench/transport
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from shared.learning.configs import DQNConfig
from shared.learning.replay import Transitions
from shared.net import free_port
from shared.tables import write_csv
from shared.transport import Keys, TransportConfig, open_session
from shared.wire import TransitionsMeta, encode_transitions
from workers.config import TrainConfig
from workers.learner import Learner, LearnerConfig
from workers.rate_limit import RateLimitConfig

RUN = "bench"
STEPS = 10
SIDE = 100
"""block-align's heightmap side (100 x 100 at 3 mm)."""


def episode(worker: str, incarnation: int, seq: int, rng: np.random.Generator) -> bytes:
    image = rng.random((STEPS, SIDE, SIDE), dtype=np.float32) * 0.05
    meta = TransitionsMeta(
        worker_id=worker,
        incarnation=incarnation,
        seq=seq,
        stage=1,
        weights_version=0,
        epsilon=1.0,
        episode_return=0.0,
        success=False,
        steps=STEPS,
    )
    transitions = Transitions(
        image=image,
        hand=np.zeros(STEPS, np.float32),
        held=None,
        action=rng.integers(0, 100, STEPS),
        reward=np.zeros(STEPS, np.float32),
        next_image=np.roll(image, 1, axis=0),
        next_hand=np.zeros(STEPS, np.float32),
        next_held=None,
        terminated=np.zeros(STEPS, np.float32),
    )
    return encode_transitions(meta, transitions, rng.random(STEPS, dtype=np.float32))


def produce(endpoint: str, worker: str, episodes: int, shm: bool) -> None:
    """A producer process: publish ``episodes`` pre-encoded episodes as fast as allowed."""
    rng = np.random.default_rng(abs(hash(worker)) % 2**32)
    pool = [episode(worker, 1, 0, rng) for _ in range(8)]
    session = open_session(TransportConfig(connect=(endpoint,), shared_memory=shm))
    pub = session.declare_publisher(
        Keys(RUN).transitions(worker),
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
    )
    time.sleep(1.0)  # let the subscription propagate
    print("go", flush=True)
    for seq in range(episodes):
        # Re-stamp the sequence number only: the arrays are reused.
        raw = pool[seq % len(pool)]
        pub.put(_restamp(raw, seq))
    print("done", flush=True)
    time.sleep(2.0)
    session.close()


def _restamp(raw: bytes, seq: int) -> bytes:
    import msgpack

    env = msgpack.unpackb(raw, raw=False)
    env["meta"]["seq"] = seq
    return msgpack.packb(env, use_bin_type=True)


def make_learner(port: int, out: Path, shm: bool = False) -> Learner:
    train = TrainConfig(
        task="block-align",
        task_options={"stage": 1},
        episodes=10**9,  # never "late": the benchmark decides when to stop
        out=out,
        progress=False,
        eval_every=0,
        dqn=DQNConfig(prioritized=True, buffer_size=4000),
    )
    wide = RateLimitConfig(samples_per_insert=1.0, min_inserts=10, error_buffer=1e12)
    transport = TransportConfig(mode="router", listen=(f"tcp/127.0.0.1:{port}",), shared_memory=shm)
    return Learner(LearnerConfig(train, transport, run=RUN, rate=wide, tensorboard=False))


def baseline(out: Path, n: int) -> tuple[float, float]:
    """In-process decode + insert transitions/s, and learner updates/s on that replay."""
    lrn = make_learner(free_port(), out / "baseline")
    try:
        rng = np.random.default_rng(0)
        msgs = [episode("base", 1, i, rng) for i in range(n)]
        t0 = time.perf_counter()
        for raw in msgs:
            assert lrn.handle(raw)
        insert_rate = n * STEPS / (time.perf_counter() - t0)
        t0 = time.perf_counter()
        updates = 30
        for _ in range(updates):
            lrn.update()
        return insert_rate, updates / (time.perf_counter() - t0)
    finally:
        lrn.close()


def over_zenoh(out: Path, producers: int, episodes: int, shm: bool) -> dict[str, float]:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    lrn = make_learner(port, out / f"zenoh-{producers}{'-shm' if shm else ''}", shm)
    procs = []
    try:
        for i in range(producers):
            cmd = [sys.executable, __file__, "--produce", endpoint, f"p{i}", str(episodes)]
            cmd += ["--shm"] if shm else []
            procs.append(subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True))
        t0 = 0.0
        for i, p in enumerate(procs):
            assert p.stdout is not None and p.stdout.readline().strip() == "go"
            if i == 0:  # the clock starts with the first producer, a conservative window
                t0 = time.perf_counter()
        total = producers * episodes
        deadline = t0 + 120
        counts = lrn.stats
        while counts["accepted"] + counts["duplicates"] < total and time.perf_counter() < deadline:
            time.sleep(0.01)
        wall = time.perf_counter() - t0
        time.sleep(0.5)  # anything more (duplicates) would arrive now
        s = lrn.stats
        return {
            "producers": producers,
            "shared_memory": shm,
            "sent_transitions": total * STEPS,
            "delivered_transitions": s["accepted"] * STEPS,
            "lost": (total - s["accepted"]) * STEPS,
            "duplicated": s["duplicates"] * STEPS,
            "malformed": s["malformed"],
            "wall_s": round(wall, 3),
            "transitions_per_s": round(s["accepted"] * STEPS / wall, 1),
            "mb_per_s": round(s["accepted"] * STEPS * 2 * SIDE * SIDE * 4 / wall / 1e6, 1),
        }
    finally:
        for p in procs:
            p.wait(timeout=30)
        lrn.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/bench/transport"))
    ap.add_argument("--episodes", type=int, default=600, help="episodes per producer")
    ap.add_argument("--producers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument(
        "--shared-memory-too", action="store_true", help="also each count with shared memory on"
    )
    ap.add_argument("--produce", nargs=3, metavar=("ENDPOINT", "ID", "N"), help=argparse.SUPPRESS)
    ap.add_argument("--shm", action="store_true", help=argparse.SUPPRESS)
    a = ap.parse_args()
    if a.produce:
        produce(a.produce[0], a.produce[1], int(a.produce[2]), a.shm)
        return
    a.out.mkdir(parents=True, exist_ok=True)
    insert_rate, updates_per_s = baseline(a.out, 200)
    print(f"baseline in-process decode+insert: {insert_rate:.0f} transitions/s", file=sys.stderr)
    rows = []
    for n in a.producers:
        for shm in (False, True) if a.shared_memory_too else (False,):
            r = over_zenoh(a.out, n, a.episodes, shm)
            r["ratio_to_baseline"] = round(r["transitions_per_s"] / insert_rate, 3)
            rows.append(r)
            print(json.dumps(r), file=sys.stderr)
    write_csv(a.out / "transport.csv", rows)
    plain = [r for r in rows if not r["shared_memory"]]
    shm_rows = {r["producers"]: r for r in rows if r["shared_memory"]}
    best = max(plain, key=lambda r: r["transitions_per_s"])
    headline = {
        "baseline_insert_transitions_per_s": round(insert_rate, 1),
        "learner_updates_per_s": round(updates_per_s, 2),
        "heightmap": [SIDE, SIDE],
        **{f"transitions_per_s_{r['producers']}p": r["transitions_per_s"] for r in plain},
        **{
            f"shm_off_over_on_{n}p": round(
                next(r for r in plain if r["producers"] == n)["transitions_per_s"]
                / r["transitions_per_s"],
                3,
            )
            for n, r in shm_rows.items()
        },
        "best_transitions_per_s": best["transitions_per_s"],
        "lost": sum(int(r["lost"]) for r in rows),
        "duplicated": sum(int(r["duplicated"]) for r in rows),
    }
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
