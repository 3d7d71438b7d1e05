"""The ``deictic`` command line: one console script, one subcommand per job.

Bad usage (unknown tasks, bad numbers, missing or broken files) exits 2 with a
one-line message on stderr, never a traceback. Heavy imports happen inside the
subcommands so ``deictic tasks`` and ``--help`` stay fast.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Sequence
from pathlib import Path

from cli import distributed as dcli
from cli import learning
from cli.options import (
    EXIT_USAGE,
    Parser,
    UsageError,
    add_device,
    add_recipe_option,
    add_refine,
    add_task_options,
    add_train_options,
    existing_file,
    non_negative_int,
    positive_int,
    stream_name,
    task_name,
)
from cli.robot import add_robot_parser, run_robot
from cli.router import add_router_parser, cmd_router
from cli.serve import add_serve_parser, run_serve
from shared.procfs import keep_freed_memory
from shared.tasks import TaskConfigError


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="deictic", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=Parser)

    t = sub.add_parser("train", help="train a policy and write metrics, checkpoint and curve")
    add_train_options(t)
    dcli.add_train_distributed_args(t)
    lrn = sub.add_parser("learner", help="the central learner: trains on episodes from workers")
    add_train_options(lrn)
    dcli.add_learner_args(lrn)
    dcli.add_worker_args(sub.add_parser("worker", help="an actor: acts for a learner over Zenoh"))

    e = sub.add_parser("eval", help="greedy rollouts; prints JSON")
    src = e.add_mutually_exclusive_group()
    src.add_argument(
        "--checkpoint", type=existing_file, help="default: the policy shipped for --task"
    )
    src.add_argument(
        "--policy", choices=("oracle",), help="a built-in policy instead of a checkpoint"
    )
    e.add_argument("--task", type=task_name, help="defaults to the checkpoint's task")
    e.add_argument("--episodes", type=positive_int, default=100)
    e.add_argument("--seed", type=non_negative_int, default=0, help="root of the episode seeds")
    e.add_argument(
        "--stream",
        type=stream_name,
        default="test",
        help="episode seed stream: train, validation or test (docs/evaluation.md); test: "
        "held-out scenes; final is sealed",
    )
    e.add_argument("--episodes-csv", type=Path, help="write each episode's seed, scene, result")
    add_task_options(e)
    add_refine(e)
    add_device(e)

    r = sub.add_parser("render", help="write an episode GIF: scene beside the agent's heightmap")
    r.add_argument("--task", type=task_name, required=True)
    r.add_argument("--seed", type=non_negative_int, default=0)
    rsrc = r.add_mutually_exclusive_group()
    rsrc.add_argument("--policy", choices=("oracle",), default="oracle")
    rsrc.add_argument("--checkpoint", type=existing_file, help="act greedily with a checkpoint")
    r.add_argument("--out", type=Path, required=True, help="the .gif to write")
    add_task_options(r)
    add_device(r)

    sub.add_parser("tasks", help="list the registered tasks")
    rc = sub.add_parser("recipes", help="print the settings a task's training recipe resolves")
    rc.add_argument("--task", type=task_name, required=True)
    rc.add_argument("--algo", choices=("deictic", "dqn"), default="deictic")
    add_recipe_option(rc)

    add_serve_parser(sub)
    add_robot_parser(sub)
    add_router_parser(sub)
    return parser


COMMANDS: dict[str, Callable[[argparse.Namespace], int]] = {
    "train": learning.cmd_train,
    "eval": learning.cmd_eval,
    "render": learning.cmd_render,
    "tasks": learning.cmd_tasks,
    "recipes": learning.cmd_recipes,
    "serve": run_serve,
    "robot": run_robot,
    "learner": dcli.cmd_learner,
    "worker": dcli.cmd_worker,
    "router": cmd_router,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``deictic`` console script."""
    args = build_parser().parse_args(argv)
    # Dense passes, refinement and crop batches allocate tens of MB per decision; with
    # glibc's defaults each is mapped anew (page faults: half an eval's CPU at 2.5 mm).
    keep_freed_memory()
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
