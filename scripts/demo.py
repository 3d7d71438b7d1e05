"""The whole system on one machine: the README's main job (``make demo``).

1. ``deictic train --workers 2``: the learner with an embedded Zenoh router on
   loopback and two pybullet actor processes, with block-align's recipe
   (deictic DQN, dense evaluation, V', the hand mask) on the first stages of
   its curriculum.
2. ``deictic serve``: the FastAPI policy server with the checkpoint it wrote,
   on a free loopback port.
3. ``deictic robot --backend sim``: the UR5 client against that server, on the
   simulated twin (four wrist views per step, stitched, ``/v1/act``, executed
   through the calibration and the safety checks).

Prints the client's success rate and where the pictures are; the last line is
one JSON object. Every step is a real process started through the ``deictic``
console script, so this is what a user would type by hand.

    python scripts/demo.py --out runs/demo
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

import httpx

from shared.net import free_port, wait_ready

DEICTIC = str(Path(sys.executable).with_name("deictic"))


def run(cmd: list[str]) -> None:
    """Run one stage of the demo in the foreground; stop the demo if it fails."""
    print("$ " + " ".join(cmd), flush=True)
    rc = subprocess.run(cmd).returncode
    if rc != 0:
        raise SystemExit(f"demo: step failed with exit code {rc}: {' '.join(cmd)}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("runs/demo"))
    ap.add_argument("--episodes", type=int, default=400, help="training episodes (all workers)")
    ap.add_argument("--last-stage", type=int, default=3, help="block-align curriculum: 1 to this")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--robot-episodes", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    out: Path = a.out
    t0 = time.perf_counter()
    train = out / "train"
    run(
        [
            DEICTIC,
            "train",
            "--task",
            "block-align",
            # The task's recipe (workers/recipes/block-align.deictic.toml), shortened:
            *("--last-stage", str(a.last_stage), "--stage-threshold", "0.9"),
            *("--stage-window", "20", "--eval-every", "0", "--eval-episodes", "20"),
            *("--workers", str(a.workers), "--episodes", str(a.episodes)),
            *("--seed", str(a.seed), "--out", str(train)),
        ]
    )
    train_s = time.perf_counter() - t0
    checkpoint = train / "checkpoint.safetensors"
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    serve = [DEICTIC, "serve", "--checkpoint", str(checkpoint), "--port", str(port)]
    print("$ " + " ".join(serve) + " &", flush=True)
    server = subprocess.Popen(serve, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        try:
            wait_ready(url, server, 120)
        except RuntimeError as err:
            raise SystemExit(f"demo: {err}") from err
        policy = httpx.get(f"{url}/v1/policy", timeout=10.0).json()
        robot_out = out / "robot"
        cmd = [
            DEICTIC,
            "robot",
            *("--server", url, "--backend", "sim", "--task", "block-align"),
            *("--episodes", str(a.robot_episodes), "--seed", "500", "--out", str(robot_out)),
            "--gif",
        ]
        print("$ " + " ".join(cmd), flush=True)
        proc = subprocess.run(cmd, capture_output=True, text=True)
        sys.stderr.write(proc.stderr)
        if proc.returncode != 0:
            raise SystemExit(f"demo: the robot client failed with exit code {proc.returncode}")
        result = json.loads(proc.stdout.strip().splitlines()[-1])
    finally:
        server.terminate()
        server.wait(timeout=30)
    wall = time.perf_counter() - t0
    print()
    print(f"policy: {policy.get('task')} {policy.get('task_options', {})}")
    print(
        f"sim UR5 client through the policy server: success {result['success_rate']:.2f} "
        f"over {result['episodes']} episodes"
    )
    print(f"learning curve:        {train / 'curve.png'}")
    print(f"training metrics:      {train / 'metrics.csv'} (stage switches: stages.csv)")
    print(f"checkpoint:            {checkpoint}")
    print(f"robot step pictures:   {robot_out / 'heightmaps'}/ (steps.csv, episodes.csv)")
    picture = robot_out / "heightmaps" / "episode000_step01.png"
    gif = robot_out / "episode000.gif"
    print(f"a robot step picture:  {picture} (chosen pose, faint top-k, Q and reward)")
    print(f"a robot episode GIF:   {gif} (one per episode)")
    summary = {
        "success_rate": result["success_rate"],
        "robot_episodes": result["episodes"],
        "picture": str(picture),
        "gif": str(gif),
        "train_wall_s": round(train_s, 1),
        "wall_s": round(wall, 1),
    }
    print(json.dumps(summary))


if __name__ == "__main__":
    main()
