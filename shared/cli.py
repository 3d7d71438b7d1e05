"""The ``deictic`` command line: one console script, one subcommand per job.

Bad usage (unknown tasks, bad numbers, missing or broken files) exits 2 with a
one-line message on stderr, never a traceback. Heavy imports happen inside the
subcommands so ``deictic tasks`` and ``--help`` stay fast.
"""

from __future__ import annotations

import argparse
import json
import math
import signal
import sys
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, NoReturn

from shared.tasks import TASKS, TaskConfigError

if TYPE_CHECKING:
    from shared.tasks.base import Task
    from workers.evaluate import PolicyFn
    from workers.train import TrainConfig

EXIT_USAGE = 2


class UsageError(Exception):
    """A problem with what the user asked for; reported in one line, exit 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message}\n")


def _number(
    cast: Callable[[str], float], what: str, low: float, high: float = math.inf
) -> Callable[[str], Any]:
    """An argparse type: ``cast`` the text and check low <= value <= high (NaN fails)."""

    def parse(text: str) -> Any:
        try:
            v = cast(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected {what}, got {text!r}") from None
        if not low <= v <= high:
            raise argparse.ArgumentTypeError(f"expected {what}, got {v}")
        return v

    return parse


_positive_int = _number(int, "a positive integer", 1)
_non_negative_int = _number(int, "an integer >= 0", 0)
_unit_float = _number(float, "a number in [0, 1]", 0.0, 1.0)
_non_negative_float = _number(float, "a number >= 0", 0.0)


def _task_name(text: str) -> str:
    if text not in TASKS:
        raise argparse.ArgumentTypeError(f"unknown task {text!r}; known tasks: {', '.join(TASKS)}")
    return text


def _existing_file(text: str) -> Path:
    p = Path(text)
    if not p.is_file():
        raise argparse.ArgumentTypeError(f"no such file: {text}")
    return p


def _add_task_options(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--split",
        choices=("train", "test", "pose-train", "pose-test"),
        help="generalisation split (simulated tasks; default train)",
    )
    p.add_argument("--stage", type=_positive_int, help="curriculum stage (block-align: 1-8)")
    p.add_argument(
        "--robot",
        choices=("floating", "ur5"),
        help="simulated tasks: floating gripper (default) or the UR5 twin, as on the robot",
    )


def _task_options(a: argparse.Namespace) -> dict[str, object]:
    """Options for make_task from --split/--stage; refused for tasks that lack them."""
    pairs = (("split", a.split), ("stage", a.stage), ("robot", a.robot))
    opts = {k: v for k, v in pairs if v is not None}
    if opts and a.task is not None and not TASKS[a.task].simulated:
        raise UsageError(f"{a.task} takes no {' or '.join('--' + k for k in opts)}")
    return opts


def _add_device(p: argparse.ArgumentParser) -> None:
    p.add_argument("--device", default="auto", help="auto (GPU if present), cpu or cuda")
    p.add_argument("--threads", type=_positive_int, default=1, help="torch CPU threads")


def _add_train_options(t: argparse.ArgumentParser) -> None:
    """What a run learns and how: shared by ``train`` and ``learner``."""
    t.add_argument("--task", type=_task_name, required=True)
    t.add_argument("--algo", choices=("deictic", "dqn"), default="deictic")
    t.add_argument("--episodes", type=_positive_int, default=1000)
    t.add_argument("--seed", type=_non_negative_int, default=0)
    t.add_argument("--out", type=Path, default=Path("runs/default"))
    t.add_argument(
        "--k", type=int, choices=(1, 2), default=1, help="abstract-state history (Eq. 3)"
    )
    t.add_argument(
        "--eval-every", type=_non_negative_int, default=50, help="episodes between greedy evals"
    )
    t.add_argument("--eval-episodes", type=_positive_int, default=50)
    t.add_argument("--eps-start", type=_unit_float, default=1.0, help="initial exploration rate")
    t.add_argument("--prioritized", action="store_true", help="prioritized replay (0.6, 0.4, 1e-6)")
    t.add_argument("--double", action="store_true", help="double DQN targets")
    t.add_argument(
        "--value-target",
        action="store_true",
        help="targets r + gamma V'(f(s')) from a V' net trained on action-selection maxima",
    )
    t.add_argument(
        "--min-patch-height",
        type=_non_negative_float,
        default=0.0,
        help="height heuristic: skip poses whose patch is below this (m); 0 is off",
    )
    t.add_argument(
        "--hand-mask",
        action="store_true",
        help="only picks with an empty hand and places holding (no no-op effector choices)",
    )
    t.add_argument(
        "--eta",
        type=_unit_float,
        default=0.0,
        help="Q1'/Q2' hierarchy: fraction of positions Q2' examines; 0 is off",
    )
    t.add_argument(
        "--dense",
        action="store_true",
        help="exact dense evaluation of every action (rotated lattice, valid convolutions)",
    )
    t.add_argument(
        "--curriculum",
        action="store_true",
        help="advance through the task's stages (from --stage, default 1) as each is solved",
    )
    t.add_argument(
        "--stage-threshold",
        type=_unit_float,
        default=0.8,
        help="training success over the window that ends a stage",
    )
    t.add_argument(
        "--stage-window", type=_positive_int, default=100, help="episodes in that window"
    )
    t.add_argument("--last-stage", type=_positive_int, help="stop the curriculum at this stage")
    t.add_argument(
        "--stage-greedy-every",
        type=_non_negative_int,
        default=4,
        help="every n-th episode is played greedily and only those fill the window; 0: all",
    )
    t.add_argument("--no-progress", action="store_true", help="hide the progress bar")
    _add_task_options(t)
    _add_device(t)


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="deictic", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    t = sub.add_parser("train", help="train a policy and write metrics, checkpoint and curve")
    _add_train_options(t)
    from workers import distributed_cli as dcli  # light: nothing heavy at import

    dcli.add_train_distributed_args(t)
    lrn = sub.add_parser("learner", help="the central learner: trains on episodes from workers")
    _add_train_options(lrn)
    dcli.add_learner_args(lrn)
    dcli.add_worker_args(sub.add_parser("worker", help="an actor: acts for a learner over Zenoh"))

    e = sub.add_parser("eval", help="greedy rollouts; prints JSON")
    src = e.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", type=_existing_file)
    src.add_argument(
        "--policy", choices=("oracle",), help="a built-in policy instead of a checkpoint"
    )
    e.add_argument("--task", type=_task_name, help="defaults to the checkpoint's task")
    e.add_argument("--episodes", type=_positive_int, default=100)
    e.add_argument("--seed", type=_non_negative_int, default=0)
    _add_task_options(e)
    _add_device(e)

    r = sub.add_parser("render", help="write an episode GIF: scene beside the agent's heightmap")
    r.add_argument("--task", type=_task_name, required=True)
    r.add_argument("--seed", type=_non_negative_int, default=0)
    rsrc = r.add_mutually_exclusive_group()
    rsrc.add_argument("--policy", choices=("oracle",), default="oracle")
    rsrc.add_argument("--checkpoint", type=_existing_file, help="act greedily with a checkpoint")
    r.add_argument("--out", type=Path, required=True, help="the .gif to write")
    _add_task_options(r)
    _add_device(r)

    sub.add_parser("tasks", help="list the registered tasks")

    from server.cli import add_serve_parser  # light: the handler imports the server

    add_serve_parser(sub)
    from robot_client.cli import add_robot_parser  # light: the handler imports the client

    add_robot_parser(sub)
    return parser


def _train_config(a: argparse.Namespace) -> TrainConfig:
    from shared.learning.dqn import DQNConfig
    from workers.curriculum import CurriculumConfig
    from workers.train import TrainConfig

    return TrainConfig(
        task=a.task,
        algo=a.algo,
        episodes=a.episodes,
        seed=a.seed,
        out=a.out,
        k=a.k,
        eval_every=a.eval_every,
        eval_episodes=a.eval_episodes,
        device=a.device,
        threads=a.threads,
        progress=not a.no_progress,
        eps_start=a.eps_start,
        min_patch_height=a.min_patch_height,
        hand_mask=a.hand_mask,
        hierarchy_eta=a.eta,
        dense=a.dense,
        dqn=DQNConfig(prioritized=a.prioritized, double=a.double, value_target=a.value_target),
        curriculum=(
            CurriculumConfig(a.stage_threshold, a.stage_window, a.last_stage, a.stage_greedy_every)
            if a.curriculum
            else None
        ),
        task_options=_task_options(a),
    )


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM as Ctrl-C: the trainer stops after the current step and writes its outputs."""
    raise KeyboardInterrupt


def _cmd_train(a: argparse.Namespace) -> int:
    from workers.train import train

    cfg = _train_config(a)
    if a.workers:
        return _distributed(lambda: _dcli().cmd_train_workers(a, cfg))
    previous = signal.signal(signal.SIGTERM, _interrupt)  # docker stop, kill: save and exit
    try:
        res = train(cfg)
    except ValueError as err:  # bad combinations, e.g. --algo dqn --k 2
        raise UsageError(str(err)) from err
    finally:
        signal.signal(signal.SIGTERM, previous)
    summary = {
        "out": str(res.out),
        "checkpoint": str(res.checkpoint),
        **res.final_eval.to_dict(),
        "env_steps": res.env_steps,
        "updates": res.updates,
        "wall_s": round(res.wall_s, 2),
        "episodes_done": res.episodes,
        "interrupted": res.interrupted,
    }
    print(json.dumps(summary))
    return 130 if res.interrupted else 0


def _cmd_render(a: argparse.Namespace) -> int:
    from shared.abstraction import HistoryTracker
    from shared.tasks import make_task
    from workers.evaluate import oracle_policy
    from workers.render import render_episode

    if a.out.suffix.lower() != ".gif":
        raise UsageError(f"--out must name a .gif file, got {a.out}")
    task = make_task(a.task, **_task_options(a))
    try:
        if a.checkpoint is None:
            policy, k = oracle_policy(task), 1
        else:
            policy, k = _checkpoint_policy(a, task)
        res = render_episode(task, policy, HistoryTracker(k, task.crop_size), a.seed, a.out)
    finally:
        task.close()
    print(
        json.dumps(
            {"out": str(res.path), "frames": res.frames, "steps": res.steps, "success": res.success}
        )
    )
    return 0


def _checkpoint_policy(a: argparse.Namespace, task: Task) -> tuple[PolicyFn, int]:
    """The greedy policy of ``--checkpoint``, fitted to ``task``; and its k."""
    import torch

    from shared.learning.checkpoint import CheckpointError, load_model
    from shared.learning.dense import DenseDeicticQ
    from shared.learning.device import resolve_device
    from shared.learning.qmodels import ContractError, DeicticQ, ImageSpec, retarget
    from workers.evaluate import greedy_policy

    try:
        device = resolve_device(a.device)
    except ValueError as err:
        raise UsageError(str(err)) from err
    if device.type == "cpu":
        torch.set_num_threads(a.threads)
    try:
        model, meta = load_model(a.checkpoint, device)
    except CheckpointError as err:
        raise UsageError(str(err)) from err
    hm = task.reset(seed=a.seed).heightmap
    try:
        model = retarget(model, task.lattice, ImageSpec(hm.shape, hm.pixel_size, hm.origin))
    except ContractError as err:
        raise UsageError(f"{a.checkpoint} ({meta.algo}, {meta.task}): {err}") from err
    if isinstance(model, DeicticQ) and model.net.cfg.valid:
        try:
            return greedy_policy(DenseDeicticQ(model), device), meta.k  # same values, faster
        except ValueError:
            pass  # not a rotated-grid lattice: crop-and-batch it is
    return greedy_policy(model, device), meta.k


def _cmd_eval(a: argparse.Namespace) -> int:
    from shared.abstraction import HistoryTracker
    from shared.tasks import make_task
    from workers.evaluate import oracle_policy, rollout

    if a.policy == "oracle":
        if a.task is None:
            raise UsageError("--policy oracle needs --task")
        task = make_task(a.task, **_task_options(a))
        try:
            tracker = HistoryTracker(1, task.crop_size)
            result = rollout(oracle_policy(task), task, tracker, a.episodes, a.seed)
        finally:
            task.close()
    else:
        from shared.learning.checkpoint import CheckpointError, read_checkpoint

        try:
            meta = read_checkpoint(a.checkpoint)[1]
        except CheckpointError as err:
            raise UsageError(str(err)) from err
        options = _task_options(a)
        if a.task is None:
            # Same task as in training, unless told otherwise.
            a.task = meta.task
            if a.task not in TASKS:
                raise UsageError(f"checkpoint task {a.task!r} is not registered here")
        if a.task == meta.task:
            # The task as trained (e.g. its rotated lattice, where objects spawn on the
            # grid of their own orientation), with what the command line says on top.
            options = {**meta.task_options, **options}
        task = make_task(a.task, **options)
        try:
            policy, k = _checkpoint_policy(a, task)
            result = rollout(policy, task, HistoryTracker(k, task.crop_size), a.episodes, a.seed)
        finally:
            task.close()
    print(json.dumps(result.to_dict()))
    return 0


def _cmd_tasks(a: argparse.Namespace) -> int:
    width = max(len(n) for n in TASKS)
    for name, spec in TASKS.items():
        print(f"{name:<{width}}  {spec.summary}")
    return 0


def _cmd_robot(a: argparse.Namespace) -> int:
    from robot_client.cli import run_robot

    return run_robot(a)


def _cmd_serve(a: argparse.Namespace) -> int:
    from server.cli import run_serve

    return run_serve(a)


def _dcli() -> Any:
    import workers.distributed_cli as dcli

    return dcli


def _distributed(run: Callable[[], int]) -> int:
    """Run an actor-learner command; its ValueErrors are usage errors."""
    try:
        return run()
    except ValueError as err:
        raise UsageError(str(err)) from err


def _cmd_learner(a: argparse.Namespace) -> int:
    return _distributed(lambda: _dcli().cmd_learner(a, _train_config(a)))


def _cmd_worker(a: argparse.Namespace) -> int:
    return _distributed(lambda: _dcli().cmd_worker(a))


COMMANDS = {
    "train": _cmd_train,
    "eval": _cmd_eval,
    "render": _cmd_render,
    "tasks": _cmd_tasks,
    "serve": _cmd_serve,
    "robot": _cmd_robot,
    "learner": _cmd_learner,
    "worker": _cmd_worker,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``deictic`` console script."""
    args = build_parser().parse_args(argv)
    try:
        return COMMANDS[args.command](args)
    except (UsageError, TaskConfigError) as err:
        print(f"deictic {args.command}: error: {err}", file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("deictic: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
