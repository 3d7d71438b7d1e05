"""/v1/act latency and throughput of the policy server, then a hot swap under load.

Serves a random-weight checkpoint on the block-align stage-8 lattice (29 x 29
positions x 16 orientations x 2 effectors = 26,912 actions, dense-capable) with
``deictic serve`` as its own process on loopback, and measures from an httpx
client: p50/p99 at concurrency 1 on the default settings (no batching), with
where each request's time went by its ``Server-Timing`` header (parse, forward,
answer, and what lies outside the handler); p50/p99 and requests/s at
concurrency 8, batched (``--max-batch``) and unbatched; and then, with 8
clients hammering, a PUT /v1/policy of a second checkpoint: failed requests
and how long the swap took. The request body is encoded once, so client-side
encoding is not timed. Baselines in the same run: the same weights' dense
forward pass in this process (``forward_p50_ms``), and the server's own
forward pass (``c1_forward_p50_ms``), so its overhead is
``c1_overhead_beyond_forward_p50_ms``. Writes
``server_latency.csv`` and ``server_latency.png`` under ``--out``; the last
line printed is one JSON object. ``--sweep 1 2 4 8 16`` adds p50/p99 and
requests/s at each of those concurrencies (``sweep.csv``, ``sweep.png``).

    python benchmarks/server_latency.py          # about a minute on 2 cores
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import NamedTuple

import httpx
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from shared.api import act_request  # noqa: E402
from shared.api_client import ApiClient, ApiClientConfig  # noqa: E402
from shared.heightmap import centred_origin  # noqa: E402
from shared.learning.checkpoint import load_model  # noqa: E402
from shared.learning.dense import DenseDeicticQ  # noqa: E402
from shared.learning.qmodels import DeicticQ, StateBatch  # noqa: E402
from shared.net import free_port, wait_ready  # noqa: E402

# The tests' checkpoint factory, so the benchmark serves the kind of file the tests do.
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from server_harness import PS, make_checkpoint  # noqa: E402

from shared.tables import write_csv  # noqa: E402

SHAPE = (100, 100)
TOKEN = "bench-token"


def stage8_checkpoint(path: Path, seed: int) -> DeicticQ:
    """Random weights on the stage-8 rotated lattice (29 x 29 positions 3 px apart, 16 angles)."""
    make_checkpoint(path, positions=29, orientations=16, seed=seed, stage=8)
    model, _ = load_model(path)
    assert isinstance(model, DeicticQ)
    return model


def scene() -> np.ndarray:
    rng = np.random.default_rng(0)
    hm = np.zeros(SHAPE, np.float32)
    for _ in range(3):
        r, c = rng.integers(10, 80, size=2)
        hm[r : r + 10, c : c + 10] = 0.04
    return hm


def forward_ms(model: DeicticQ, hm: np.ndarray, threads: int, n: int) -> list[float]:
    """Baseline: the dense forward pass alone, in this process."""
    torch.set_num_threads(threads)
    dense = DenseDeicticQ(model).eval()
    state = StateBatch(torch.from_numpy(hm)[None], torch.zeros(1), None)
    out = []
    with torch.inference_mode():
        dense.all_q(state)
        for _ in range(n):
            t0 = time.perf_counter()
            dense.all_q(state)
            out.append((time.perf_counter() - t0) * 1000)
    return out


def server_parts(header: str) -> dict[str, float]:
    """The parts of a ``Server-Timing`` header, name -> ms."""
    out = {}
    for part in header.split(","):
        name, _, dur = part.strip().partition(";dur=")
        if dur:
            out[name] = float(dur)
    return out


def hammer(
    url: str,
    body: bytes,
    stop: threading.Event,
    n: int | None,
    lat: list[float],
    fails: list[str],
    parts: list[dict[str, float]] | None = None,
) -> None:
    """Post ``body`` until ``stop`` (or ``n`` times), recording ms and failures (and the
    server's own ``Server-Timing`` parts of each answer into ``parts``)."""
    headers = {"content-type": "application/json"}
    with httpx.Client(base_url=url, timeout=30) as c:
        i = 0
        while not stop.is_set() and (n is None or i < n):
            i += 1
            t0 = time.perf_counter()
            try:
                r = c.post("/v1/act", content=body, headers=headers)
                ok = r.status_code == 200
                why = r.text[:200]
            except httpx.HTTPError as e:
                ok, why = False, repr(e)
            lat.append((time.perf_counter() - t0) * 1000)
            if ok and parts is not None:
                parts.append(server_parts(r.headers.get("server-timing", "")))
            if not ok:
                fails.append(why)


def concurrent(url: str, body: bytes, workers: int, per_worker: int) -> tuple[list[float], float]:
    lats: list[list[float]] = [[] for _ in range(workers)]
    fails: list[str] = []
    stop = threading.Event()
    ts = [
        threading.Thread(target=hammer, args=(url, body, stop, per_worker, lats[i], fails))
        for i in range(workers)
    ]
    t0 = time.perf_counter()
    for t in ts:
        t.start()
    for t in ts:
        t.join()
    wall = time.perf_counter() - t0
    if fails:
        raise RuntimeError(f"{len(fails)} failed requests: {fails[0]}")
    return [x for lst in lats for x in lst], wall


class Served(NamedTuple):
    """A running ``deictic serve``: where it answers, and its process id."""

    url: str
    pid: int


@contextmanager
def served(ckpt: Path, threads: int, max_batch: int) -> Iterator[Served]:
    """``deictic serve`` of ``ckpt`` as its own process, ready to answer."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "DEICTIC_TORCH_THREADS": str(threads),
        "DEICTIC_MAX_BATCH": str(max_batch),
        "DEICTIC_MANAGEMENT_TOKEN": TOKEN,
        "DEICTIC_LOG_LEVEL": "warning",
    }
    deictic = Path(sys.executable).with_name("deictic")
    cmd = [str(deictic), "serve", "--checkpoint", str(ckpt), "--port", str(port)]
    proc = subprocess.Popen(cmd, env=env)
    try:
        wait_ready(url, proc, 120)
        yield Served(url, proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def unbatched(
    ckpt: Path, body: bytes, threads: int, c1_requests: int, per_client: int
) -> tuple[list[float], list[dict[str, float]], list[float], float]:
    """On a server with the default settings, which scores every request alone
    (``--max-batch 1``): c=1 latencies with each answer's Server-Timing parts, then c=8
    (the baseline of dynamic batching, in the same run) latencies and wall seconds."""
    with served(ckpt, threads, 1) as server:
        url = server.url
        concurrent(url, body, 1, 10)  # warm-up
        c1: list[float] = []
        parts: list[dict[str, float]] = []
        fails: list[str] = []
        hammer(url, body, threading.Event(), c1_requests, c1, fails, parts)
        if fails:
            raise RuntimeError(f"{len(fails)} failed requests: {fails[0]}")
        concurrent(url, body, 8, 2)  # warm-up
        return (c1, parts, *concurrent(url, body, 8, per_client))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c1-requests", type=int, default=300)
    ap.add_argument("--c8-requests", type=int, default=40, help="per client")
    ap.add_argument("--threads", type=int, default=2, help="server torch threads")
    ap.add_argument("--max-batch", type=int, default=8, help="the server's dynamic batching")
    # The baseline (every request alone, --max-batch 1) runs in the same call.
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/server_latency"))
    ap.add_argument(
        "--sweep",
        type=int,
        nargs="*",
        default=[],
        help="also these concurrencies, e.g. 1 2 4 8 16",
    )
    ap.add_argument("--sweep-requests", type=int, default=15, help="per client in the sweep")
    a = ap.parse_args()
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="server-bench-"))
    model = stage8_checkpoint(tmp / "a.safetensors", 0)
    stage8_checkpoint(tmp / "b.safetensors", 1)
    hm = scene()
    base = forward_ms(model, hm, a.threads, 100)
    body = act_request(hm, PS, centred_origin(SHAPE, PS), False).model_dump_json().encode()

    with (
        served(tmp / "a.safetensors", a.threads, a.max_batch) as server,
        ApiClient(ApiClientConfig(server.url, timeout=60.0, token=TOKEN)) as client,
    ):
        url = server.url
        info = client.policy()
        assert info.evaluation == "dense" and info.n_actions == 26912, info
        concurrent(url, body, 1, 10)  # warm-up
        c8, c8_wall = concurrent(url, body, 8, a.c8_requests)
        swept = [(c, *concurrent(url, body, c, a.sweep_requests)) for c in a.sweep]

        # Hot swap under load: 8 clients post while the second checkpoint is PUT.
        stop = threading.Event()
        lats: list[list[float]] = [[] for _ in range(8)]
        fails: list[str] = []
        ts = [
            threading.Thread(target=hammer, args=(url, body, stop, None, lats[i], fails))
            for i in range(8)
        ]
        for t in ts:
            t.start()
        time.sleep(1.0)
        t0 = time.perf_counter()
        new = client.publish(tmp / "b.safetensors")
        swap_ms = (time.perf_counter() - t0) * 1000
        time.sleep(1.0)
        stop.set()
        for t in ts:
            t.join()
        during = [x for lst in lats for x in lst]
        assert client.policy().version == new.version != info.version
    c1, c1_parts, alone, alone_wall = unbatched(
        tmp / "a.safetensors", body, a.threads, a.c1_requests, a.c8_requests
    )
    load_after = os.getloadavg()

    a.out.mkdir(parents=True, exist_ok=True)
    phases = (("forward", base), ("c1", c1), ("c8", c8), ("swap", during))
    rows = [{"phase": p, "i": i, "ms": round(x, 3)} for p, xs in phases for i, x in enumerate(xs)]
    write_csv(a.out / "server_latency.csv", rows, ("phase", "i", "ms"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.boxplot(
        [base, c1, c8, during],
        tick_labels=["forward only", "c=1", "c=8", "c=8 + swap"],
        orientation="horizontal",
    )
    ax.set_xscale("log")
    ax.set_xlabel("ms per /v1/act (26,912 actions, dense)")
    fig.tight_layout()
    fig.savefig(a.out / "server_latency.png", dpi=120)

    def pct(xs: list[float], q: float) -> float:
        return round(float(np.percentile(xs, q)), 1)

    sweep = [
        {"concurrency": c, "p50_ms": pct(xs, 50), "p99_ms": pct(xs, 99)}
        | {"rps": round(len(xs) / wall, 1), "requests": len(xs)}
        for c, xs, wall in swept
    ]
    if sweep:
        write_csv(a.out / "sweep.csv", sweep)
        fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.5))
        cs = [r["concurrency"] for r in sweep]
        left.plot(cs, [r["p50_ms"] for r in sweep], "o-", label="p50")
        left.plot(cs, [r["p99_ms"] for r in sweep], "s-", label="p99")
        left.set_xlabel("concurrent clients")
        left.set_ylabel("ms per /v1/act")
        left.legend()
        right.plot(cs, [r["rps"] for r in sweep], "o-")
        right.set_xlabel("concurrent clients")
        right.set_ylabel("requests/s")
        fig.tight_layout()
        fig.savefig(a.out / "sweep.png", dpi=120)
        plt.close(fig)

    # Where a c=1 request's time goes: the server's own parts (Server-Timing), and the
    # rest of what the client measured (HTTP, routing, response JSON, the client).
    names = sorted({k for p in c1_parts for k in p})
    where = {f"c1_{k}_p50_ms": pct([p.get(k, 0.0) for p in c1_parts], 50) for k in names}
    outside = [t - sum(p.values()) for t, p in zip(c1, c1_parts, strict=True)]
    where["c1_outside_handler_p50_ms"] = pct(outside, 50)
    overhead = [t - p.get("forward", 0.0) for t, p in zip(c1, c1_parts, strict=True)]
    where["c1_overhead_beyond_forward_p50_ms"] = pct(overhead, 50)
    print(
        json.dumps(
            {
                "actions": 26912,
                "forward_p50_ms": pct(base, 50),
                **where,
                "c1_p50_ms": pct(c1, 50),
                "c1_p99_ms": pct(c1, 99),
                "c1_rps": round(len(c1) / (sum(c1) / 1000), 1),
                "c8_p50_ms": pct(c8, 50),
                "c8_p99_ms": pct(c8, 99),
                "c8_rps": round(len(c8) / c8_wall, 1),
                "max_batch": a.max_batch,
                "c8_unbatched_p50_ms": pct(alone, 50),
                "c8_unbatched_p99_ms": pct(alone, 99),
                "c8_unbatched_rps": round(len(alone) / alone_wall, 1),
                "c8_rps_vs_unbatched": round(len(c8) / c8_wall / (len(alone) / alone_wall), 2),
                "swap_requests": len(during),
                "swap_failed": len(fails),
                "swap_ms": round(swap_ms, 1),
                "server_threads": a.threads,
                "loadavg_before": [round(x, 2) for x in load_before],
                "loadavg_after": [round(x, 2) for x in load_after],
                "sweep": sweep,
                "cpus": os.cpu_count(),
                "machine": platform.machine(),
            }
        )
    )


if __name__ == "__main__":
    main()
