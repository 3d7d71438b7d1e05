"""Training in one process: act epsilon-greedily, add each step, learn, evaluate.

The loop, CleanRL-readable, around the learner core (``workers.core``), a local
adder (:class:`LocalAdder`: each step into replay, one update per step) and the
run log (``workers.run_log``). The Zenoh learner drives the same core and log
with episodes from its workers instead.
"""

from __future__ import annotations

import sys
from collections import deque
from typing import NamedTuple

import numpy as np
from tqdm import tqdm

from shared import seeding
from shared.abstraction import HistoryTracker
from shared.episode import EpisodeSummary, PassiveObserver, Step, StepRecorder, run_episode
from shared.learning.action_selection import OraclePolicy
from shared.learning.replay import Transitions
from shared.tasks import Task, make_task
from workers.config import TrainConfig, TrainResult
from workers.core import LearnerCore
from workers.evaluate import EvalResult
from workers.run_log import RunLog, resume_state
from workers.run_state import save_run_state


class TrainingEpisode(NamedTuple):
    """What one training episode did."""

    summary: EpisodeSummary
    losses: list[float]
    """The loss of each update made during it."""


class LocalAdder(PassiveObserver):
    """Adds each step of an episode to the core and learns once per step."""

    def __init__(self, core: LearnerCore) -> None:
        self.core = core
        self.losses: list[float] = []

    def step(self, step: Step) -> None:
        core = self.core
        with core.sections("replay_add"):
            core.add_transitions(Transitions.of_steps([step]))
        if core.ready_to_learn():
            with core.sections("learn"):
                self.losses.append(core.step())


def play_demos(core: LearnerCore, task: Task) -> None:
    """Play the stage's ``cfg.demos`` oracle episodes into the core, then pre-train."""
    if core.cfg.demos <= 0:
        return
    policy = OraclePolicy(task, core.spec.lattice, exact=core.cfg.exact_demos)
    tracker = HistoryTracker(core.cfg.k, task.crop_size)
    for index, seed in enumerate(core.demo_seeds()):
        recorder = StepRecorder()
        run_episode(task, policy, tracker, (recorder,), seed=seed)
        core.add_demo(index, Transitions.of_steps(recorder.steps))
    core.pretrain_on_demos()


def play_episode(core: LearnerCore, task: Task, epsilon: float) -> TrainingEpisode:
    """One training episode at ``epsilon``, each step added and learned from."""
    adder = LocalAdder(core)
    seed = seeding.episode_seed(core.cfg.seed, "train", core.episodes)
    summary = run_episode(
        task,
        core.acting_policy(epsilon),
        HistoryTracker(core.cfg.k, task.crop_size),
        (adder,),
        seed=seed,
        sections=core.sections,
    )
    return TrainingEpisode(summary, adder.losses)


def open_task(core: LearnerCore) -> Task:
    """The acting task of the core's current stage."""
    task = make_task(core.cfg.task, **core.scene_options)
    task.sections = core.sections
    return task


def save(core: LearnerCore, log: RunLog) -> None:
    """The run's resumable state (``workers.run_state``)."""
    save_run_state(log.out, core.state(log=log.state(core)))


def start(cfg: TrainConfig) -> tuple[LearnerCore, RunLog]:
    """The core and run log of ``cfg``: afresh, or where a saved run stood (``resume``)."""
    saved = resume_state(cfg)
    core = LearnerCore(cfg, saved)
    log = RunLog(cfg, None if saved is None else saved.section("log"))
    log.write_settings(core.options)
    return core, log


def train(cfg: TrainConfig) -> TrainResult:
    """Train ``cfg.algo`` on ``cfg.task``; metrics, evaluations, checkpoints and curve in
    ``cfg.out``, and the state ``--resume`` continues from."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    core, log = start(cfg)
    task = open_task(core)
    try:
        play_demos(core, task)  # not in the saved state: played again, the same, on resume
        last_eval: EvalResult | None = None
        recent: deque[float] = deque(maxlen=100)
        interrupted = False
        bar = tqdm(
            total=core.budget,
            initial=core.episodes,
            desc=f"{cfg.algo} {cfg.task}",
            disable=not cfg.progress,
            unit="ep",
        )
        try:
            while core.episodes < core.budget:
                if log.solved(core.final_stage):
                    bar.write(
                        f"solved: {cfg.stop_after} validation evaluations at the final stage"
                        f" >= {cfg.stop_success} after {core.episodes} episodes; stopping",
                        file=sys.stderr,
                    )
                    break
                ep, stage = core.episodes, core.stage
                watched = core.watch.watched(ep)
                eps = core.watch.epsilon(ep, core.epsilon())
                played, losses = play_episode(core, task, eps)
                solved = played.success
                recent.append(float(solved))
                log.log_episode(
                    {
                        "episode": ep + 1,
                        "reward": played.reward,
                        "success": int(solved),
                        "epsilon": round(eps, 5),
                        "loss": f"{np.mean(losses):.6g}" if losses else "",
                        "steps": played.steps,
                        "stage": "" if stage is None else stage,
                    }
                )
                if cfg.eval_every and (ep + 1) % cfg.eval_every == 0:
                    last_eval = log.evaluate(core, ep + 1)
                switch = core.add_episode(played.score, watched)
                if switch is not None:
                    bar.write(
                        f"stage {switch.from_stage} -> {switch.to_stage} after episode "
                        f"{switch.episode} (window success {switch.window_success:.2f})",
                        file=sys.stderr,  # stdout holds the run's JSON line only
                    )
                    task.close()
                    task = open_task(core)
                    play_demos(core, task)
                postfix = {"success": f"{np.mean(recent):.2f}", "eps": f"{eps:.2f}"}
                if core.stage is not None:
                    postfix["stage"] = str(core.stage)
                if last_eval is not None:
                    postfix["greedy"] = f"{last_eval.success_rate:.2f}"
                bar.set_postfix(postfix, refresh=False)
                bar.update(1)
                if cfg.save_every and core.episodes % cfg.save_every == 0:
                    save(core, log)
        except KeyboardInterrupt:
            # Ctrl-C or SIGTERM (the CLI turns it into this): keep what was learned.
            interrupted = True
            msg = f"interrupted after {core.episodes} episodes: writing outputs"
            bar.write(msg, file=sys.stderr)  # a parent gone with stdout must not stop the save
        bar.close()
        stands = last_eval is not None and (interrupted or log.evaluated_at(core.episodes))
        if last_eval is None or not stands:  # an interrupted run stops promptly
            last_eval = log.evaluate(core, core.episodes)
        result = log.finish(core, last_eval, interrupted)
        save(core, log)  # `--resume` continues from here (with a larger budget, too)
        return result
    finally:
        task.close()
        log.close()
