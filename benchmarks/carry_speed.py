"""What carrying a held object slowly costs: the UR5 twin's cycle time per episode.

The sim calibration (``robot_client/calibration.sim.toml``) carries a held object at
a third of its free speed (``[motion] carry_speed``). This runs each task's oracle
through the client's own loop (``robot_client.loop.run_loop``: the four wrist views,
the stitched heightmap, the primitives, the safety checks) on the twin, once with
the carry pair unset (the baseline: every move at the free speed) and once as
shipped, on the same seeded scenes, and counts the twin's physics steps: simulated
seconds, the time a real UR5 would take, not this machine's wall clock.

Writes ``--out/carry_speed.csv`` (one row per task, arm and episode) and prints one
JSON object last: each task's mean simulated seconds per episode and per executed
step in both arms, their ratio, and the oracle's success in each.

    python benchmarks/carry_speed.py --tasks block-align stack-3 --episodes 10
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import time
from pathlib import Path
from typing import Any, cast

from robot_client.calibration import Calibration, load_calibration
from robot_client.loop import CellEnvironment, LoopConfig, run_loop
from robot_client.sim_backend import make_sim_cell
from shared.api import ActionChoice, ActResponse, Effector, OutcomeReport
from shared.footprint import held_below, pick_height, place_height
from shared.heightmap import Heightmap
from shared.tables import write_csv
from shared.tasks.sim_task import SimTask

SIM = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"


class OracleServer:
    """The task's oracle as a policy server: its action, with the heights the server's
    footprint gives (server/scoring.py), and the held object's depth below the TCP."""

    def __init__(self, task: SimTask) -> None:
        self.task = task
        self.held_below = 0.0

    def report_outcome(self, outcome: OutcomeReport) -> None:
        return None  # no canary here

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        *,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse:
        a, fp = self.task.oracle(), self.task.footprint
        if a.effector == "pick":
            z = pick_height(hm, a.x, a.y, a.theta, fp)
            self.held_below = held_below(hm, a.x, a.y, a.theta, z, fp)
        else:
            z = place_height(hm, a.x, a.y, a.theta, self.held_below, fp)
        best = ActionChoice(
            action=cast(Effector, a.effector),
            x=a.x,
            y=a.y,
            z=z,
            theta=a.theta,
            q=1.0,
            index=0,
            state_token="o",
        )
        return ActResponse(
            **best.model_dump(exclude={"state_token"}),
            policy_version="0000000000000000",  # a digest-shaped name: the oracle
            state_token="o",
            top_k=[best],
        )


def free_only(cal: Calibration) -> Calibration:
    """``cal`` with the carry pair unset: every move at the free speed."""
    motion = cal.motion.model_copy(update={"carry_speed": None, "carry_acceleration": None})
    return cal.model_copy(update={"motion": motion})


def run_arm(
    task: str, cal: Calibration, episodes: int, seed: int, steps: int
) -> list[dict[str, Any]]:
    """One row per episode: simulated seconds (physics steps x dt), steps, success."""
    cell = make_sim_cell(task, cal)
    try:
        sim = cell.episodes.task
        assert sim.arm is not None
        counter = {"n": 0}
        physics = sim.arm.gripper.step

        def counted(n: int = 1) -> None:
            counter["n"] += n
            physics(n)

        sim.arm.gripper.step = counted  # type: ignore[method-assign]
        dt = float(sim.scene.client.getPhysicsEngineParameters()["fixedTimeStep"])
        env = CellEnvironment(cell.robot, cell.camera, cal, cell.episodes, steps)
        rows = []
        for i in range(episodes):
            counter["n"] = 0
            out = run_loop(env, OracleServer(sim), LoopConfig(episodes=1, seed=seed + i))
            ep = out.episodes[0]
            executed = sum(1 for s in out.steps if s.executed)
            rows.append(
                {
                    "episode": i,
                    "seed": seed + i,
                    "sim_s": round(counter["n"] * dt, 3),
                    "steps": executed,
                    "success": bool(ep.success),
                }
            )
        return rows
    finally:
        cell.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", nargs="+", default=["block-align", "stack-3"])
    ap.add_argument("--episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=3_100_000_000)
    ap.add_argument("--max-steps", type=int, default=10)
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/carry_speed"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    shipped = load_calibration(SIM)
    arms = {"free": free_only(shipped), "carry": shipped}
    rows: list[dict[str, Any]] = []
    headline: dict[str, Any] = {"machine": f"{platform.machine()}, {os.cpu_count()} cores"}
    t0 = time.perf_counter()
    for task in a.tasks:
        per: dict[str, list[dict[str, Any]]] = {}
        for arm, cal in arms.items():
            per[arm] = run_arm(task, cal, a.episodes, a.seed, a.max_steps)
            rows += [{"task": task, "arm": arm, **r} for r in per[arm]]
        fig: dict[str, Any] = {}
        for arm, rs in per.items():
            s = sum(r["sim_s"] for r in rs)
            fig[arm] = {
                "sim_s_per_episode": round(s / len(rs), 2),
                "sim_s_per_step": round(s / max(1, sum(r["steps"] for r in rs)), 2),
                "success": float(statistics.mean(r["success"] for r in rs)),
            }
        fig["carry_over_free_per_step"] = round(
            fig["carry"]["sim_s_per_step"] / fig["free"]["sim_s_per_step"], 3
        )
        headline[task] = fig
    write_csv(a.out / "carry_speed.csv", rows)
    headline["wall_s"] = round(time.perf_counter() - t0)
    print(json.dumps(headline))


if __name__ == "__main__":
    main()
