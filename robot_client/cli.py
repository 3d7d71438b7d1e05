"""``deictic robot``: its argument parser (light) and handler (imports the client).

``deictic robot --server URL --backend {ur,sim} [--robot-ip IP] --task T
--episodes N --calibration FILE`` runs the client loop against a policy server
and prints ``{"success_rate", "episodes", "mean_steps", ...}`` as JSON. The
sim backend defaults to the twin's own calibration; at a real cell an operator
resets the scene between episodes and judges each one.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

if TYPE_CHECKING:
    from robot_client.calibration import Calibration
    from robot_client.loop import LoopResult, StepRecord
    from shared.heightmap import Heightmap

SIM_CALIBRATION = Path(__file__).with_name("calibration.sim.toml")
EXIT_STOPPED = 1
"""Exit code when a run stops on a safety refusal, an aborted motion or a device fault."""


def add_robot_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``robot`` to the ``deictic`` subparsers."""
    r: argparse.ArgumentParser = sub.add_parser(
        "robot", help="run the UR5 client (real arm or its sim twin) against a policy server"
    )
    r.add_argument("--server", required=True, help="policy server base URL, e.g. http://host:8000")
    r.add_argument("--backend", choices=("ur", "sim"), required=True)
    r.add_argument("--robot-ip", help="UR controller address (--backend ur)")
    r.add_argument(
        "--gripper",
        metavar="HOST:PORT",
        help="Robotiq gripper socket (default: the robot's, port 63352); e.g. a "
        "robot_client.robotiq_stub beside URSim",
    )
    r.add_argument(
        "--camera",
        choices=("realsense", "table"),
        default="realsense",
        help="--backend ur: the wrist RealSense, or 'table' (an empty table seen from the "
        "measured pose: dry runs against URSim)",
    )
    r.add_argument("--task", required=True, help="task to run (sim: its scene and success test)")
    r.add_argument("--stage", type=int, help="curriculum stage of the sim task (block-align 1-8)")
    r.add_argument(
        "--split", choices=("train", "test", "pose-train", "pose-test"), help="sim task split"
    )
    r.add_argument("--episodes", type=int, default=1)
    r.add_argument("--max-steps", type=int, help="steps per episode (default: the task's, or 10)")
    r.add_argument("--seed", type=int, default=0, help="episode i resets the sim with seed + i")
    r.add_argument(
        "--calibration",
        type=Path,
        help="calibration TOML (default for --backend sim: robot_client/calibration.sim.toml)",
    )
    r.add_argument(
        "--out", type=Path, help="write steps.csv, episodes.csv and each step's heightmap here"
    )
    return r


@dataclass(frozen=True)
class RobotRunConfig:
    """Everything ``deictic robot`` was asked to do, checked."""

    server: str
    backend: str
    robot_ip: str | None
    gripper: tuple[str, int] | None
    camera: str
    task: str
    task_options: dict[str, object]
    episodes: int
    max_steps: int | None
    seed: int
    calibration: Path
    out: Path | None


def _config(a: argparse.Namespace) -> RobotRunConfig:
    from shared.cli import UsageError
    from shared.tasks import TASKS

    if a.episodes < 1:
        raise UsageError(f"--episodes must be at least 1, got {a.episodes}")
    if a.max_steps is not None and a.max_steps < 1:
        raise UsageError(f"--max-steps must be at least 1, got {a.max_steps}")
    if not a.server.startswith(("http://", "https://")):
        raise UsageError(f"--server must be an http(s) URL, got {a.server!r}")
    if a.backend == "ur" and not a.robot_ip:
        raise UsageError("--backend ur needs --robot-ip")
    if a.backend == "sim" and (a.robot_ip or a.gripper):
        raise UsageError("--robot-ip and --gripper are for --backend ur")
    gripper = None
    if a.gripper:
        host, _, port = a.gripper.rpartition(":")
        if not host or not port.isdigit() or not 0 < int(port) < 65536:
            raise UsageError(f"--gripper must be HOST:PORT, got {a.gripper!r}")
        gripper = (host, int(port))
    if a.backend == "sim" and a.task not in TASKS:
        raise UsageError(f"unknown task {a.task!r}; known tasks: {', '.join(TASKS)}")
    options = {k: v for k, v in (("stage", a.stage), ("split", a.split)) if v is not None}
    if options and a.backend != "sim":
        raise UsageError("--stage and --split choose the simulated scene (--backend sim)")
    cal = a.calibration
    if cal is None:
        if a.backend == "ur":
            raise UsageError("--backend ur needs --calibration (see calibration.example.toml)")
        cal = SIM_CALIBRATION
    if not cal.is_file():
        raise UsageError(f"no such file: {cal}")
    return RobotRunConfig(
        a.server,
        a.backend,
        a.robot_ip,
        gripper,
        a.camera,
        a.task,
        options,
        a.episodes,
        a.max_steps,
        a.seed,
        cal,
        a.out,
    )


class OperatorEpisodes:
    """At a real cell: the operator resets the scene and says whether an episode succeeded."""

    def __init__(self, stdin: IO[str], stderr: IO[str]) -> None:
        self.stdin = stdin
        self.stderr = stderr

    def reset(self, seed: int) -> None:
        self.stderr.write("reset the scene, then press Enter: ")
        self.stderr.flush()
        self.stdin.readline()

    def after_step(self, executed: bool) -> Any:
        from robot_client.loop import StepOutcome

        self.stderr.write("solved? [y/N] ")
        self.stderr.flush()
        solved = self.stdin.readline().strip().lower().startswith("y")
        return StepOutcome(1.0 if solved else 0.0, solved, solved)


def _write_csv(path: Path, rows: list[Any]) -> None:
    if not rows:
        return
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[fl.name for fl in fields(rows[0])])
        w.writeheader()
        for r in rows:
            w.writerow(asdict(r))


def write_outputs(out: Path, result: LoopResult) -> None:
    out.mkdir(parents=True, exist_ok=True)
    _write_csv(out / "steps.csv", result.steps)
    _write_csv(out / "episodes.csv", result.episodes)


def heightmap_saver(out: Path) -> Callable[[StepRecord, Heightmap], None]:
    """An ``on_step`` hook writing each step's stitched heightmap as a PNG under ``out``."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    folder = out / "heightmaps"
    folder.mkdir(parents=True, exist_ok=True)

    def save(record: StepRecord, hm: Heightmap) -> None:
        name = f"episode{record.episode:03d}_step{record.step:02d}.png"
        plt.imsave(folder / name, hm.data, cmap="viridis", vmin=0.0, vmax=0.1)

    return save


def run_robot(a: argparse.Namespace) -> int:
    """Build the cell, run the episodes, print the summary JSON."""
    from robot_client.calibration import CalibrationError, load_calibration
    from shared.cli import UsageError

    cfg = _config(a)
    try:
        cal = load_calibration(cfg.calibration)
    except CalibrationError as err:
        raise UsageError(str(err)) from None
    from robot_client.camera import CameraError
    from robot_client.policy_client import PolicyServerError
    from robot_client.robotiq import GripperError
    from robot_client.safety import MotionAborted, SafetyError
    from robot_client.ur_backend import URConnectionError

    try:
        result = _run(cfg, cal)
    except (
        SafetyError,
        MotionAborted,
        GripperError,
        CameraError,
        PolicyServerError,
        URConnectionError,
    ) as err:
        # A refused or aborted motion, a gripper or camera fault, an unreachable server:
        # one line, exit 1, nothing moves further.
        print(f"deictic robot: stopped: {err}", file=sys.stderr)
        return EXIT_STOPPED
    if cfg.out is not None:
        write_outputs(cfg.out, result)
    print(json.dumps({"task": cfg.task, "backend": cfg.backend, **result.summary()}))
    return 0


def _run(cfg: RobotRunConfig, cal: Calibration) -> LoopResult:
    from robot_client.calibration import CalibrationError
    from robot_client.loop import LoopConfig, RobotLoop
    from robot_client.policy_client import PolicyClient, PolicyClientConfig
    from shared.cli import UsageError

    policy = PolicyClient(PolicyClientConfig(cfg.server))
    on_step = heightmap_saver(cfg.out) if cfg.out is not None else None
    try:
        if cfg.backend == "sim":
            from robot_client.sim_backend import make_sim_cell
            from shared.tasks import TaskConfigError

            served = policy.policy()
            # The scene must be the one the policy was trained in (its lattice decides where
            # objects spawn); the command line overrides single options.
            options = dict(served.task_options) if served.task == cfg.task else {}
            options.update(cfg.task_options)
            try:
                cell = make_sim_cell(cfg.task, cal, **options)
            except (CalibrationError, TaskConfigError) as err:
                raise UsageError(str(err)) from None
            try:
                max_steps = cfg.max_steps or cell.episodes.task.max_steps
                loop = RobotLoop(cell.robot, cell.camera, cal, policy, cell.episodes, on_step)
                result = loop.run(LoopConfig(cfg.episodes, max_steps, cfg.seed))
            finally:
                cell.close()
        else:
            from robot_client.camera import DepthCamera, RealSenseCamera, TableCamera
            from robot_client.robotiq import PORT, RobotiqConfig
            from robot_client.ur_backend import connect_ur

            assert cfg.robot_ip is not None
            host, port = cfg.gripper or (cfg.robot_ip, PORT)
            robot = connect_ur(cfg.robot_ip, cal, RobotiqConfig(host=host, port=port))
            realsense = RealSenseCamera(cal.camera.intrinsics())
            camera: DepthCamera = realsense
            if cfg.camera == "table":
                camera = TableCamera(
                    cal.camera.intrinsics(), lambda: cal.camera_pose(robot.tcp_matrix())
                )
            max_steps = cfg.max_steps or 10
            judge = OperatorEpisodes(sys.stdin, sys.stderr)
            try:
                loop = RobotLoop(robot, camera, cal, policy, judge, on_step)
                result = loop.run(LoopConfig(cfg.episodes, max_steps, cfg.seed))
            finally:
                realsense.stop()
    finally:
        policy.close()
    return result
