"""Decision latency for the paper's largest lattice: dense evaluation vs crop-and-batch.

Scores every action of the block-align stage-8 lattice (29 x 29 positions x 16
orientations x 2 effectors = 26,912 actions) for one state, with the exact
dense path (shared.learning.dense) and the explicit crop-and-batch path on the
same weights, and reports p50/p99 latency of each, their ratio, the FLOPs of a
dense decision and the FLOP/s it achieves next to this machine's measured
matmul FLOP/s. Writes ``decision_latency.csv`` and ``decision_latency.png``
under ``--out``; the last line printed is one JSON object.

    python benchmarks/decision_latency.py          # under a minute on 2 cores
"""

from __future__ import annotations

import argparse
import csv
import json
import platform
import time
from collections.abc import Callable
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
from torch.utils.flop_counter import FlopCounterMode  # noqa: E402

from shared.heightmap import HeightmapContract, centred_origin  # noqa: E402
from shared.lattice import Lattice  # noqa: E402
from shared.learning.dense import DenseDeicticQ, dense_network  # noqa: E402
from shared.learning.device import resolve_device  # noqa: E402
from shared.learning.networks import ConvConfig, DeicticQNet  # noqa: E402
from shared.learning.qmodels import DeicticQ, StateBatch  # noqa: E402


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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--dense-reps", type=int, default=100)
    ap.add_argument("--crop-reps", type=int, default=15)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/decision_latency"))
    a = ap.parse_args()
    device = resolve_device(a.device)
    if device.type == "cpu":
        torch.set_num_threads(a.threads)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    torch.manual_seed(0)
    ps = 0.005
    image = HeightmapContract((100, 100), ps, centred_origin((100, 100), ps))
    lattice = Lattice.rotated_grid(29, 29, 3 * ps, 16)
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
        err = float(
            ((dense.all_q(state) - q.all_q(state)).abs() / q.all_q(state).abs().clamp_min(1e-9))
            .max()
            .item()
        )
        d_ms = timings(dense.all_q, state, a.dense_reps, sync)
        c_ms = timings(q.all_q, state, a.crop_reps, sync)
        with FlopCounterMode(display=False) as fc:
            dense.all_q(state)
        dense_flops = fc.get_total_flops()
        with FlopCounterMode(display=False) as fc:
            q.all_q(state)
        crop_flops = fc.get_total_flops()
    roof = matmul_flops(device)
    a.out.mkdir(parents=True, exist_ok=True)
    with open(a.out / "decision_latency.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["path", "rep", "ms"])
        w.writerows(["dense", i, round(t, 3)] for i, t in enumerate(d_ms))
        w.writerows(["crop", i, round(t, 3)] for i, t in enumerate(c_ms))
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
            }
        )
    )


if __name__ == "__main__":
    main()
