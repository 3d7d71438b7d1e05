"""Does the gripper's finger speed explain a policy's gap between training and the UR5 twin?

Training drives the floating gripper's fingers at 0.5 m/s (``SimTaskConfig.floating_drive``);
the UR5 twin keeps the Robotiq 2F-85's 0.15 m/s. This runs one checkpoint on the same
test-stream episodes in four conditions, each on the simulator's own heightmap (no
stitched views, so only the gripper and the arm differ):

- ``floating-train-drive``: the floating gripper as in training (fingers 0.5 m/s);
- ``floating-2f85-fingers``: the floating gripper with the 2F-85's finger speed;
- ``twin-2f85-fingers``: the UR5 twin as the robot tests run it;
- ``twin-train-fingers``: the UR5 twin with the training drive's finger speed.

If the finger speed is the cause, the two 0.15 m/s conditions fall together and the two
0.5 m/s ones hold. Writes ``finger_speed.csv`` under ``--out`` (one row per condition,
Wilson 95% intervals) and prints one JSON object last.

    python benchmarks/finger_speed.py \
        --checkpoint docs/results/block_align/runs/table1/deictic-seed2/best.safetensors
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from dataclasses import replace
from pathlib import Path

import torch

from shared.abstraction import HistoryTracker
from shared.heightmap import HeightmapContract
from shared.learning.action_selection import QPolicy
from shared.learning.checkpoint import load_model
from shared.learning.qmodels import retarget
from shared.learning.spec import evaluator
from shared.sim.gripper import GripperConfig
from shared.tables import write_csv
from shared.tasks import make_task
from workers.evaluate import rollout

TRAIN_FINGERS = 0.5
"""m/s: the floating gripper's training drive (``SimTaskConfig.floating_drive``)."""
CONDITIONS: dict[str, dict[str, object]] = {
    "floating-train-drive": {"robot": "floating"},
    "floating-2f85-fingers": {
        "robot": "floating",
        "floating_drive": (GripperConfig().finger_speed, 1.5),
    },
    "twin-2f85-fingers": {"robot": "ur5"},
    "twin-train-fingers": {
        "robot": "ur5",
        "gripper": replace(GripperConfig(), finger_speed=TRAIN_FINGERS),
    },
}


def run(checkpoint: Path, condition: str, a: argparse.Namespace) -> dict[str, object]:
    model, meta = load_model(checkpoint)
    options = {
        **meta.task_options,
        "off_lattice": False,
        "split": a.split,
        **CONDITIONS[condition],
    }
    task = make_task(meta.task, **options)
    t0 = time.perf_counter()
    try:
        hm = task.reset(seed=0).heightmap
        net = retarget(model, task.lattice, HeightmapContract.of(hm))
        policy = QPolicy(evaluator(net), torch.device("cpu"))
        tracker = HistoryTracker(meta.k, task.crop_size)
        res = rollout(policy, task, tracker, a.episodes, a.seed, "test")
    finally:
        task.close()
    return {
        "checkpoint": str(checkpoint),
        "condition": condition,
        "success": res.success_rate,
        "ci_low": round(res.ci_low, 4),
        "ci_high": round(res.ci_high, 4),
        "mean_steps": round(res.mean_steps, 2),
        "episodes": res.episodes,
        "wall_s": round(time.perf_counter() - t0, 1),
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", type=Path, required=True)
    ap.add_argument("--conditions", nargs="+", default=list(CONDITIONS), choices=list(CONDITIONS))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0, help="root of the test-stream episode seeds")
    ap.add_argument("--split", default="test")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/finger_speed"))
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    a.out.mkdir(parents=True, exist_ok=True)
    rows = []
    for c in a.conditions:
        rows.append(run(a.checkpoint, c, a))
        write_csv(a.out / "finger_speed.csv", rows)  # each condition kept as it ends
    print(
        json.dumps(
            {
                "machine": f"{platform.machine()}, {os.cpu_count()} cores",
                "episodes": a.episodes,
                **{str(r["condition"]): [r["success"], r["ci_low"], r["ci_high"]] for r in rows},
            }
        )
    )


if __name__ == "__main__":
    main()
