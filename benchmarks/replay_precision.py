"""Replay heightmaps at float16 against float32: the bytes, and what it does to learning.

Bytes: one stored transition of block-align (100 x 100 heightmaps) with k = 1 and
with k = 2 (26 px held patches), at each precision (``ReplayBuffer.row_nbytes``).

Learning: the demonstrations test's run (grid-disk-5, 20 oracle demonstrations, 300
pre-training updates, 40 episodes from epsilon 0.2, then 50 greedy test-stream
episodes), once per seed at each precision, the seeds paired. Its outcome is
bimodal and chaotic in the weights (a perturbation of 1e-4 in the inputs picks
another mode), so only many seeds say anything: the paired mean difference with a
95% t-interval.

Writes ``runs.csv`` (seed, precision, success) and prints one JSON object last.

    python benchmarks/replay_precision.py --seeds 40
"""

from __future__ import annotations

import argparse
import json
import tempfile
from dataclasses import replace
from pathlib import Path

from run_dirs import t_interval

from shared.learning.replay import MAP_PRECISIONS, ReplayBuffer
from shared.tables import write_csv
from workers.recipes import resolve
from workers.train import train

RUN = {"episodes": 40, "eval_every": 0, "eval_episodes": 50, "eps_start": 0.2}
DEMOS = {"demos": 20, "demo_pretrain": 300}


def success(seed: int, maps: str) -> float:
    cfg = resolve("grid-disk-5", "deictic", {**RUN, **DEMOS, "dqn.replay_maps": maps})
    with tempfile.TemporaryDirectory() as d:
        res = train(replace(cfg, out=Path(d), progress=False, seed=seed))
    return res.final_eval.success_rate


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=40)
    ap.add_argument("--out", type=Path, default=Path("bench_out/replay_precision"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    nbytes = {
        f"{maps}_k{k}": ReplayBuffer(1, (100, 100), (26, 26) if k == 2 else None, maps).row_nbytes
        for maps in MAP_PRECISIONS
        for k in (1, 2)
    }
    by: dict[str, list[float]] = {"float32": [], "float16": []}
    rows: list[dict[str, object]] = []
    for s in range(a.seeds):
        for maps, got in by.items():
            got.append(success(s, maps))
            rows.append({"seed": s, "maps": maps, "success": got[-1]})
    write_csv(a.out / "runs.csv", rows)
    diff = [h - f for h, f in zip(by["float16"], by["float32"], strict=True)]
    mean, low, high = t_interval(diff, rate=False)
    print(
        json.dumps(
            {
                "bytes_per_transition": nbytes,
                "seeds": a.seeds,
                "success_float32": round(sum(by["float32"]) / a.seeds, 3),
                "success_float16": round(sum(by["float16"]) / a.seeds, 3),
                "paired_difference": round(mean, 3),
                "difference_ci95": [round(low, 3), round(high, 3)],
                "seeds_that_differ": sum(d != 0 for d in diff),
            }
        )
    )


if __name__ == "__main__":
    main()
