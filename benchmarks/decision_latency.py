"""Decision latency for the paper's largest lattice: dense evaluation vs crop-and-batch.

Scores every action of the block-align stage-8 lattice (29 x 29 positions x 16
orientations x 2 effectors = 26,912 actions) for one state, with the exact
dense path (shared.learning.dense) and the explicit crop-and-batch path on the
same weights, and reports p50/p99 latency of each, their ratio, the FLOPs of a
dense decision and the FLOP/s it achieves next to this machine's measured
matmul FLOP/s. Writes ``decision_latency.csv`` and ``decision_latency.png``
under ``--out``; the last line printed is one JSON object. ``--sweep`` adds both
paths' latency against the number of actions, 100 to 51,200 (``sweep.csv``,
``sweep.png``).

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
from run_dirs import saved_figure  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from shared.heightmap import HeightmapContract, centred_origin  # noqa: E402
from shared.lattice import Lattice  # noqa: E402
from shared.learning.configs import ConvConfig  # noqa: E402
from shared.learning.dense import DenseDeicticQ, dense_network  # noqa: E402
from shared.learning.device import resolve_device  # noqa: E402
from shared.learning.networks import DeicticQNet  # noqa: E402
from shared.learning.qmodels import DeicticQ, StateBatch  # noqa: E402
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


def matmul_flops(device: torch.device, n: int = 1024, reps: int = 10) -> float:
    """Measured float32 matmul FLOP/s of this machine (the achievable roof)."""
    a = torch.rand(n, n, device=device)
    b = torch.rand(n, n, device=device)
    a @ b
    t0 = time.perf_counter()
    for _ in range(reps):
        a @ b
    if device.type == "cuda":
        torch.cuda.synchronize()
    return 2 * n**3 * reps / (time.perf_counter() - t0)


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
) -> dict[str, Any]:
    """Both paths' timings (ms), their agreement and FLOPs, for one state on ``lattice``."""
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
        ref = q.all_q(state)
        err = float(((dense.all_q(state) - ref).abs() / ref.abs().clamp_min(1e-9)).max().item())
        d_ms = timings(dense.all_q, state, dense_reps, sync)
        c_ms = timings(q.all_q, state, crop_reps, sync)
        with FlopCounterMode(display=False) as fc:
            dense.all_q(state)
        dense_flops = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            q.all_q(state)
        crop_flops = fc.get_total_flops()
    return {
        "actions": lattice.size,
        "crop_px": crop,
        "dense_ms": d_ms,
        "crop_ms": c_ms,
        "max_rel_err": err,
        "dense_flops": dense_flops,
        "crop_flops": crop_flops,
    }


def sweep(
    a: argparse.Namespace, device: torch.device, sync: Callable[[], None]
) -> list[dict[str, Any]]:
    """Latency of both paths against the number of actions: sweep.csv and sweep.png."""
    rows = []
    for r, c, step, n_orient in SWEEP:
        m = measure(Lattice.rotated_grid(r, c, step * PS, n_orient), device, sync, 30, 3)
        d50 = float(np.percentile(m["dense_ms"], 50))
        c50 = float(np.percentile(m["crop_ms"], 50))
        rows.append(
            {
                "actions": m["actions"],
                "dense_p50_ms": round(d50, 2),
                "dense_p99_ms": round(float(np.percentile(m["dense_ms"], 99)), 2),
                "crop_p50_ms": round(c50, 1),
                "speedup": round(c50 / d50, 1),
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
    ap.add_argument("--sweep", action="store_true", help="also 100 to 51,200 actions")
    a = ap.parse_args()
    device = resolve_device(a.device)
    if device.type == "cpu":
        torch.set_num_threads(a.threads)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    a.out.mkdir(parents=True, exist_ok=True)
    lattice = Lattice.rotated_grid(29, 29, 3 * PS, 16)
    m = measure(lattice, device, sync, a.dense_reps, a.crop_reps)
    d_ms, c_ms, crop = m.pop("dense_ms"), m.pop("crop_ms"), m["crop_px"]
    err, dense_flops, crop_flops = m["max_rel_err"], m["dense_flops"], m["crop_flops"]
    swept = sweep(a, device, sync) if a.sweep else None
    roof = matmul_flops(device)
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
    print(
        json.dumps(
            {
                "actions": lattice.size,
                "crop_px": crop,
                "dense_p50_ms": round(d50, 2),
                "dense_p99_ms": round(d99, 2),
                "crop_p50_ms": round(c50, 1),
                "crop_p99_ms": round(c99, 1),
                "speedup": round(c50 / d50, 1),
                "max_rel_err": err,
                "dense_gflop_per_decision": round(dense_flops / 1e9, 3),
                "crop_gflop_per_decision": round(crop_flops / 1e9, 3),
                "dense_gflop_per_s": round(dense_flops / (d50 / 1000) / 1e9, 1),
                "matmul_gflop_per_s": round(roof / 1e9, 1),
                "device": str(device),
                "threads": a.threads if device.type == "cpu" else None,
                "machine": platform.machine(),
                "sweep": swept,
            }
        )
    )


if __name__ == "__main__":
    main()
