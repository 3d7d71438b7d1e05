"""/v1/act latency and throughput of the policy server, before and after, side by side.

Serves a random-weight checkpoint on the block-align stage-8 lattice (29 x 29
positions x 16 orientations x 2 effectors = 26,912 actions, dense-capable) and
measures from httpx clients on loopback. Several servers run at once, each its
own process, and every measurement interleaves them round by round, so the
load other programs put on the machine falls on all of them alike:

- ``before``: the transport as it was: uvicorn on asyncio with h11
  (``uvicorn --factory server.app:app_from_env --loop asyncio --http h11``), the
  JSON body (base64 float32), dynamic batching of up to 8 states a pass;
- ``unbatched``: ``deictic serve`` (uvloop and httptools, which uvicorn takes
  when installed), the raw body (``application/octet-stream``), ``--max-batch 1``;
- ``batched``: the same with ``--max-batch`` (default 2);
- ``one_thread``: ``unbatched`` on one torch thread (the others on ``--threads``).

Measured, for each: p50/p99 at concurrency 1 with where each request's time
went by its ``Server-Timing`` header (parse, forward, answer, and what lies
outside the handler: HTTP, routing and the client), so the server's own
overhead is ``c1_overhead_p50_ms`` (the client's time beyond the forward pass);
requests/s, p50 and p99 at each ``--sweep`` concurrency, with the ratio to the
same server's concurrency-1 requests/s and its p99 over its c=1 p50; the
server process's CPU milliseconds per request; and then, with 8 clients on the
``batched`` server, a PUT /v1/policy of a second checkpoint: failed requests
and how long the swap took. Bodies are encoded once, so client-side encoding
is not timed. The in-process dense forward pass of the same weights is the
baseline of the pass (``forward_p50_ms``). Writes ``server_latency.csv``,
``sweep.csv``, ``server_latency.png`` and ``sweep.png`` under ``--out``; the
last line printed is one JSON object of the headline figures.

    nice python benchmarks/server_latency.py     # about 1.5 min on 2 cores
"""

from __future__ import annotations

import argparse
import json
import multiprocessing
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import ExitStack, contextmanager
from pathlib import Path
from typing import NamedTuple

import httpx
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402

from shared.api import (
    act_request,  # noqa: E402
    raw_act_request,  # noqa: E402
)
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
JSON_HEADERS = {"content-type": "application/json"}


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


class Body(NamedTuple):
    """One encoded /v1/act request: its bytes and headers."""

    content: bytes
    headers: Mapping[str, str]


def hammer(
    url: str,
    body: bytes | Body,
    stop: threading.Event,
    n: int | None,
    lat: list[float],
    fails: list[str],
    parts: list[dict[str, float]] | None = None,
    client: httpx.Client | None = None,
) -> None:
    """Post ``body`` until ``stop`` (or ``n`` times), recording ms and failures (and the
    server's own ``Server-Timing`` parts of each answer into ``parts``). Plain bytes
    are a JSON body. ``client``: a connection to reuse (else a new one, closed after)."""
    if not isinstance(body, Body):
        body = Body(body, JSON_HEADERS)
    with ExitStack() as stack:
        c = client or stack.enter_context(httpx.Client(base_url=url, timeout=30))
        i = 0
        while not stop.is_set() and (n is None or i < n):
            i += 1
            t0 = time.perf_counter()
            try:
                r = c.post("/v1/act", content=body.content, headers=body.headers)
                ok = r.status_code == 200
                why = r.text[:200]
            except httpx.HTTPError as e:
                ok, why = False, repr(e)
            lat.append((time.perf_counter() - t0) * 1000)
            if ok and parts is not None:
                parts.append(server_parts(r.headers.get("server-timing", "")))
            if not ok:
                fails.append(why)


class Shot(NamedTuple):
    """What one client process measured: latencies, failures, Server-Timing parts, CPU s."""

    lat: list[float]
    fails: list[str]
    parts: list[dict[str, float]]
    cpu: float


_CONNECTIONS: dict[str, httpx.Client] = {}
"""A client process's connection to each server, kept from one run to the next (a new
``httpx.Client`` costs milliseconds of CPU, more than a request)."""


def _client(url: str, body: Body, n: int | None, seconds: float | None) -> Shot:
    """One client process's run: ``n`` requests, or as many as ``seconds`` allow."""
    cpu0 = time.process_time()
    if url not in _CONNECTIONS:
        _CONNECTIONS[url] = httpx.Client(base_url=url, timeout=30)
    stop = threading.Event()
    if seconds is not None:
        threading.Timer(seconds, stop.set).start()
    lat: list[float] = []
    fails: list[str] = []
    parts: list[dict[str, float]] = []
    hammer(url, body, stop, n, lat, fails, parts, _CONNECTIONS[url])
    return Shot(lat, fails, parts, time.process_time() - cpu0)


class Clients:
    """A pool of client processes, forked before torch starts any thread: each concurrent
    client is its own process with its own interpreter, as robots are, so the clients do
    not queue for one GIL, and each keeps its connections (``_CONNECTIONS``)."""

    def __init__(self, most: int) -> None:
        self._pool = multiprocessing.get_context("fork").Pool(most)
        self.size = most
        self.cpu = 0.0
        """CPU seconds the client processes have used so far."""

    def run(
        self, url: str, body: Body, workers: int, n: int | None, seconds: float | None = None
    ) -> tuple[list[Shot], float]:
        """``workers`` clients at once, ``n`` requests each (or for ``seconds``): their
        shots and the wall seconds; RuntimeError if any request failed (not with ``seconds``,
        whose caller counts the failures)."""
        t0 = time.perf_counter()
        shots = self._pool.starmap(_client, [(url, body, n, seconds)] * workers, chunksize=1)
        wall = time.perf_counter() - t0
        self.cpu += sum(s.cpu for s in shots)
        fails = [f for s in shots for f in s.fails]
        if fails and seconds is None:
            raise RuntimeError(f"{len(fails)} failed requests: {fails[0]}")
        return shots, wall

    def close(self) -> None:
        self._pool.terminate()
        self._pool.join()


def concurrent(
    url: str, body: bytes | Body, workers: int, per_worker: int
) -> tuple[list[float], float]:
    """``workers`` client threads posting ``per_worker`` requests each: every latency and
    the wall seconds (for other benchmarks; this one's clients are processes, ``Clients``)."""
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
    """A running policy server: where it answers, and its process id."""

    url: str
    pid: int


@contextmanager
def served(
    ckpt: Path, threads: int, max_batch: int, transport: tuple[str, str] | None = None
) -> Iterator[Served]:
    """``deictic serve`` of ``ckpt`` as its own process, ready to answer; with
    ``transport`` (loop, http), ``uvicorn --factory`` of the same app on those instead."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    env = {
        **os.environ,
        "DEICTIC_CHECKPOINT": str(ckpt),
        "DEICTIC_TORCH_THREADS": str(threads),
        "DEICTIC_MAX_BATCH": str(max_batch),
        "DEICTIC_MANAGEMENT_TOKEN": TOKEN,
        "DEICTIC_LOG_LEVEL": "warning",
    }
    if transport is None:
        deictic = Path(sys.executable).with_name("deictic")
        cmd = [str(deictic), "serve", "--port", str(port)]
    else:
        loop, http = transport
        cmd = [sys.executable, "-m", "uvicorn", "--factory", "server.app:app_from_env"]
        cmd += ["--port", str(port), "--loop", loop, "--http", http, "--no-access-log"]
        cmd += ["--log-level", "warning"]
    proc = subprocess.Popen(cmd, env=env)
    try:
        wait_ready(url, proc, 120)
        yield Served(url, proc.pid)
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def cpu_seconds(pid: int) -> float:
    """User + system CPU seconds process ``pid`` has used (Linux ``/proc``; 0 elsewhere)."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return 0.0
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


class Config(NamedTuple):
    """One server of the comparison: how it runs and which body its clients send."""

    name: str
    max_batch: int
    transport: tuple[str, str] | None
    """(loop, http) under ``uvicorn --factory``; None: ``deictic serve``."""
    raw: bool
    """The raw octet-stream body; False: JSON."""
    threads: int
    """Its torch threads."""


class Cell(NamedTuple):
    """One measurement: a server at a concurrency in one round."""

    config: str
    concurrency: int
    round: int
    lat: list[float]
    wall: float
    cpu: float
    """Server CPU seconds."""
    client_cpu: float
    """Client processes' CPU seconds."""


def pct(xs: list[float], q: float) -> float:
    return round(float(np.percentile(xs, q)), 2)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--c1-requests", type=int, default=200, help="per server, at c=1")
    ap.add_argument("--threads", type=int, default=2, help="server torch threads")
    ap.add_argument("--max-batch", type=int, default=2, help="the batched server's batching")
    ap.add_argument("--before-max-batch", type=int, default=8, help="the before server's")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/server_latency"))
    ap.add_argument("--sweep", type=int, nargs="*", default=[1, 2, 4, 8, 16])
    ap.add_argument(
        "--sweep-requests", type=int, default=64, help="per cell (split over its clients)"
    )
    ap.add_argument("--rounds", type=int, default=4, help="interleaved rounds of the sweep")
    ap.add_argument("--swap-s", type=float, default=2.0, help="seconds of load around the swap")
    a = ap.parse_args()
    clients = Clients(max(max(a.sweep), 8))  # before torch runs anything
    try:
        measure(a, clients)
    finally:
        clients.close()


def measure(a: argparse.Namespace, clients: Clients) -> None:
    """The whole run, its files and the headline line."""
    load_before = os.getloadavg()
    tmp = Path(tempfile.mkdtemp(prefix="server-bench-"))
    model = stage8_checkpoint(tmp / "a.safetensors", 0)
    stage8_checkpoint(tmp / "b.safetensors", 1)
    hm = scene()
    base = forward_ms(model, hm, a.threads, 100)
    origin = centred_origin(SHAPE, PS)
    bodies = {
        False: Body(act_request(hm, PS, origin, False).model_dump_json().encode(), JSON_HEADERS),
        True: Body(*raw_act_request(hm, PS, origin, False)),
    }
    configs = [
        Config("before", a.before_max_batch, ("asyncio", "h11"), False, a.threads),
        Config("unbatched", 1, None, True, a.threads),
        Config("batched", a.max_batch, None, True, a.threads),
    ]
    if a.threads > 1:  # one torch thread leaves the other core to HTTP, parsing and clients
        configs.append(Config("one_thread", 1, None, True, 1))
    # c = 1 probes: (label, server, raw body). Each server with its own body, and the two
    # crossings that split the saving into the transport's and the body's.
    probes = [(c.name, c.name, c.raw) for c in configs]
    probes += [("before_raw", "before", True), ("unbatched_json", "unbatched", False)]
    c1: dict[str, list[float]] = {p[0]: [] for p in probes}
    c1_parts: dict[str, list[dict[str, float]]] = {p[0]: [] for p in probes}
    cells: list[Cell] = []
    with ExitStack() as stack:
        servers = {
            c.name: stack.enter_context(
                served(tmp / "a.safetensors", c.threads, c.max_batch, c.transport)
            )
            for c in configs
        }
        for c in configs:  # warm-up, and a connection from every client process
            clients.run(servers[c.name].url, bodies[c.raw], clients.size, 3)
        # c = 1, interleaved in chunks: each request's time and its Server-Timing parts.
        chunks = 4
        for _ in range(chunks):
            for label, name, raw in probes:
                url = servers[name].url
                (shot,), _ = clients.run(url, bodies[raw], 1, max(a.c1_requests // chunks, 1))
                c1[label] += shot.lat
                c1_parts[label] += shot.parts
        for rnd in range(a.rounds):
            for conc in a.sweep:
                for c in configs:
                    s = servers[c.name]
                    cpu0 = cpu_seconds(s.pid)
                    n = max(a.sweep_requests // conc, 2)
                    shots, wall = clients.run(s.url, bodies[c.raw], conc, n)
                    lat = [x for shot in shots for x in shot.lat]
                    client_cpu = sum(shot.cpu for shot in shots)
                    cpu = cpu_seconds(s.pid) - cpu0
                    cells.append(Cell(c.name, conc, rnd, lat, wall, cpu, client_cpu))

        # Hot swap under load: 8 clients post to the batched server while a second
        # checkpoint is PUT.
        url = servers["batched"].url
        with ApiClient(ApiClientConfig(url, timeout=60.0, token=TOKEN)) as client:
            info = client.policy()
            assert info.evaluation == "dense" and info.n_actions == 26912, info
            box: list[tuple[list[Shot], float]] = []
            load = threading.Thread(
                target=lambda: box.append(clients.run(url, bodies[True], 8, None, a.swap_s))
            )
            load.start()
            time.sleep(a.swap_s / 2)
            t0 = time.perf_counter()
            new = client.publish(tmp / "b.safetensors")
            swap_ms = (time.perf_counter() - t0) * 1000
            load.join()
            during = [x for shot in box[0][0] for x in shot.lat]
            swap_fails = [f for shot in box[0][0] for f in shot.fails]
            assert client.policy().version == new.version != info.version
    load_after = os.getloadavg()

    # Sweep: each server's requests/s at each concurrency over all rounds, against its c = 1.
    sweep = []
    for c in configs:
        for conc in a.sweep:
            mine = [x for x in cells if x.config == c.name and x.concurrency == conc]
            lat = [v for x in mine for v in x.lat]
            sweep.append(
                {
                    "config": c.name,
                    "concurrency": conc,
                    "requests": len(lat),
                    "rps": round(len(lat) / sum(x.wall for x in mine), 1),
                    "p50_ms": pct(lat, 50),
                    "p99_ms": pct(lat, 99),
                    "cpu_ms_per_request": round(1000 * sum(x.cpu for x in mine) / len(lat), 2),
                    "client_cpu_ms_per_request": round(
                        1000 * sum(x.client_cpu for x in mine) / len(lat), 2
                    ),
                }
            )
    by = {(r["config"], r["concurrency"]): r for r in sweep}
    low = min(a.sweep)
    for r in sweep:
        one = by[(r["config"], low)]
        r["rps_vs_c1"] = round(r["rps"] / one["rps"], 2)
        r["p99_over_c1_p50"] = round(r["p99_ms"] / pct(c1[r["config"]], 50), 1)

    a.out.mkdir(parents=True, exist_ok=True)
    write_csv(a.out / "sweep.csv", sweep)
    rows = [{"phase": "forward", "i": i, "ms": round(x, 3)} for i, x in enumerate(base)]
    for name, xs in c1.items():
        rows += [{"phase": f"c1_{name}", "i": i, "ms": round(x, 3)} for i, x in enumerate(xs)]
    rows += [{"phase": "c8_swap", "i": i, "ms": round(x, 3)} for i, x in enumerate(during)]
    write_csv(a.out / "server_latency.csv", rows, ("phase", "i", "ms"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.boxplot(
        [base, *c1.values(), during],
        tick_labels=["forward only", *(f"c=1 {n}" for n in c1), "c=8 + swap (batched)"],
        orientation="horizontal",
    )
    ax.set_xscale("log")
    ax.set_xlabel("ms per /v1/act (26,912 actions, dense)")
    ax.tick_params(axis="y", labelsize=7)
    fig.tight_layout()
    fig.savefig(a.out / "server_latency.png", dpi=120)
    plt.close(fig)
    fig, (left, right) = plt.subplots(1, 2, figsize=(10, 3.8))
    for c in configs:
        line = [r for r in sweep if r["config"] == c.name]
        cs = [r["concurrency"] for r in line]
        left.plot(cs, [r["p99_ms"] for r in line], "s-", label=f"{c.name} p99")
        right.plot(cs, [r["rps_vs_c1"] for r in line], "o-", label=c.name)
    right.axhline(0.95, color="grey", ls=":", lw=1)
    left.set_xscale("log", base=2)
    right.set_xscale("log", base=2)
    left.set_xlabel("concurrent clients")
    left.set_ylabel("p99 ms per /v1/act")
    right.set_xlabel("concurrent clients")
    right.set_ylabel("requests/s over c = 1's (same server, same run)")
    left.legend(fontsize=8)
    right.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(a.out / "sweep.png", dpi=120)
    plt.close(fig)

    # Where a c=1 request's time goes: the server's own parts (Server-Timing), and the
    # rest of what the client measured (HTTP, routing, response JSON, the client).
    head: dict[str, object] = {"actions": 26912, "forward_p50_ms": pct(base, 50)}
    for name, parts in c1_parts.items():
        total = c1[name]
        for k in ("parse", "forward", "answer"):
            head[f"{name}_c1_{k}_p50_ms"] = pct([p.get(k, 0.0) for p in parts], 50)
        outside = [t - sum(p.values()) for t, p in zip(total, parts, strict=True)]
        head[f"{name}_c1_outside_handler_p50_ms"] = pct(outside, 50)
        overhead = [t - p.get("forward", 0.0) for t, p in zip(total, parts, strict=True)]
        head[f"{name}_c1_overhead_p50_ms"] = pct(overhead, 50)
        head[f"{name}_c1_p50_ms"] = pct(total, 50)
        head[f"{name}_c1_p99_ms"] = pct(total, 99)
    over = {k.removesuffix("_c1_overhead_p50_ms"): v for k, v in head.items() if "overhead" in k}
    head["overhead_after_vs_before"] = round(float(over["batched"]) / float(over["before"]), 2)  # type: ignore[arg-type]
    for name in (c.name for c in configs):
        for conc in a.sweep:
            r = by[(name, conc)]
            head[f"{name}_c{conc}_rps"] = r["rps"]
            if conc != low:
                head[f"{name}_c{conc}_rps_vs_c1"] = r["rps_vs_c1"]
                head[f"{name}_c{conc}_p99_over_c1_p50"] = r["p99_over_c1_p50"]
    head |= {
        "max_batch": a.max_batch,
        "before_max_batch": a.before_max_batch,
        "swap_requests": len(during),
        "swap_failed": len(swap_fails),
        "swap_ms": round(swap_ms, 1),
        "server_threads": a.threads,
        "loadavg_before": [round(x, 2) for x in load_before],
        "loadavg_after": [round(x, 2) for x in load_after],
        "cpus": os.cpu_count(),
        "machine": platform.machine(),
    }
    print(json.dumps(head))


if __name__ == "__main__":
    main()
