"""Decision latency for the paper's largest lattice: dense evaluation vs crop-and-batch.

Scores every action of the block-align stage-8 lattice (29 x 29 positions x 16
orientations x 2 effectors = 26,912 actions) for one state, with the exact
dense path (shared.learning.dense) and the explicit crop-and-batch path on the
same weights, and reports p50/p99 latency of each, their ratio, the FLOPs of a
dense decision and the FLOP/s it achieves next to this machine's measured
matmul FLOP/s, and where a dense decision's time goes (``time_split.csv``).

Two matmul roofs, measured in the same run: ``torch.mm`` (the BLAS torch links,
MKL here) and oneDNN's, a 1 x 1 channels-last convolution, which is the same
product. On CPUs where MKL takes a narrower vector path than the CPU has (AMD's)
oneDNN's is the higher, and it is the kernel the dense pass's convolutions use.

Freed memory is kept in the heap (``mallopt``): with glibc's defaults every
crop-and-batch decision's buffers (over 32 MB) are mapped and unmapped again,
and page faults, not arithmetic, would set the baseline's time.

Dense timings come first, in ``--rounds`` rounds; the spread of the rounds' p50s
is reported, since on a shared 2-vCPU machine one round can run at half speed.
Writes ``decision_latency.csv`` and ``decision_latency.png`` under ``--out``;
the last line printed is one JSON object. ``--sweep`` adds both paths' latency
and the dense FLOP/s against the number of actions, 100 to 51,200
(``sweep.csv``, ``sweep.png``).

    python benchmarks/decision_latency.py          # under a minute on 2 cores
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from run_dirs import saved_figure  # noqa: E402
from torch.profiler import ProfilerActivity, profile  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from shared.heightmap import HeightmapContract, centred_origin  # noqa: E402
from shared.lattice import Lattice  # noqa: E402
from shared.learning.configs import ConvConfig  # noqa: E402
from shared.learning.dense import DenseDeicticQ, dense_network  # noqa: E402
from shared.learning.device import resolve_device  # noqa: E402
from shared.learning.networks import DeicticQNet  # noqa: E402
from shared.learning.qmodels import DeicticQ, StateBatch  # noqa: E402
from shared.procfs import keep_freed_memory  # noqa: E402
from shared.tables import write_csv  # noqa: E402


def timings(
    fn: Callable[[StateBatch], torch.Tensor], state: StateBatch, n: int, sync: Callable[[], None]
) -> list[float]:
    """Milliseconds of ``n`` calls after one warm-up."""
    fn(state)
    sync()
    out = []
    for _ in range(n):
        t0 = time.perf_counter()
        fn(state)
        sync()
        out.append((time.perf_counter() - t0) * 1000.0)
    return out


def _rate(fn: Callable[[], object], flops: float, reps: int, sync: Callable[[], None]) -> float:
    """FLOP/s of ``fn`` (``flops`` a call), best of three timed blocks of ``reps`` calls."""
    fn()
    sync()
    best = float("inf")
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(reps):
            fn()
        sync()
        best = min(best, time.perf_counter() - t0)
    return flops * reps / best


def matmul_roofs(
    device: torch.device, sync: Callable[[], None], n: int = 1024, reps: int = 10
) -> dict[str, float]:
    """Measured float32 (n, n) @ (n, n) FLOP/s: ``mm`` through torch.mm, and on CPU
    ``onednn`` through a 1 x 1 channels-last convolution (the same product)."""
    a = torch.rand(n, n, device=device)
    b = torch.rand(n, n, device=device)
    roofs = {"mm": _rate(lambda: a @ b, 2 * n**3, reps, sync)}
    if device.type == "cpu":
        x = a.T.reshape(1, n, 32, n // 32).contiguous(memory_format=torch.channels_last)
        w = b.reshape(n, n, 1, 1).contiguous(memory_format=torch.channels_last)
        roofs["onednn"] = _rate(lambda: F.conv2d(x, w), 2 * n**3, reps, sync)
    return roofs


KINDS = (
    ("convolution", ("convolution",)),
    ("bilinear sampling", ("grid_sampler",)),
    ("max-pooling", ("max_pool", "maximum")),
    ("matmul (output layer, state offset)", ("aten::mm", "addmm", "matmul", "bmm")),
    ("elementwise (relu, adds, scale)", ("clamp", "relu", "aten::add", "aten::mul", "masked")),
)
"""What each profiled op is, by a part of its name; the rest is copies and layout."""


def time_split(
    fn: Callable[[StateBatch], torch.Tensor], state: StateBatch, calls: int, conv_flops: float
) -> list[dict[str, Any]]:
    """Where ``fn``'s time goes: each kind of op's share of the profiled self time (on
    the calling thread, which waits for the others), ms a call, and for the
    convolutions their own GFLOP/s. The profiler slows small ops, so shares, not sums."""
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        for _ in range(calls):
            fn(state)
    us: dict[str, float] = {}
    for e in prof.key_averages():
        kind = next(
            (k for k, parts in KINDS if any(p in e.key for p in parts)), "copies and layout"
        )
        us[kind] = us.get(kind, 0.0) + e.self_cpu_time_total
    total = sum(us.values())
    rows = []
    for kind, t in sorted(us.items(), key=lambda kv: -kv[1]):
        ms = t / calls / 1000
        rate = conv_flops / (ms / 1000) / 1e9 if kind == "convolution" and ms > 0 else None
        rows.append(
            {
                "kind": kind,
                "share": round(t / total, 3),
                "profiled_ms_per_call": round(ms, 3),
                "gflop_per_s": None if rate is None else round(rate, 1),
            }
        )
    return rows


PS = 0.005
"""Pixel size of the 100 x 100 heightmap the benchmark scores."""
SWEEP = ((5, 5, 3, 2), (10, 10, 3, 4), (16, 16, 3, 8), (29, 29, 3, 16), (40, 40, 2, 16))
"""(rows, cols, step in pixels, orientations) of the sweep's lattices: 100, 800, 4,096,
26,912 (block-align stage 8) and 51,200 (stack-rect's last stage) actions."""


def measure(
    lattice: Lattice,
    device: torch.device,
    sync: Callable[[], None],
    dense_reps: int,
    crop_reps: int,
    rounds: int = 1,
    split: bool = False,
) -> dict[str, Any]:
    """Both paths' timings (ms; the dense ones in ``rounds`` rounds), their agreement
    and FLOPs, for one state on ``lattice``; with ``split``, where dense time goes."""
    torch.manual_seed(0)
    image = HeightmapContract((100, 100), PS, centred_origin((100, 100), PS))
    cfg, crop = dense_network(ConvConfig(), 24)  # what `deictic train --dense` builds
    q = DeicticQ(DeicticQNet(crop, 1, 2, cfg), lattice, image, crop).to(device)
    dense = DenseDeicticQ(q).to(device)
    g = torch.Generator().manual_seed(1)
    state = StateBatch(
        (torch.rand(1, 100, 100, generator=g) * 0.08).to(device),
        torch.zeros(1, device=device),
        None,
    )
    with torch.inference_mode():
        # The dense pass first: after the crop path's buffers (hundreds of MB) the
        # process runs it up to 1.5x slower, and a server never allocates those.
        d_rounds = [
            timings(dense.all_q, state, max(dense_reps // rounds, 1), sync) for _ in range(rounds)
        ]
        with FlopCounterMode(display=False) as fc:
            dense.all_q(state)
        dense_flops = fc.get_total_flops()
        conv_flops = sum(
            n for op, n in fc.get_flop_counts()["Global"].items() if "convolution" in str(op)
        )
        splits = time_split(dense.all_q, state, 50, conv_flops) if split else None
        ref = q.all_q(state)
        err = float(((dense.all_q(state) - ref).abs() / ref.abs().clamp_min(1e-9)).max().item())
        c_ms = timings(q.all_q, state, crop_reps, sync)
        with FlopCounterMode(display=False) as fc:
            q.all_q(state)
        crop_flops = fc.get_total_flops()
    return {
        "actions": lattice.size,
        "crop_px": crop,
        "dense_ms": [t for r in d_rounds for t in r],
        "dense_round_p50s": [float(np.percentile(r, 50)) for r in d_rounds],
        "crop_ms": c_ms,
        "max_rel_err": err,
        "dense_flops": dense_flops,
        "crop_flops": crop_flops,
        "time_split": splits,
    }


def sweep(
    a: argparse.Namespace, device: torch.device, sync: Callable[[], None]
) -> list[dict[str, Any]]:
    """Latency of both paths, and the dense FLOP/s, against the number of actions:
    sweep.csv and sweep.png."""
    rows = []
    for r, c, step, n_orient in SWEEP:
        m = measure(Lattice.rotated_grid(r, c, step * PS, n_orient), device, sync, 60, 3, 3)
        d50 = float(np.percentile(m["dense_ms"], 50))
        c50 = float(np.percentile(m["crop_ms"], 50))
        rows.append(
            {
                "actions": m["actions"],
                "dense_p50_ms": round(d50, 2),
                "dense_p99_ms": round(float(np.percentile(m["dense_ms"], 99)), 2),
                "crop_p50_ms": round(c50, 1),
                "speedup": round(c50 / d50, 1),
                "dense_gflop_per_s": round(m["dense_flops"] / (d50 / 1000) / 1e9, 1),
                "max_rel_err": m["max_rel_err"],
            }
        )
        print(json.dumps(rows[-1]), flush=True)
    write_csv(a.out / "sweep.csv", rows)
    xs = [r["actions"] for r in rows]
    with saved_figure(a.out / "sweep.png", "actions scored per decision (batch 1)", "ms") as ax:
        ax.loglog(xs, [r["dense_p50_ms"] for r in rows], "o-", label="dense (p50)")
        ax.loglog(xs, [r["crop_p50_ms"] for r in rows], "s-", label="crop-and-batch (p50)")
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dense-reps", type=int, default=100)
    ap.add_argument("--crop-reps", type=int, default=15)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/decision_latency"))
    ap.add_argument("--rounds", type=int, default=5, help="rounds the dense timings come in")
    ap.add_argument("--sweep", action="store_true", help="also 100 to 51,200 actions")
    a = ap.parse_args()
    heap_kept = keep_freed_memory()
    device = resolve_device(a.device)
    if device.type == "cpu":
        torch.set_num_threads(a.threads)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    a.out.mkdir(parents=True, exist_ok=True)
    lattice = Lattice.rotated_grid(29, 29, 3 * PS, 16)
    m = measure(lattice, device, sync, a.dense_reps, a.crop_reps, a.rounds, device.type == "cpu")
    d_ms, c_ms, crop = m.pop("dense_ms"), m.pop("crop_ms"), m["crop_px"]
    err, dense_flops, crop_flops = m["max_rel_err"], m["dense_flops"], m["crop_flops"]
    if m["time_split"]:
        write_csv(a.out / "time_split.csv", m["time_split"])
    swept = sweep(a, device, sync) if a.sweep else None
    roofs = matmul_roofs(device, sync)
    reps = [
        {"path": path, "rep": i, "ms": round(t, 3)}
        for path, ms in (("dense", d_ms), ("crop", c_ms))
        for i, t in enumerate(ms)
    ]
    write_csv(a.out / "decision_latency.csv", reps, ("path", "rep", "ms"))
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.boxplot([d_ms, c_ms], tick_labels=["dense", "crop-and-batch"], orientation="horizontal")
    ax.set_xscale("log")
    ax.set_xlabel(f"ms per decision ({lattice.size} actions, batch 1)")
    fig.tight_layout()
    fig.savefig(a.out / "decision_latency.png", dpi=120)
    d50, d99 = float(np.percentile(d_ms, 50)), float(np.percentile(d_ms, 99))
    c50, c99 = float(np.percentile(c_ms, 50)), float(np.percentile(c_ms, 99))
    dense_rate = dense_flops / (d50 / 1000)
    print(
        json.dumps(
            {
                "actions": lattice.size,
                "crop_px": crop,
                "dense_p50_ms": round(d50, 2),
                "dense_p99_ms": round(d99, 2),
                "dense_round_p50s_ms": [round(t, 2) for t in m["dense_round_p50s"]],
                "crop_p50_ms": round(c50, 1),
                "crop_p99_ms": round(c99, 1),
                "speedup": round(c50 / d50, 1),
                "max_rel_err": err,
                "dense_gflop_per_decision": round(dense_flops / 1e9, 3),
                "crop_gflop_per_decision": round(crop_flops / 1e9, 3),
                "dense_gflop_per_s": round(dense_rate / 1e9, 1),
                "matmul_gflop_per_s": {k: round(v / 1e9, 1) for k, v in roofs.items()},
                "dense_share_of_matmul": {k: round(dense_rate / v, 3) for k, v in roofs.items()},
                "time_split": m["time_split"],
                "freed_memory_kept": heap_kept,
                "device": str(device),
                "threads": a.threads if device.type == "cpu" else None,
                "machine": platform.machine(),
                "sweep": swept,
            }
        )
    )


if __name__ == "__main__":
    main()
