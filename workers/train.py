"""Single-process DQN training: act epsilon-greedily, store, update, evaluate greedily.

Writes into ``out``: ``metrics.csv`` (one row per episode), ``eval.csv`` (one
row per greedy evaluation), ``checkpoint.safetensors`` and ``curve.png``.
"""

from __future__ import annotations

import csv
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from shared import seeding
from shared.abstraction import HistoryTracker
from shared.episode import PassiveObserver, Step, run_episode
from shared.heightmap import HeightmapContract
from shared.learning.checkpoint import CheckpointMeta, save_checkpoint
from shared.learning.device import resolve_device
from shared.learning.dqn import DQN, DQNConfig, linear_epsilon
from shared.learning.networks import ConvConfig
from shared.learning.policy import QPolicy
from shared.learning.prioritized import PrioritizedReplay
from shared.learning.qmodels import FlatQ, QFunction, retarget
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import ModelSpec, evaluator, trainable
from shared.learning.value import ValueNet
from shared.tasks import Task, make_task
from workers.curriculum import Curriculum, CurriculumConfig
from workers.curves import plot_training_curve
from workers.evaluate import EvalResult, rollout

METRICS_FIELDS = ("episode", "reward", "success", "epsilon", "loss", "steps", "stage")
EVAL_EPISODE_FIELDS = ("episode", "stage", "seed", "scene_hash", "success", "steps")
"""eval_episodes.csv: every evaluation episode, for audits (which scenes, which result)."""
EVAL_FIELDS = ("episode", "stage", "greedy_success", "mean_steps", "env_steps", "updates", "wall_s")


@dataclass(frozen=True)
class TrainConfig:
    """One training run."""

    task: str
    """Registered task name."""
    algo: str = "deictic"
    """'deictic' (Q' over deictic patches) or 'dqn' (flat dueling baseline)."""
    episodes: int = 1000
    """Training episodes; epsilon decays linearly over all of them."""
    seed: int = 0
    """Every random stream of the run derives from it (shared.seeding): training and
    validation episodes, exploration, replay sampling, network init, the workers."""
    out: Path = Path("runs/default")
    """Output directory."""
    k: int = 1
    """History length of the abstract state (Eq. 3)."""
    eps_start: float = 1.0
    """Initial exploration rate."""
    eps_end: float = 0.1
    """Final exploration rate."""
    eval_every: int = 50
    """Episodes between greedy evaluations; 0 evaluates only at the end."""
    eval_episodes: int = 50
    """Episodes per greedy evaluation: the same validation-stream scenes each time."""
    device: str = "auto"
    """'auto', 'cpu' or 'cuda'."""
    threads: int = 1
    """torch intra-op threads on the CPU."""
    progress: bool = True
    """Show a progress bar."""
    min_patch_height: float = 0.0
    """Height heuristic (§4): skip poses whose patch is lower than this everywhere; 0 is off."""
    hierarchy_eta: float = 0.0
    hand_mask: bool = False
    """Only picks with an empty hand and places with a full one (qmodels.hand_keep)."""
    """Q1'/Q2' hierarchy (§4): fraction of positions Q2' examines; 0 is off."""
    dense: bool = False
    """Score every action with exact dense evaluation (deictic on a simulated task): the
    task gets a rotated lattice and Q' valid convolutions (shared.learning.dense)."""
    curriculum: CurriculumConfig | None = None
    """Advance through the task's stage table (from ``stage``, default 1) as stages are solved."""
    task_options: Mapping[str, Any] = field(default_factory=dict)
    """Task config overrides, e.g. split and stage of a simulated task."""
    dqn: DQNConfig = field(default_factory=DQNConfig)
    conv: ConvConfig = field(default_factory=ConvConfig)


@dataclass(frozen=True)
class TrainResult:
    """Where a run wrote its outputs, and how it ended."""

    out: Path
    checkpoint: Path
    final_eval: EvalResult
    env_steps: int
    updates: int
    wall_s: float
    episodes: int = 0
    """Training episodes completed."""
    interrupted: bool = False
    """Ctrl-C or SIGTERM ended the run before ``episodes`` of the config."""


def train(cfg: TrainConfig) -> TrainResult:
    """Train ``cfg.algo`` on ``cfg.task`` and write metrics, checkpoint and curve."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    run = Trainer(cfg)
    try:
        return run.train()
    finally:
        run.close()


class Trainer:
    """The state of one training run: tasks, model, replay, logs, curriculum stage.

    :meth:`train` runs it in one process. The Zenoh learner (``workers.learner``)
    drives the same state through its public methods, with ``act=False``: it
    never opens a task to act in, because its episodes come from the workers.
    """

    def __init__(self, cfg: TrainConfig, act: bool = True) -> None:
        self.cfg = cfg
        self.acts = act
        self.t0 = time.perf_counter()
        self.episodes_done = 0
        """Training episodes completed (what the checkpoint records)."""
        self.interrupted = False
        """Whether Ctrl-C or SIGTERM ended the run early."""
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(seeding.int_seed(cfg.seed, "init"))
        self.explore_rng = seeding.generator(cfg.seed, "explore")
        """Exploration draws (and nothing else)."""
        self.replay_rng = seeding.generator(cfg.seed, "replay")
        """Replay sampling and V' batches."""
        self.options = dict(cfg.task_options)
        self.conv = cfg.conv
        if cfg.dense:
            if cfg.algo != "deictic" or cfg.hierarchy_eta > 0:
                raise ValueError("dense evaluation is for deictic Q' without the hierarchy")
            self.options["rotated_lattice"] = True
            self.conv = replace(cfg.conv, valid=True)
        self.task: Task | None = None
        self.eval_task: Task | None = None
        self.curriculum: Curriculum | None = None
        self._open_tasks()
        task = self._any_task()
        if cfg.curriculum is not None:
            stages = getattr(task, "stages", None)
            if stages is None:
                raise ValueError(f"{cfg.task} has no curriculum stages to advance through")
            if "stage" not in self.options:
                self.options["stage"] = 1
                self._open_tasks()
                task = self._any_task()
            last = cfg.curriculum.last_stage or len(stages)
            if not 1 <= last <= len(stages):
                raise ValueError(f"{cfg.task} has stages 1-{len(stages)}, not a last stage {last}")
            self.curriculum = Curriculum(int(self.options["stage"]), last, cfg.curriculum)
        first = task.reset(seed=seeding.episode_seed(cfg.seed, "train", 0))
        self.spec = ModelSpec(
            cfg.algo,
            task.lattice,
            HeightmapContract.of(first.heightmap),
            task.crop_size,
            cfg.k,
            self.conv,
            cfg.min_patch_height,
            cfg.hierarchy_eta,
            cfg.hand_mask,
        )
        """What the model is: the checkpoint and the weights messages carry it."""
        value = ValueNet(cfg.k, task.crop_size, cfg.conv) if cfg.dqn.value_target else None
        self.dqn: DQN = DQN(evaluator(self.spec.build()), cfg.dqn, self.device, value)
        self.replay: ReplayBuffer = self._new_replay()
        self.tracker: HistoryTracker = HistoryTracker(cfg.k, task.crop_size)
        self.ep_rows: list[dict[str, float | int | str]] = []
        self.eval_rows: list[dict[str, float | int | str]] = []
        # Rows reach disk as they are made, so an interrupted run keeps its log.
        self.out: Path = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._metrics: _CsvLog = _CsvLog(self.out / "metrics.csv", METRICS_FIELDS)
        self._evals: _CsvLog = _CsvLog(self.out / "eval.csv", EVAL_FIELDS)
        self._eval_episodes = _CsvLog(self.out / "eval_episodes.csv", EVAL_EPISODE_FIELDS)
        self.env_steps: int = 0

    def _any_task(self) -> Task:
        task = self.task or self.eval_task
        assert task is not None
        return task

    def _open_tasks(self) -> None:
        self._close_tasks()
        if self.acts:
            self.task = make_task(self.cfg.task, **self.options)
        self.eval_task = make_task(self.cfg.task, **self.options)

    def _close_tasks(self) -> None:
        for t in (self.task, self.eval_task):
            if t is not None:
                t.close()
        self.task = self.eval_task = None

    def close(self) -> None:
        """Release the tasks' physics clients and close the logs."""
        self._close_tasks()
        logs = ("_metrics", "_evals", "_eval_episodes")
        for log in (getattr(self, name, None) for name in logs):
            if log is not None:
                log.close()

    def _new_replay(self) -> ReplayBuffer:
        d, hm_shape = self.cfg.dqn, self.spec.heightmap.shape
        crop = self.spec.crop_size
        held = (crop, crop) if self.cfg.k == 2 else None
        if d.prioritized:
            return PrioritizedReplay(
                d.buffer_size, hm_shape, held, d.per_alpha, d.per_beta, d.per_eps
            )
        return ReplayBuffer(d.buffer_size, hm_shape, held)

    @property
    def stage(self) -> int | str:
        return (
            self.curriculum.stage if self.curriculum is not None else self.options.get("stage", "")
        )

    @property
    def lattice_size(self) -> int:
        return self.spec.lattice.size

    def ready_to_learn(self) -> bool:
        """Replay holds enough transitions for the first update."""
        d = self.cfg.dqn
        return len(self.replay) >= max(d.learning_starts, d.batch_size)

    def learn(self) -> float:
        """One update from replay; returns its loss."""
        return self.dqn.learn(self.replay, self.replay_rng).loss

    def count_env_steps(self, n: int) -> None:
        """``n`` more environment steps went into replay (from any actor)."""
        self.env_steps += n

    def restore_counters(self, updates: int, env_steps: int) -> None:
        """Continue the counts of a resumed run."""
        self.dqn.updates = updates
        self.env_steps = env_steps

    def log_episode(self, row: Mapping[str, float | int | str]) -> None:
        """One training episode's row of ``metrics.csv``."""
        self.ep_rows.append(dict(row))
        self._metrics.write(row)

    def policy(self) -> QFunction:
        """The online Q-function (what a checkpoint holds)."""
        return trainable(self.dqn.online)

    def checkpoint_meta(self, episodes: int | None = None) -> CheckpointMeta:
        """The checkpoint metadata of the model as it is now."""
        return CheckpointMeta(
            spec=self.spec,
            task=self.cfg.task,
            step=self.dqn.updates,
            episodes=self.episodes_done if episodes is None else episodes,
            task_options=dict(self.options),
        )

    def evaluate(self, episode: int) -> EvalResult:
        """Greedy success on the evaluation scenes; logged to ``eval.csv``."""
        assert self.eval_task is not None
        res = rollout(
            QPolicy(self.dqn.online, self.device),
            self.eval_task,
            HistoryTracker(self.cfg.k, self.eval_task.crop_size),
            self.cfg.eval_episodes,
            self.cfg.seed,
            stream="validation",
        )
        for r in res.records:
            self._eval_episodes.write({"episode": episode, "stage": self.stage, **asdict(r)})
        row: dict[str, float | int | str] = {
            "episode": episode,
            "stage": self.stage,
            "greedy_success": res.success_rate,
            "mean_steps": res.mean_steps,
            "env_steps": self.env_steps,
            "updates": self.dqn.updates,
            "wall_s": round(time.perf_counter() - self.t0, 3),
        }
        self.eval_rows.append(row)
        self._evals.write(row)
        return res

    def episode(self, eps: float) -> tuple[float, bool, list[float], int]:
        """One epsilon-greedy training episode; returns (return, solved, losses, steps)."""
        task = self.task
        assert task is not None, "this trainer does not act"
        hook = self.dqn.selection_hook(self.replay_rng)
        policy = QPolicy(self.dqn.online, self.device, eps, self.explore_rng, on_q=hook)
        adder = _ReplayAdder(self)
        seed = seeding.episode_seed(self.cfg.seed, "train", self.episodes_done)
        summary = run_episode(task, policy, self.tracker, (adder,), seed=seed)
        return summary.reward, summary.success, adder.losses, summary.steps

    def advance(self, stage: int) -> None:
        """Move to curriculum ``stage``: new lattice, same Q' weights, fresh replay.

        Replay is emptied because stored action indices belong to the old lattice.
        """
        self.options["stage"] = stage
        self._open_tasks()
        task = self._any_task()
        image = self.spec.heightmap  # the workspace grid does not change with the stage
        self.spec = self.spec.on(task.lattice, image)
        online = trainable(self.dqn.online)
        model: QFunction
        if isinstance(online, FlatQ):
            model = online.with_new_head(task.lattice)
        else:
            model = retarget(online, task.lattice, image)
        value = None if self.dqn.value is None else self.dqn.value.net  # V' is lattice-free
        self.dqn = DQN(evaluator(model), self.cfg.dqn, self.device, value, self.dqn.updates)
        self.replay = self._new_replay()

    def train(self) -> TrainResult:
        cfg = self.cfg
        recent: deque[float] = deque(maxlen=100)
        bar = tqdm(
            range(cfg.episodes), desc=f"{cfg.algo} {cfg.task}", disable=not cfg.progress, unit="ep"
        )
        last_eval: EvalResult | None = None
        self.episodes_done = 0
        try:
            for ep in bar:
                eps = linear_epsilon(cfg.eps_start, cfg.eps_end, ep / max(cfg.episodes - 1, 1))
                cur = None if self.curriculum is None else self.curriculum.cfg
                watched = cur is not None and cur.watches(ep)
                if watched and cur is not None and cur.greedy_every > 0:
                    eps = 0.0  # a greedy episode the curriculum watches
                stage = self.stage
                total, solved, losses, steps = self.episode(eps)
                recent.append(float(solved))
                row: dict[str, float | int | str] = {
                    "episode": ep + 1,
                    "reward": total,
                    "success": int(solved),
                    "epsilon": round(eps, 5),
                    "loss": f"{np.mean(losses):.6g}" if losses else "",
                    "steps": steps,
                    "stage": stage,
                }
                self.log_episode(row)
                if cfg.eval_every and (ep + 1) % cfg.eval_every == 0:
                    last_eval = self.evaluate(ep + 1)
                if self.curriculum is not None and watched:
                    switch = self.curriculum.record(ep + 1, solved)
                    if switch is not None:
                        bar.write(
                            f"stage {switch.from_stage} -> {switch.to_stage} after episode "
                            f"{switch.episode} (window success {switch.window_success:.2f})"
                        )
                        self.advance(switch.to_stage)
                postfix = {"success": f"{np.mean(recent):.2f}", "eps": f"{eps:.2f}"}
                if self.curriculum is not None:
                    postfix["stage"] = str(self.curriculum.stage)
                if last_eval is not None:
                    postfix["greedy"] = f"{last_eval.success_rate:.2f}"
                bar.set_postfix(postfix, refresh=False)
                self.episodes_done = ep + 1
        except KeyboardInterrupt:
            # Ctrl-C or SIGTERM (the CLI turns it into this): keep what was learned.
            self.interrupted = True
            bar.write(f"interrupted after {self.episodes_done} episodes: writing outputs")
        bar.close()
        if self.interrupted and last_eval is not None:
            pass  # stop promptly: the last greedy evaluation stands
        elif not self.eval_rows or self.eval_rows[-1]["episode"] != self.episodes_done:
            last_eval = self.evaluate(self.episodes_done)
        assert last_eval is not None
        return self.finish(last_eval)

    def finish(self, last_eval: EvalResult) -> TrainResult:
        """Write checkpoint, stages and curve; the run's result."""
        cfg = self.cfg
        out = self.out
        switches = [] if self.curriculum is None else self.curriculum.switches
        if self.curriculum is not None:
            _write_csv(
                out / "stages.csv",
                ("episode", "from_stage", "to_stage", "window_success"),
                [asdict(s) for s in switches],
            )
        ckpt = out / "checkpoint.safetensors"
        save_checkpoint(ckpt, self.policy(), self.checkpoint_meta())
        plot_training_curve(
            out / "curve.png",
            f"{cfg.algo} on {cfg.task} (seed {cfg.seed})",
            [int(r["episode"]) for r in self.ep_rows],
            [float(r["success"]) for r in self.ep_rows],
            [int(r["episode"]) for r in self.eval_rows],
            [float(r["greedy_success"]) for r in self.eval_rows],
            switches=[s.episode for s in switches],
        )
        wall = time.perf_counter() - self.t0
        return TrainResult(
            out,
            ckpt,
            last_eval,
            self.env_steps,
            self.dqn.updates,
            wall,
            self.episodes_done,
            self.interrupted,
        )


class _ReplayAdder(PassiveObserver):
    """Stores each step in the trainer's replay and learns from it (one update a step)."""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer
        self.losses: list[float] = []

    def step(self, step: Step) -> None:
        t = self.trainer
        t.replay.add(Transitions.of_steps([step]))
        t.count_env_steps(1)
        if t.ready_to_learn():
            self.losses.append(t.learn())


class _CsvLog:
    """A CSV file written row by row and flushed, so nothing is lost if the run stops."""

    def __init__(self, path: Path, fields: tuple[str, ...]) -> None:
        self._file = open(path, "w", newline="")  # noqa: SIM115 (closed by close())
        self._writer = csv.DictWriter(self._file, fieldnames=fields)
        self._writer.writeheader()
        self._file.flush()

    def write(self, row: Mapping[str, object]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _write_csv(path: Path, fields: tuple[str, ...], rows: Sequence[Mapping[str, object]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
