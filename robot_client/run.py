"""One client run: the cell (sim twin or real UR5), its episodes and what it writes.

``cli.robot`` (``deictic robot``) checks the command line into a
:class:`RobotRunConfig` and calls :func:`run_cell`. The sim backend defaults to
the twin's own calibration; at a real cell an operator resets the scene between
episodes and judges each one (:class:`OperatorEpisodes`).
"""

from __future__ import annotations

import csv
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


class OperatorEpisodes:
    """At a real cell: the operator resets the scene and says whether an episode succeeded."""

    def __init__(self, stdin: IO[str], stderr: IO[str]) -> None:
        self.stdin = stdin
        self.stderr = stderr

    def reset(self, seed: int | None) -> None:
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


def run_cell(cfg: RobotRunConfig, cal: Calibration) -> LoopResult:
    """Run ``cfg.episodes`` episodes at the cell ``cfg`` names, against its policy server.

    Raises ``CalibrationError``/``TaskConfigError`` when the simulated cell cannot be
    built from the calibration and the task options, and the device and safety errors
    of the backends when a run must stop.
    """
    from robot_client.loop import CellEnvironment, LoopConfig, run_loop
    from shared.policy_client import PolicyClient, PolicyClientConfig

    policy = PolicyClient(PolicyClientConfig(cfg.server))
    on_step = heightmap_saver(cfg.out) if cfg.out is not None else None
    try:
        if cfg.backend == "sim":
            from robot_client.sim_backend import make_sim_cell

            served = policy.policy()
            # The scene must be the one the policy was trained in (its lattice decides where
            # objects spawn); the command line overrides single options.
            options = dict(served.task_options) if served.task == cfg.task else {}
            options.update(cfg.task_options)
            cell = make_sim_cell(cfg.task, cal, **options)
            try:
                max_steps = cfg.max_steps or cell.episodes.task.max_steps
                env = CellEnvironment(cell.robot, cell.camera, cal, cell.episodes, max_steps)
                result = run_loop(env, policy, LoopConfig(cfg.episodes, cfg.seed), on_step)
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
            judge = OperatorEpisodes(sys.stdin, sys.stderr)
            try:
                env = CellEnvironment(robot, camera, cal, judge, cfg.max_steps or 10)
                result = run_loop(env, policy, LoopConfig(cfg.episodes, cfg.seed), on_step)
            finally:
                realsense.stop()
    finally:
        policy.close()
    return result
