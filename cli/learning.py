"""Handlers of ``deictic train`` (one process), ``eval``, ``render`` and ``tasks``."""

from __future__ import annotations

import argparse
import json
import signal
from pathlib import Path
from typing import TYPE_CHECKING

from cli.options import UsageError, shipped_checkpoint, task_options, train_config
from shared.heightmap import HeightmapContract
from shared.tasks import TASKS

if TYPE_CHECKING:
    from shared.episode import Policy
    from shared.tasks.base import Task
    from workers.evaluate import EvalResult


def _interrupt(signum: int, frame: object) -> None:
    """SIGTERM as Ctrl-C: the trainer stops after the current step and writes its outputs."""
    raise KeyboardInterrupt


def cmd_train(a: argparse.Namespace) -> int:
    from workers.train import train

    cfg = train_config(a)
    if a.workers:
        from cli.distributed import cmd_train_workers

        return cmd_train_workers(a, cfg)
    previous = signal.signal(signal.SIGTERM, _interrupt)  # docker stop, kill: save and exit
    try:
        res = train(cfg)
    except ValueError as err:  # bad combinations, e.g. --algo dqn --k 2
        raise UsageError(str(err)) from err
    finally:
        signal.signal(signal.SIGTERM, previous)
    summary = res.summary()
    print(json.dumps(summary))
    return 130 if res.interrupted else 0


def cmd_render(a: argparse.Namespace) -> int:
    from shared.abstraction import HistoryTracker
    from shared.learning.action_selection import OraclePolicy
    from shared.tasks import make_task
    from workers.render import render_episode

    if a.out.suffix.lower() != ".gif":
        raise UsageError(f"--out must name a .gif file, got {a.out}")
    task = make_task(a.task, **task_options(a))
    try:
        policy: Policy
        if a.checkpoint is None:
            policy, k = OraclePolicy(task), 1
        else:
            policy, k = checkpoint_policy(a, task)
        res = render_episode(task, policy, HistoryTracker(k, task.crop_size), a.seed, a.out)
    finally:
        task.close()
    print(
        json.dumps(
            {"out": str(res.path), "frames": res.frames, "steps": res.steps, "success": res.success}
        )
    )
    return 0


def checkpoint_policy(a: argparse.Namespace, task: Task) -> tuple[Policy, int]:
    """The greedy policy of ``--checkpoint``, fitted to ``task``; and its k."""
    import torch

    from shared.learning.action_selection import QPolicy
    from shared.learning.checkpoint import CheckpointError, load_model
    from shared.learning.configs import RefineConfig
    from shared.learning.device import resolve_device
    from shared.learning.qmodels import ContractError, retarget
    from shared.learning.spec import evaluator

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
        model = retarget(model, task.lattice, HeightmapContract.of(hm))
    except ContractError as err:
        raise UsageError(f"{a.checkpoint} ({meta.algo}, {meta.task}): {err}") from err
    refine = RefineConfig.parse(getattr(a, "refine", "off"))
    return QPolicy(evaluator(model), device, refine=refine), meta.k


def cmd_eval(a: argparse.Namespace) -> int:
    from shared.abstraction import HistoryTracker
    from shared.learning.action_selection import OraclePolicy
    from shared.tasks import make_task
    from workers.evaluate import rollout

    if a.policy is None and a.checkpoint is None:
        if a.task is None:
            raise UsageError("give --checkpoint, --policy oracle, or --task (its shipped policy)")
        a.checkpoint = shipped_checkpoint(a.task)
    if a.policy == "oracle":
        if a.task is None:
            raise UsageError("--policy oracle needs --task")
        task = make_task(a.task, **task_options(a))
        try:
            tracker = HistoryTracker(1, task.crop_size)
            result = rollout(OraclePolicy(task), task, tracker, a.episodes, a.seed, a.stream)
        finally:
            task.close()
    else:
        from shared.learning.checkpoint import CheckpointError, read_checkpoint

        try:
            meta = read_checkpoint(a.checkpoint)[1]
        except CheckpointError as err:
            raise UsageError(str(err)) from err
        options = task_options(a)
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
            policy, k = checkpoint_policy(a, task)
            tracker = HistoryTracker(k, task.crop_size)
            result = rollout(policy, task, tracker, a.episodes, a.seed, a.stream)
        finally:
            task.close()
    summary = {**result.to_dict(), "stream": a.stream, "seed": a.seed}
    if a.episodes_csv is not None:
        write_records(a.episodes_csv, result)
    print(json.dumps(summary))
    return 0


def write_records(path: Path, result: EvalResult) -> None:
    """One row per evaluation episode: reset seed, scene hash, success, steps."""
    import csv
    from dataclasses import asdict, fields

    from workers.evaluate import EpisodeRecord

    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=[fl.name for fl in fields(EpisodeRecord)])
        w.writeheader()
        w.writerows(asdict(r) for r in result.records)


def cmd_recipes(a: argparse.Namespace) -> int:
    """Print the settings ``deictic train --task T --algo A [--recipe V]`` resolves, with
    their sources, and the task's recipe variants."""
    from workers.recipes import RecipeError, resolve, variants

    try:
        cfg = resolve(a.task, a.algo, {}, variant=a.recipe)
    except RecipeError as err:
        raise UsageError(str(err)) from err
    print(json.dumps({**cfg.recipe, "variants": variants(a.task, a.algo)}, indent=1))
    return 0


def cmd_tasks(a: argparse.Namespace) -> int:
    width = max(len(n) for n in TASKS)
    for name, spec in TASKS.items():
        print(f"{name:<{width}}  {spec.summary}")
    return 0
