"""How a block-align policy grasps: the first grasp of each greedy episode, by outcome.

For each checkpoint, plays greedy episodes on the ``test`` stream at one stage
and sorts each episode's first successful pick by the side its jaws close
across (the block's short or long side) and by whether it is square to that
side (within 8 degrees) or turned (a neighbouring lattice orientation, 11.25 or
22.5 degrees away). The issue-12 finding in docs/notebook/benchmarks.md: with k = 1 the
abstract state after a pick is the gripper bit alone, so V' is the same for
every grasp, square or turned, and the policy cannot learn to prefer the
square one once the lattice is fine enough to offer both (stage 6 on).

    python benchmarks/grasp_anatomy.py --checkpoints K1.safetensors K2.safetensors

Writes ``grasp_anatomy.csv`` under ``--out`` and prints one JSON object last.
"""

from __future__ import annotations

import argparse
import json
import math
from collections import Counter
from pathlib import Path

import torch

from shared.abstraction import HistoryTracker
from shared.episode import PassiveObserver, Step, run_episode
from shared.heightmap import HeightmapContract
from shared.learning.action_selection import QPolicy
from shared.learning.checkpoint import load_model
from shared.learning.qmodels import retarget
from shared.learning.spec import evaluator
from shared.seeding import episode_seed
from shared.tables import write_csv
from shared.tasks import make_task
from shared.tasks.base import Observation
from shared.tasks.block_align import BlockAlign

SQUARE_DEG = 8.0


class FirstGrasp(PassiveObserver):
    """The yaw of the first successful pick relative to the block's short side (deg)."""

    def __init__(self, task: BlockAlign) -> None:
        self.task = task
        self.error: float | None = None

    def first(self, observation: Observation) -> None:
        self.error = None

    def step(self, step: Step) -> None:
        a, held = step.decision.action, self.task.held
        if self.error is None and a.effector == "pick" and held is not None:
            _, yaw = self.task.scene.pose(held)
            self.error = math.degrees(abs((a.theta - yaw + math.pi / 2) % math.pi - math.pi / 2))


def anatomy(path: Path, stage: int, episodes: int, seed: int) -> Counter[str]:
    model, meta = load_model(path, torch.device("cpu"))
    task = make_task("block-align", **{**meta.task_options, "stage": stage, "off_lattice": False})
    assert isinstance(task, BlockAlign)
    try:
        hm = task.reset(seed=seed).heightmap
        net = retarget(model, task.lattice, HeightmapContract.of(hm))
        policy = QPolicy(evaluator(net), torch.device("cpu"))
        out: Counter[str] = Counter()
        for ep in range(episodes):
            grasp = FirstGrasp(task)
            tracker = HistoryTracker(meta.k, task.crop_size)
            s = run_episode(task, policy, tracker, (grasp,), seed=episode_seed(seed, "test", ep))
            result = "success" if s.success else "failure"
            out[result] += 1
            if grasp.error is None:
                out[f"{result}/no grasp"] += 1
                continue
            side = "short side" if grasp.error < 45 else "long side"
            turn = min(grasp.error, 90 - grasp.error)
            out[f"{result}/{side}/{'square' if turn <= SQUARE_DEG else 'turned'}"] += 1
        return out
    finally:
        task.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoints", nargs="+", type=Path, required=True)
    ap.add_argument("--stage", type=int, default=6)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/grasp_anatomy"))
    a = ap.parse_args()
    torch.set_num_threads(1)
    a.out.mkdir(parents=True, exist_ok=True)
    rows, head = [], {}
    for path in a.checkpoints:
        counts = anatomy(path, a.stage, a.episodes, a.seed)
        k = load_model(path, torch.device("cpu"))[1].k
        for key, n in sorted(counts.items()):
            rows.append({"checkpoint": str(path), "k": k, "stage": a.stage, "what": key, "n": n})
        turned = sum(n for key, n in counts.items() if key.endswith("/turned"))
        head[str(path)] = {
            "k": k,
            "success": counts["success"] / a.episodes,
            "turned_first_grasps": turned / a.episodes,
        }
    write_csv(a.out / "grasp_anatomy.csv", rows)
    print(json.dumps({"stage": a.stage, "episodes": a.episodes, **head}))


if __name__ == "__main__":
    main()
