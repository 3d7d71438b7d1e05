"""The whole system end to end, as real processes: policy server, then the sim UR5 client.

``deictic serve`` serves a trained block-align (stage 1) checkpoint; ``deictic
robot --backend sim`` runs 20 episodes on the UR5 twin: four wrist views per
step, stitched, sent to ``/v1/act``, executed through the calibration and the
safety checks. The checkpoint is committed (``tests/data``, 28 kB); how to
make it again is in ``tests/data/README.md``.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import pytest
from server_harness import DEICTIC, serve_process

from shared.net import free_port

CHECKPOINT = Path(__file__).parent / "data" / "block_align_stage1.safetensors"
EPISODES = 20
MIN_SUCCESS = 0.8
"""The checkpoint solves 20/20 here; a frame, stitching or execution bug drops it far below."""


@pytest.fixture(scope="module")
def server() -> Iterator[str]:
    with serve_process(CHECKPOINT) as (url, _):
        yield url


def robot(*args: str, timeout: float = 300) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [DEICTIC, "robot", *args], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.slow
def test_sim_client_solves_block_align_through_the_server(server: str, tmp_path: Path) -> None:
    t0 = time.monotonic()
    p = robot(
        "--server",
        server,
        "--backend",
        "sim",
        "--task",
        "block-align",
        "--episodes",
        str(EPISODES),
        "--out",
        str(tmp_path),
        "--gif",
    )
    wall = time.monotonic() - t0
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    print(f"\nsim UR5 client, {EPISODES} episodes: {json.dumps(summary)} ({wall:.1f} s)")
    assert summary["episodes"] == EPISODES
    served = httpx.get(f"{server}/v1/policy").json()
    assert summary["policy_versions"] == [served["version"]]
    assert summary["success_rate"] >= MIN_SUCCESS
    episodes = (tmp_path / "episodes.csv").read_text().splitlines()
    steps = (tmp_path / "steps.csv").read_text().splitlines()
    assert len(episodes) == EPISODES + 1
    assert len(steps) == 1 + round(summary["mean_steps"] * EPISODES)
    pictures = sorted((tmp_path / "heightmaps").glob("*.png"))
    assert len(pictures) == len(steps) - 1
    assert pictures[0].name == "episode000_step01.png"
    assert len(list(tmp_path.glob("episode*.gif"))) == EPISODES


@pytest.mark.slow
def test_a_publishing_run_with_no_learner_spools_its_episodes_and_exits_0(
    server: str, tmp_path: Path
) -> None:
    """``--publish`` to an endpoint nobody listens on: the episodes stay in the spool, the
    summary line says so, and the process ends 0 (it leaves without the interpreter's
    finalisation, cli/robot.py's _leave), its drain thread still waiting for a router."""
    spool = tmp_path / "spool"
    p = robot(
        "--server", server, "--backend", "sim", "--task", "block-align", "--episodes", "2",
        "--publish", f"tcp/127.0.0.1:{free_port()}", "--spool", str(spool),
        "--drain-timeout", "1",
    )  # fmt: skip
    assert p.returncode == 0, p.stderr
    summary = json.loads(p.stdout.strip().splitlines()[-1])
    assert summary["episodes"] == 2
    assert summary["publish"] == {"submitted": 2, "unacknowledged": 2}
    assert "2 episodes not acknowledged yet" in p.stderr
    assert "Traceback" not in p.stderr


def test_unreachable_server_stops_in_one_line() -> None:
    p = robot(
        "--server",
        f"http://127.0.0.1:{free_port()}",
        "--backend",
        "sim",
        "--task",
        "block-align",
        timeout=60,
    )
    assert p.returncode == 1
    assert p.stderr.strip().splitlines()[-1].startswith("deictic robot: stopped: policy server")
    assert "Traceback" not in p.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--backend", "ur", "--task", "block-align"], "--backend ur needs --robot-ip"),
        (
            ["--backend", "ur", "--robot-ip", "10.0.0.2", "--task", "block-align"],
            "--backend ur needs --calibration",
        ),
        (["--backend", "sim", "--task", "nope"], "unknown task 'nope'"),
        (
            ["--backend", "ur", "--robot-ip", "10.0.0.2", "--gripper", "10.0.0.2", "--task", "x"],
            "--gripper must be HOST:PORT",
        ),
        (["--backend", "sim", "--task", "block-align", "--episodes", "0"], "--episodes"),
        (
            ["--backend", "ur", "--robot-ip", "10.0.0.2", "--task", "x", "--no-off-lattice"],
            "choose the simulated scene",
        ),
        (["--backend", "sim", "--task", "block-align", "--gif"], "--gif needs --out"),
        (
            ["--backend", "sim", "--task", "block-align", "--calibration", "missing.toml"],
            "no such file: missing.toml",
        ),
        (
            ["--backend", "sim", "--task", "block-align", "--label", "depth"],
            "block-align's success is not judged from depth",
        ),
        (
            ["--backend", "sim", "--task", "stack-3", "--label", "depth", "--distractors", "2"],
            "no --distractors",
        ),
        (["--backend", "sim", "--task", "stack-3", "--label", "ask"], "--label sim or depth"),
    ],
)
def test_bad_usage_exits_2(args: list[str], message: str) -> None:
    p = robot("--server", "http://127.0.0.1:9", *args, timeout=60)
    assert p.returncode == 2, p.stderr
    lines = p.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], p.stderr


def test_bad_calibration_exits_2_naming_the_field(tmp_path: Path) -> None:
    cal = tmp_path / "cell.toml"
    sim = Path(__file__).resolve().parents[1] / "robot_client" / "calibration.sim.toml"
    cal.write_text(sim.read_text().replace("fx = 289.7056274847714", "fx = -1"))
    p = robot(
        "--server",
        "http://127.0.0.1:9",
        "--backend",
        "sim",
        "--task",
        "block-align",
        "--calibration",
        str(cal),
        timeout=60,
    )
    assert p.returncode == 2
    assert "camera.fx: Input should be greater than 0" in p.stderr
