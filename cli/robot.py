"""``deictic robot``: its argument parser (light) and handler (imports the client).

``deictic robot --server URL --backend {ur,sim} [--robot-ip IP] --task T
--episodes N --calibration FILE [--out DIR [--gif]]`` runs the client loop against a policy server
and prints ``{"success_rate", "episodes", "mean_steps", ...}`` as JSON.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cli.options import UsageError, add_axis_options, release_options, split_name
from shared.sim.gaps import GAPS
from shared.sim.sensor import SENSORS
from shared.tasks import TASKS

if TYPE_CHECKING:
    from robot_client.run import RobotRunConfig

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
        "--split",
        type=lambda text: split_name(text, sealed=False),
        help="sim task split; final is sealed: only benchmarks/release.py unseals it",
    )
    r.add_argument(
        "--off-lattice",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="sim: objects at continuous poses and yaws (or, with --no-off-lattice, on "
        "lattice poses); default: as the served policy was trained",
    )
    add_axis_options(r, "sim", "as the served policy was trained")
    r.add_argument(
        "--sensor",
        choices=tuple(SENSORS),
        help="sim: the wrist camera's depth sensor model and per-episode calibration error "
        "(docs/sensor.md, docs/robustness.md; default none: true depth)",
    )
    r.add_argument(
        "--gap",
        choices=tuple(GAPS),
        default="none",
        help="sim: a named way the twin differs from the training simulator, the same "
        "every episode (shared/sim/gaps.py; default none)",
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
        "--out",
        type=Path,
        help="write steps.csv, episodes.csv and each step's picture (heightmap and pose) here",
    )
    r.add_argument("--gif", action="store_true", help="also write one GIF per episode under --out")
    pub = r.add_argument_group("the cell as an actor (docs/flywheel.md)")
    pub.add_argument(
        "--publish",
        metavar="ENDPOINT",
        action="append",
        help="publish every episode to the learner behind this Zenoh endpoint, e.g. "
        "tls/router:7447 (repeatable); spooled to disk until acknowledged",
    )
    pub.add_argument("--run", default="default", help="the learner's run name (its keys)")
    pub.add_argument("--cell-id", default="cell", help="this cell's stream at the learner")
    pub.add_argument(
        "--spool",
        type=Path,
        help="the cell's spool directory, kept across runs (default: ~/.deictic/spool/<cell-id>)",
    )
    pub.add_argument(
        "--label",
        choices=("sim", "ask", "depth"),
        help="who judges each step's success: the twin's own check (sim, the default on "
        "--backend sim), an operator's keypress (ask, the default on ur), or the task's "
        "rule on the next heightmap (depth: stack-3, stack-4, cube-in-mug; "
        "robot_client/depth_judge.py)",
    )
    pub.add_argument(
        "--drain-timeout",
        type=float,
        default=30.0,
        help="seconds to wait at the end for the learner to acknowledge what is spooled",
    )
    from cli.distributed import add_security

    add_security(r, router=False)
    return r


def _config(a: argparse.Namespace) -> RobotRunConfig:
    from robot_client.run import SIM_CALIBRATION, RobotRunConfig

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
    chosen = (
        ("stage", a.stage),
        ("split", a.split),
        ("off_lattice", a.off_lattice),
        ("distractors", a.distractors),
        ("objects", a.objects),
        ("size_jitter", a.size_jitter),
    )
    options = {k: v for k, v in chosen if v is not None}
    if a.sensor not in (None, "none"):  # the sensor reads the twin's stitched views
        options.update(sensor=a.sensor, observation="stitched")
    options.update(release_options(a.split, os.environ))
    if options and a.backend != "sim":
        raise UsageError(
            "--stage, --split, --[no-]off-lattice, --distractors, --objects, --size-jitter "
            "and --sensor choose the simulated scene (--backend sim)"
        )
    if a.gif and a.out is None:
        raise UsageError("--gif needs --out (the folder the GIFs go to)")
    cal = a.calibration
    if cal is None:
        if a.backend == "ur":
            raise UsageError("--backend ur needs --calibration (see calibration.example.toml)")
        cal = SIM_CALIBRATION
    if not cal.is_file():
        raise UsageError(f"no such file: {cal}")
    label = _label(a)
    publish = _publish_config(a, label)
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
        gif=a.gif,
        gap=a.gap,
        publish=publish,
        label=label,
    )


def _label(a: argparse.Namespace) -> Any:
    """``--label``, checked: who judges the episodes (``shared.wire.Label``)."""
    label = a.label or ("sim" if a.backend == "sim" else "ask")
    if label == "sim" and a.backend != "sim":
        raise UsageError("--label sim is the twin's own check: --backend sim only")
    if label == "ask" and a.backend == "sim":
        raise UsageError(
            "the twin judges its own episodes: --label sim or depth with --backend sim"
        )
    if label == "depth":
        from robot_client.depth_judge import depth_rule

        try:
            depth_rule(a.task)
        except ValueError as err:
            raise UsageError(str(err)) from None
        if a.distractors:
            raise UsageError("--label depth judges the task's objects alone: no --distractors")
    return "operator" if label == "ask" else label


def _publish_config(a: argparse.Namespace, label: Any) -> Any:
    """``--publish``'s settings, checked (None without it); ``label``: who judges."""
    if not a.publish:
        if a.spool is not None:
            raise UsageError("--spool is a setting of --publish")
        return None
    from cli.distributed import security_from
    from robot_client.publish import PublishConfig
    from shared.transport import Keys

    try:
        Keys(a.run).cell(a.cell_id)
        security = security_from(a)
    except ValueError as err:
        raise UsageError(str(err)) from None
    if a.drain_timeout < 0:
        raise UsageError(f"--drain-timeout must be >= 0, got {a.drain_timeout}")
    spool = a.spool or Path.home() / ".deictic" / "spool" / a.cell_id
    return PublishConfig(
        connect=tuple(a.publish),
        spool=spool,
        run=a.run,
        cell_id=a.cell_id,
        label=label,
        security=security,
        drain_timeout_s=a.drain_timeout,
    )


def run_robot(a: argparse.Namespace) -> int:
    """Build the cell, run the episodes, print the summary JSON."""
    from robot_client.calibration import CalibrationError, load_calibration
    from robot_client.run import run_cell, write_outputs
    from shared.tasks import TaskConfigError

    cfg = _config(a)
    try:
        cal = load_calibration(cfg.calibration)
    except CalibrationError as err:
        raise UsageError(str(err)) from None
    from robot_client.camera import CameraError
    from robot_client.robotiq import GripperError
    from robot_client.safety import MotionAborted, SafetyError
    from robot_client.ur_backend import URConnectionError
    from shared.api_client import PolicyServerError

    try:
        result = run_cell(cfg, cal)
    except (CalibrationError, TaskConfigError) as err:
        raise UsageError(str(err)) from None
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
        return _leave(EXIT_STOPPED, cfg.publish is not None)
    if cfg.out is not None:
        write_outputs(cfg.out, result)
    print(
        json.dumps({"task": cfg.task, "backend": cfg.backend, "gap": cfg.gap, **result.summary()})
    )
    return _leave(0, cfg.publish is not None)


def _leave(code: int, published: bool) -> int:
    """``code``; a run that published ends here, with its output flushed and without the
    interpreter's finalisation. The publisher has closed its zenoh session, but zenoh's
    own threads may still release Python objects a moment later; one that does so while
    the interpreter finalises aborts the process (rc -6 with the summary line still
    buffered: 1 of the 48 publishing runs of a benchmarks/flywheel.py measurement). Its
    episodes are on disk in the spool and acknowledged, or stay there for the next run."""
    if not published:
        return code
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)
