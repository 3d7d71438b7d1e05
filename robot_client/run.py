"""One client run: the cell (sim twin or real UR5), its episodes and what it writes.

``cli.robot`` (``deictic robot``) checks the command line into a
:class:`RobotRunConfig` and calls :func:`run_cell`. The sim backend defaults to
the twin's own calibration; at a real cell an operator resets the scene between
episodes and judges each one (:class:`OperatorEpisodes`).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from shared.tables import write_csv

if TYPE_CHECKING:
    from PIL import Image

    from robot_client.calibration import Calibration
    from robot_client.loop import LoopResult, StepRecord
    from robot_client.publish import CellPublisher, PublishConfig
    from shared.api import ActResponse
    from shared.heightmap import Heightmap
    from shared.wire import Label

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
    gif: bool = False
    """Write one GIF per episode under ``out`` (with the step pictures)."""
    gap: str = "none"
    """The twin's ``shared.sim.gaps`` condition (``--backend sim`` only; ``none``: the
    twin as the policy trained)."""
    publish: PublishConfig | None = None
    """Publish every episode to a learner (``--publish``: the cell as an actor)."""
    label: Label = "sim"
    """Who judges each step: the twin's own check (``sim``), the task's rule on the next
    heightmap (``depth``, :mod:`robot_client.depth_judge`) or the operator."""


class OperatorEpisodes:
    """At a real cell: the operator resets the scene and says whether an episode succeeded."""

    def __init__(self, stdin: IO[str], stderr: IO[str], judges: bool = True) -> None:
        """``judges``: False where the cell judges from depth (:class:`DepthEpisodes`)
        and the operator only resets the scene."""
        self.stdin = stdin
        self.stderr = stderr
        self.judges = judges

    def reset(self, seed: int | None) -> None:
        self.stderr.write("reset the scene, then press Enter: ")
        self.stderr.flush()
        self.stdin.readline()

    def started(self, hm: Any) -> None:
        pass

    def after_step(self, executed: bool, holding: bool = False, look: Any = None) -> Any:
        from robot_client.loop import StepOutcome

        if not self.judges:
            return StepOutcome(0.0, False, False)
        self.stderr.write("solved? [y/N] ")
        self.stderr.flush()
        solved = self.stdin.readline().strip().lower().startswith("y")
        return StepOutcome(1.0 if solved else 0.0, solved, solved)


def write_outputs(out: Path, result: LoopResult) -> None:
    out.mkdir(parents=True, exist_ok=True)
    write_csv(out / "steps.csv", result.steps)
    write_csv(out / "episodes.csv", result.episodes)


def write_cell(out: Path, cfg: RobotRunConfig, task_options: dict[str, object]) -> None:
    """``cell.json``: the simulated cell a run played: its task, the task options it
    resolved (the served policy's, then the command line's), and its gap with every
    setting the gap changes (``shared.sim.gaps``)."""
    import json
    from dataclasses import asdict

    from shared.sim.gaps import gap_named

    record = {
        "task": cfg.task,
        "backend": cfg.backend,
        "task_options": task_options,
        "gap": cfg.gap,
        "gap_settings": asdict(gap_named(cfg.gap)),
        "seed": cfg.seed,
        "episodes": cfg.episodes,
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "cell.json").write_text(json.dumps(record, indent=2, default=str) + "\n")


class StepPictures:
    """The ``on_step`` hook of ``--out``: each step's picture, and with ``gif`` an episode GIF.

    ``heightmaps/episodeNNN_stepMM.png`` is the heightmap the step sent to the server,
    upscaled, with the executed (or, for a no-op, the best) answer drawn, the other
    ranked answers faint, and step, action, Q, reward and executed/no-op in the caption
    (``shared.pictures``). ``episodeNNN.gif`` holds the episode's start (the first
    heightmap, no marks) and then one frame per step; an episode's GIF is written when
    the next episode begins and by :meth:`close`.
    """

    def __init__(self, out: Path, gif: bool = False, vmax: float = 0.1) -> None:
        self.out = out
        self.folder = out / "heightmaps"
        self.folder.mkdir(parents=True, exist_ok=True)
        self.gif = gif
        self.vmax = vmax
        """Top of the height scale in metres, fixed so that an episode's frames compare."""
        self.gifs: list[Path] = []
        self._episode = -1
        self._frames: list[Image.Image] = []

    def __call__(self, record: StepRecord, hm: Heightmap, answer: ActResponse) -> None:
        from shared.pictures import Mark, draw_step, step_caption

        if record.episode != self._episode:
            self._flush()
            self._episode = record.episode
            if self.gif:
                start = f"episode {record.episode}: start"
                self._frames.append(draw_step(hm, start, vmax=self.vmax))
        chosen = Mark(record.action, record.x, record.y, record.theta)
        ranked = (Mark(c.action, c.x, c.y, c.theta) for c in answer.top_k)
        others = [m for m in ranked if m != chosen]
        label = f"episode {record.episode} step {record.step}"
        caption = step_caption(label, record.action, record.q, record.reward, record.executed)
        picture = draw_step(hm, caption, chosen, others, self.vmax)
        picture.save(self.folder / f"episode{record.episode:03d}_step{record.step:02d}.png")
        if self.gif:
            self._frames.append(picture)

    def _flush(self) -> None:
        if self._frames:
            from shared.pictures import write_gif

            path = self.out / f"episode{self._episode:03d}.gif"
            self.gifs.append(write_gif(self._frames, path))
            self._frames = []

    def close(self) -> list[Path]:
        """Write the last episode's GIF; every GIF written."""
        self._flush()
        return self.gifs


def run_cell(cfg: RobotRunConfig, cal: Calibration) -> LoopResult:
    """Run ``cfg.episodes`` episodes at the cell ``cfg`` names, against its policy server.

    Raises ``CalibrationError``/``TaskConfigError`` when the simulated cell cannot be
    built from the calibration and the task options, and the device and safety errors
    of the backends when a run must stop.
    """
    from robot_client.depth_judge import DepthEpisodes
    from robot_client.loop import CellEnvironment, Episodes, LoopConfig, run_loop
    from shared.api import LabelSource
    from shared.api_client import ApiClient, ApiClientConfig

    if cfg.backend != "sim" and cfg.gap != "none":
        from shared.tasks import TaskConfigError

        raise TaskConfigError(f"--gap {cfg.gap} is a condition of the twin (--backend sim)")
    policy = ApiClient(ApiClientConfig(cfg.server))
    on_step = StepPictures(cfg.out, cfg.gif) if cfg.out is not None else None
    publisher = _cell_publisher(cfg, policy)
    observers = () if publisher is None else (publisher,)
    tracker = None if publisher is None else publisher.tracker()
    try:
        if cfg.backend == "sim":
            from robot_client.sim_backend import make_sim_cell

            served = policy.policy()
            # The scene must be the one the policy was trained in (its lattice decides where
            # objects spawn); the command line overrides single options.
            options = dict(served.task_options) if served.task == cfg.task else {}
            options.update(cfg.task_options)
            cell = make_sim_cell(cfg.task, cal, cfg.gap, **options)
            if cfg.out is not None:
                write_cell(cfg.out, cfg, options)
            try:
                max_steps = cfg.max_steps or cell.episodes.task.max_steps
                episodes: Episodes = cell.episodes
                if cfg.label == "depth":
                    episodes = DepthEpisodes(cfg.task, cell.episodes)
                env = CellEnvironment(cell.robot, cell.camera, cal, episodes, max_steps)
                result = run_loop(
                    env, policy, LoopConfig(cfg.episodes, cfg.seed), on_step, observers, tracker
                )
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
            operator = OperatorEpisodes(sys.stdin, sys.stderr, judges=cfg.label == "operator")
            judge: Episodes = operator
            if cfg.label == "depth":
                judge = DepthEpisodes(cfg.task, operator)
            source: LabelSource = "operator" if cfg.label == "operator" else "judge"
            try:
                env = CellEnvironment(robot, camera, cal, judge, cfg.max_steps or 10)
                loop = LoopConfig(cfg.episodes, cfg.seed, label_source=source)
                result = run_loop(env, policy, loop, on_step, observers, tracker)
            finally:
                realsense.stop()
    finally:
        policy.close()
        if on_step is not None:
            on_step.close()
        if publisher is not None:
            published = publisher.close()
    if publisher is not None:
        result.publish = published
    result.http_retries = policy.retries
    return result


def _cell_publisher(cfg: RobotRunConfig, policy: Any) -> CellPublisher | None:
    """The run's publisher (``--publish``), for the served model's k and patch."""
    if cfg.publish is None:
        return None
    from robot_client.publish import CellPublisher

    served = policy.policy()
    return CellPublisher(cfg.publish, served.k, served.crop_size)
