"""Single-process DQN training: act epsilon-greedily, store, update, evaluate greedily.

Writes into ``out``: ``metrics.csv`` (one row per episode), ``eval.csv`` (one
row per greedy evaluation), ``checkpoint.safetensors`` and ``curve.png``.
"""

from __future__ import annotations

import csv
import json
import os
import sys
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from tqdm import tqdm

from shared import __version__, seeding
from shared.abstraction import HistoryTracker
from shared.episode import PassiveObserver, Step, run_episode
from shared.learning.checkpoint import CheckpointMeta, save_checkpoint
from shared.learning.dense import dense_network
from shared.learning.device import resolve_device
from shared.learning.dqn import DQN, DQNConfig, linear_epsilon
from shared.learning.networks import ConvConfig
from shared.learning.policy import OraclePolicy, QPolicy
from shared.learning.prioritized import PrioritizedReplay
from shared.learning.qmodels import FlatQ, QFunction, retarget
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import ModelSpec, evaluator, trainable
from shared.learning.value import ValueNet
from shared.profiling import OFF, Sections
from shared.tasks import Task, TaskLayout, make_task, task_layout
from workers.curriculum import Curriculum, CurriculumConfig
from workers.curves import plot_training_curve
from workers.evaluate import EvalResult, rollout
from workers.learner_state import Counters, load_replay, load_state, save_replay, save_state

METRICS_FIELDS = ("episode", "reward", "success", "epsilon", "loss", "steps", "stage")
DEMO_INDEX = 1 << 40
"""Demonstration episodes take training-stream seeds from this index on (training
episodes count from 0, so the two never share a start state in practice)."""
PROGRESS_FILE = "progress.json"
"""What a resumed run continues from (with PROGRESS_STATE and PROGRESS_REPLAY)."""
PROGRESS_STATE = "progress_state.safetensors"
PROGRESS_REPLAY = "progress_replay.npz"
"""Compressed (about 10 MB for a full block-align buffer): small enough to commit."""
BEST_FILE = "best.safetensors"
"""The model of the best validation evaluation (``Trainer._keep_if_best``)."""
EVAL_EPISODE_FIELDS = ("episode", "stage", "seed", "scene_hash", "success", "steps")
"""eval_episodes.csv: every evaluation episode, for audits (which scenes, which result)."""
EVAL_FIELDS = ("episode", "stage", "greedy_success", "mean_steps", "env_steps", "updates", "wall_s")


def _recorded(settings: dict[str, Any], name: str) -> tuple[bool, Any]:
    """(found, value) of dotted setting ``name`` in a settings.json record, also where an
    older run recorded its config as one setting (``dqn.demo`` for ``dqn.demo.margin``)."""
    if name in settings:
        return True, settings[name]["value"]
    head, _, leaf = name.rpartition(".")
    while head:
        if head in settings:
            value = settings[head]["value"]
            for key in leaf.split("."):
                if not isinstance(value, dict) or key not in value:
                    return False, None
                value = value[key]
            return True, value
        head, _, rest = head.rpartition(".")
        leaf = f"{rest}.{leaf}"
    return False, None


RESUME_MAY_CHANGE = frozenset(
    {"episodes", "eval_every", "eval_episodes", "save_every", "stop_after", "stop_success"}
)
"""Settings a resumed run may change (``Trainer._check_resumed_settings``)."""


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
    task gets a rotated lattice, and Q' valid convolutions on the smallest patch at least
    the task's crop that they see whole (shared.learning.dense.dense_network)."""
    symmetric: bool = False
    """Gripper symmetry: Q' exactly invariant to a half turn of its patch, the same grasp
    (sets ``conv.symmetric``; shared.learning.networks)."""
    fovea: int = 0
    """m >= 2: Q' also sees a foveated patch, m times the context at 1/m the resolution
    (sets ``conv.fovea``; shared.learning.networks); 0: off."""
    curriculum: CurriculumConfig | None = None
    """Advance through the task's stage table (from ``stage``, default 1) as stages are solved."""
    task_options: Mapping[str, Any] = field(default_factory=dict)
    """Task config overrides, e.g. split and stage of a simulated task."""
    dqn: DQNConfig = field(default_factory=DQNConfig)
    conv: ConvConfig = field(default_factory=ConvConfig)
    resume: bool = False
    """Continue the run in ``out`` from its last saved progress (``progress.json`` and
    the state beside it), exactly where it stood; without it a run starts afresh."""
    save_every: int = 100
    """Training episodes between saves of the resumable progress (and at the end)."""
    demos: int = 0
    """Oracle demonstration episodes played at the start of each stage, kept in their
    own replay and learned from with DQfD's large-margin loss (0: none)."""
    demo_pretrain: int = 0
    """Updates on the demonstrations alone before acting (DQfD's pre-training)."""
    stop_after: int = 0
    """Early stop: end the run once this many consecutive validation evaluations at the
    final stage (the curriculum's last, or the task's own without one) reached
    ``stop_success``; 0 runs the whole budget. Chosen on validation episodes only."""
    stop_success: float = 0.95
    """Validation success that counts towards ``stop_after``."""
    recipe: Mapping[str, Any] = field(default_factory=dict)
    """The resolved settings with the source of each (workers.recipes); written to
    settings.json. Empty for a config built in code."""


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
    best: Path | None = None
    """The policy chosen on validation episodes (``best.safetensors``)."""
    solved: bool = False
    """The early stop (``stop_after``) ended the run before its budget."""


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
        self.conv = replace(cfg.conv, symmetric=True) if cfg.symmetric else cfg.conv
        if cfg.fovea:
            self.conv = replace(self.conv, fovea=cfg.fovea)
        if cfg.dense:
            if cfg.algo != "deictic" or cfg.hierarchy_eta > 0:
                raise ValueError("dense evaluation is for deictic Q' without the hierarchy")
            self.options["rotated_lattice"] = True
        self.sections: Sections = OFF
        """Where a training step's time goes, when :meth:`profile` turned it on."""
        self.task: Task | None = None
        self.eval_task: Task | None = None
        self.curriculum: Curriculum | None = None
        self.out: Path = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        saved = self._saved_progress()
        if saved is not None:
            self._check_resumed_settings()
            self.options = dict(saved["options"])  # the stage (and patch) it had reached
            # Rows logged after the last save (a run killed between saves) are done again.
            for name in ("metrics.csv", "eval.csv", "eval_episodes.csv"):
                _keep_rows_until(self.out / name, int(saved["episodes_done"]))
        layout = task_layout(cfg.task, **self.options)
        if cfg.dense:
            self.conv, crop = dense_network(self.conv, layout.crop_size)
            if crop != layout.crop_size:
                # The task's patch is what Q' sees, the height heuristic tests and
                # the checkpoint declares; task_options carry it to eval and server.
                self.options["crop_size"] = crop
        if cfg.curriculum is not None:
            stages = layout.stages
            if stages is None:
                raise ValueError(f"{cfg.task} has no curriculum stages to advance through")
            self.options.setdefault("stage", 1)
            last = cfg.curriculum.last_stage or len(stages)
            if not 1 <= last <= len(stages):
                raise ValueError(f"{cfg.task} has stages 1-{len(stages)}, not a last stage {last}")
            self.curriculum = Curriculum(int(self.options["stage"]), last, cfg.curriculum)
            self._stage_conditions()
        self._open_tasks()
        layout = self.layout
        self.spec = ModelSpec(
            cfg.algo,
            layout.lattice,
            layout.heightmap,
            layout.crop_size,
            cfg.k,
            self.conv,
            cfg.min_patch_height,
            cfg.hierarchy_eta,
            cfg.hand_mask,
        )
        """What the model is: the checkpoint and the weights messages carry it."""
        value = ValueNet(cfg.k, layout.crop_size, cfg.conv) if cfg.dqn.value_target else None
        self.dqn: DQN = DQN(evaluator(self.spec.build()), cfg.dqn, self.device, value)
        self.replay: ReplayBuffer = self._new_replay()
        self.demo_replay: ReplayBuffer | None = None
        """Oracle demonstrations of the current stage (never overwritten), or None."""
        self.tracker: HistoryTracker = HistoryTracker(cfg.k, layout.crop_size)
        self.ep_rows: list[dict[str, float | int | str]] = []
        self.eval_rows: list[dict[str, float | int | str]] = []
        # Rows reach disk as they are made, so an interrupted run keeps its log.
        again = saved is not None
        self._metrics: _CsvLog = _CsvLog(self.out / "metrics.csv", METRICS_FIELDS, again)
        self._evals: _CsvLog = _CsvLog(self.out / "eval.csv", EVAL_FIELDS, again)
        self._eval_episodes = _CsvLog(self.out / "eval_episodes.csv", EVAL_EPISODE_FIELDS, again)
        self._write_settings()
        self.best_key: tuple[int, float] | None = None
        """(stage, validation success) of the best evaluation so far."""
        self.demo_steps = 0
        """Environment steps spent on demonstrations (not counted in env_steps)."""
        self.env_steps: int = 0
        if saved is not None:
            self._restore(saved)  # before: a resumed run's counts and clock go on
        self.play_demos()

    def _stage_conditions(self) -> None:
        """The curriculum's spawn condition for the current stage, in the task options
        (training, validation, the checkpoint and the workers all read them there)."""
        cur = self.curriculum
        if cur is not None and cur.cfg.off_lattice(int(self.options["stage"])):
            self.options["off_lattice"] = True

    def _write_settings(self) -> None:
        """settings.json: what this run resolved, so it can be audited and repeated."""
        cfg = self.cfg
        doc = {
            "task": cfg.task,
            "algo": cfg.algo,
            "seed": cfg.seed,
            "task_options": dict(self.options),
            "recipe": dict(cfg.recipe),
            "code_version": __version__,
        }
        (self.out / "settings.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")

    def _check_resumed_settings(self) -> None:
        """A resumed run must learn as it did: ValueError naming each setting whose
        value differs from the one in its ``settings.json`` (budget, evaluation and the
        early stop may change; a setting the run's code did not have yet is new)."""
        path = self.out / "settings.json"
        if not self.cfg.recipe or not path.is_file():
            return
        before = json.loads(path.read_text()).get("recipe", {}).get("settings", {})
        now = json.loads(json.dumps(self.cfg.recipe.get("settings", {}), default=str))
        changed = []
        for name, entry in now.items():
            if name in RESUME_MAY_CHANGE:
                continue
            found, old = _recorded(before, name)
            if not found:
                continue
            new = entry["value"]
            if isinstance(old, dict) and isinstance(new, dict):  # a config that gained fields
                new = {k: v for k, v in new.items() if k in old}
            if old != new:
                changed.append(f"{name} (the run had {old!r}, now {new!r})")
        if changed:
            raise ValueError(
                f"cannot resume {self.out}: its settings differ: {'; '.join(changed)}. "
                "Give the run's values back (flags override the recipe), or start afresh"
            )

    def _open_tasks(self) -> None:
        """The layout of the current stage; the acting task (in one process). The
        evaluation task opens when first needed (:meth:`evaluate`)."""
        self._close_tasks()
        self.layout: TaskLayout = task_layout(self.cfg.task, **self.options)
        if self.acts:
            self.task = make_task(self.cfg.task, **self.options)
            self.task.sections = self.sections  # type: ignore[attr-defined]

    def _evaluation_task(self) -> Task:
        if self.eval_task is None:
            self.eval_task = make_task(self.cfg.task, **self.options)
        return self.eval_task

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
                d.buffer_size, hm_shape, held, d.per_alpha, d.per_beta, d.per_eps, d.replay_maps
            )
        return ReplayBuffer(d.buffer_size, hm_shape, held, d.replay_maps)

    @property
    def stage(self) -> int | str:
        return (
            self.curriculum.stage if self.curriculum is not None else self.options.get("stage", "")
        )

    @property
    def lattice_size(self) -> int:
        return self.spec.lattice.size

    def _modules(self) -> tuple[dict[str, torch.nn.Module], dict[str, torch.optim.Optimizer]]:
        dqn = self.dqn
        modules: dict[str, torch.nn.Module] = {
            "online": trainable(dqn.online),
            "target": trainable(dqn.target),
        }
        optimizers: dict[str, torch.optim.Optimizer] = {"q": dqn.optimizer}
        if dqn.value is not None:
            modules["value"] = dqn.value.net
            optimizers["value"] = dqn.value.optimizer
        return modules, optimizers

    def save_progress(self) -> None:
        """Write what :attr:`TrainConfig.resume` continues from: weights, optimizers,
        replay, random streams, curriculum and counters, each file atomically."""
        counters = Counters(
            updates=self.dqn.updates,
            episodes=self.episodes_done,
            env_steps=self.env_steps,
            stage=self.stage if isinstance(self.stage, int) else None,
            epsilon=0.0,
            weights_version=0,
        )
        modules, optimizers = self._modules()
        save_state(self.out / PROGRESS_STATE, modules, optimizers, counters)
        save_replay(self.out / PROGRESS_REPLAY, self.replay.state_dict(), counters)
        doc = {
            "episodes_done": self.episodes_done,
            "env_steps": self.env_steps,
            "updates": self.dqn.updates,
            "options": self.options,
            "curriculum": None if self.curriculum is None else self.curriculum.state(),
            "rng": {
                "explore": self.explore_rng.bit_generator.state,
                "replay": self.replay_rng.bit_generator.state,
            },
            "best_key": self.best_key,
            "wall_s": round(time.perf_counter() - self.t0, 3),
        }
        tmp = self.out / (PROGRESS_FILE + ".tmp")
        tmp.write_text(json.dumps(doc, default=str) + "\n")
        os.replace(tmp, self.out / PROGRESS_FILE)

    def _saved_progress(self) -> dict[str, Any] | None:
        path = self.out / PROGRESS_FILE
        if not self.cfg.resume or not path.is_file():
            return None
        doc: dict[str, Any] = json.loads(path.read_text())
        return doc

    def _restore(self, saved: dict[str, Any]) -> None:
        state = load_state(self.out / PROGRESS_STATE)
        modules, optimizers = self._modules()
        state.restore(modules, optimizers)
        arrays, _ = load_replay(self.out / PROGRESS_REPLAY)
        self.replay.load_state_dict(arrays)
        self.restore_counters(int(saved["updates"]), int(saved["env_steps"]))
        self.episodes_done = int(saved["episodes_done"])
        if self.curriculum is not None and saved["curriculum"] is not None:
            self.curriculum.restore(saved["curriculum"])
        self.explore_rng.bit_generator.state = saved["rng"]["explore"]
        self.replay_rng.bit_generator.state = saved["rng"]["replay"]
        self.t0 -= float(saved.get("wall_s", 0.0))  # wall_s counts every part of the run
        key = saved.get("best_key")
        self.best_key = None if key is None else (int(key[0]), float(key[1]))
        for name, rows in (("metrics.csv", self.ep_rows), ("eval.csv", self.eval_rows)):
            with (self.out / name).open(newline="") as f:
                rows.extend(dict(r) for r in csv.DictReader(f))

    def profile(self, sections: Sections) -> None:
        """Time the parts of every training step into ``sections`` from now on."""
        self.sections = sections
        self.dqn.sections = sections
        for t in (self.task, self.eval_task):
            if t is not None:
                t.sections = sections  # type: ignore[attr-defined]

    def ready_to_learn(self) -> bool:
        """Replay holds enough transitions for the first update (with demonstrations,
        learning starts at once)."""
        d = self.cfg.dqn
        if self.demo_replay is not None and len(self.replay) > 0:
            return True
        return len(self.replay) >= max(d.learning_starts, d.batch_size)

    def learn(self) -> float:
        """One update from replay (and the demonstrations); returns its loss."""
        return self.dqn.learn(self.replay, self.replay_rng, self.demo_replay).loss

    def demo_seeds(self) -> list[int]:
        """Reset seeds of this stage's ``cfg.demos`` oracle demonstrations, from the
        training stream (a Zenoh learner hands them to the worker that plays them)."""
        stage = self.stage if isinstance(self.stage, int) else 0
        n = self.cfg.demos
        first = DEMO_INDEX + stage * n
        return seeding.episode_seeds(self.cfg.seed, "train", n, start=first)

    def add_demo(self, t: Transitions) -> None:
        """A demonstration's steps into ``demo_replay`` (made for the stage on first use)."""
        if self.demo_replay is None:
            crop = self.spec.crop_size
            held = (crop, crop) if self.cfg.k == 2 else None
            size = max(self.cfg.demos, 1) * self.layout.max_steps
            maps = self.cfg.dqn.replay_maps
            self.demo_replay = ReplayBuffer(size, self.spec.heightmap.shape, held, maps)
        self.demo_replay.add(t)

    def pretrain_on_demos(self) -> None:
        """``cfg.demo_pretrain`` updates on the demonstrations alone (DQfD's pre-training),
        before the run's first update only: a resumed or advanced run has learned already."""
        if self.demo_replay is None or self.dqn.updates > 0:
            return
        for _ in range(self.cfg.demo_pretrain):
            self.dqn.learn(self.replay, self.replay_rng, self.demo_replay)

    def play_demos(self) -> None:
        """Play ``cfg.demos`` oracle episodes on this stage's lattice into ``demo_replay``
        (:meth:`demo_seeds`), then pre-train on them (:meth:`pretrain_on_demos`)."""
        task = self.task
        if self.cfg.demos <= 0 or task is None:
            return
        policy = OraclePolicy(task, self.spec.lattice)
        for seed in self.demo_seeds():
            adder = DemoAdder()
            self.demo_steps += run_episode(task, policy, self.tracker, (adder,), seed=seed).steps
            self.add_demo(Transitions.of_steps(adder.steps))
        self.pretrain_on_demos()

    def count_env_steps(self, n: int) -> None:
        """``n`` more environment steps went into replay (from any actor)."""
        self.env_steps += n

    def restore_counters(self, updates: int, env_steps: int) -> None:
        """Continue the counts of a resumed run."""
        self.dqn.updates = updates
        self.env_steps = env_steps

    def observe_selections(self, t: Transitions, q_max: NDArray[np.float32]) -> None:
        """The max Q of action selections made elsewhere (the workers), for V'."""
        if self.dqn.value is None:
            return
        for i in range(len(t)):
            held = None if t.held is None else t.held[i]
            self.dqn.observe_selection(float(t.hand[i]), held, float(q_max[i]), self.replay_rng)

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
        task = self._evaluation_task()
        res = rollout(
            QPolicy(self.dqn.online, self.device),
            task,
            HistoryTracker(self.cfg.k, task.crop_size),
            self.cfg.eval_episodes,
            self.cfg.seed,
            stream="validation",
        )
        for r in res.records:
            self._eval_episodes.write({"episode": episode, "stage": self.stage, **asdict(r)})
        self._keep_if_best(episode, res)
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

    def solved(self) -> bool:
        """Whether the early stop holds: the last ``stop_after`` evaluations were all at
        the final stage with validation success of at least ``stop_success``."""
        n = self.cfg.stop_after
        if n <= 0 or len(self.eval_rows) < n:
            return False
        final = None if self.curriculum is None else self.curriculum.last
        return all(
            (final is None or int(r["stage"]) == final)
            and float(r["greedy_success"]) >= self.cfg.stop_success
            for r in self.eval_rows[-n:]
        )

    def _keep_if_best(self, episode: int, res: EvalResult) -> None:
        """Keep the best evaluated model as ``best.safetensors``: the policy a run ships.

        Chosen on validation episodes only: the furthest curriculum stage first, then
        the greedy success there; a tie goes to the later evaluation.
        """
        stage = self.stage if isinstance(self.stage, int) else 0
        key = (stage, res.success_rate)
        if self.best_key is not None and key < self.best_key:
            return
        self.best_key = key
        save_checkpoint(self.out / BEST_FILE, self.policy(), self.checkpoint_meta())
        chosen = {
            "episode": episode,
            "stage": self.stage,
            "validation_success": res.success_rate,
            "ci95": [res.ci_low, res.ci_high],
            "validation_episodes": res.episodes,
            "updates": self.dqn.updates,
        }
        (self.out / "best.json").write_text(json.dumps(chosen, indent=1) + "\n")

    def episode(self, eps: float) -> tuple[float, bool, list[float], int]:
        """One epsilon-greedy training episode; returns (return, solved, losses, steps)."""
        task = self.task
        assert task is not None, "this trainer does not act"
        hook = self.dqn.selection_hook(self.replay_rng)
        policy = QPolicy(self.dqn.online, self.device, eps, self.explore_rng, on_q=hook)
        adder = _ReplayAdder(self)
        seed = seeding.episode_seed(self.cfg.seed, "train", self.episodes_done)
        summary = run_episode(
            task, policy, self.tracker, (adder,), seed=seed, sections=self.sections
        )
        return summary.reward, summary.success, adder.losses, summary.steps

    def advance(self, stage: int) -> None:
        """Move to curriculum ``stage``: new lattice, same Q' weights, fresh replay.

        Replay is emptied because stored action indices belong to the old lattice.
        """
        self.options["stage"] = stage
        self._stage_conditions()
        self._open_tasks()
        lattice = self.layout.lattice
        image = self.spec.heightmap  # the workspace grid does not change with the stage
        self.spec = self.spec.on(lattice, image)
        online = trainable(self.dqn.online)
        model: QFunction
        if isinstance(online, FlatQ):
            model = online.with_new_head(lattice)
        else:
            model = retarget(online, lattice, image)
        value = None if self.dqn.value is None else self.dqn.value.net  # V' is lattice-free
        self.dqn = DQN(evaluator(model), self.cfg.dqn, self.device, value, self.dqn.updates)
        self.replay = self._new_replay()
        self.demo_replay = None
        self.profile(self.sections)
        self.play_demos()

    def train(self) -> TrainResult:
        cfg = self.cfg
        recent: deque[float] = deque(maxlen=100)
        start = self.episodes_done  # 0 unless resumed
        bar = tqdm(
            range(start, cfg.episodes),
            desc=f"{cfg.algo} {cfg.task}",
            disable=not cfg.progress,
            unit="ep",
            initial=start,
            total=cfg.episodes,
        )
        last_eval: EvalResult | None = None
        try:
            for ep in bar:
                if self.solved():
                    bar.write(
                        f"solved: {cfg.stop_after} validation evaluations at the final stage"
                        f" >= {cfg.stop_success} after {ep} episodes; stopping",
                        file=sys.stderr,
                    )
                    break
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
                            f"{switch.episode} (window success {switch.window_success:.2f})",
                            file=sys.stderr,  # stdout holds the run's JSON line only
                        )
                        self.advance(switch.to_stage)
                postfix = {"success": f"{np.mean(recent):.2f}", "eps": f"{eps:.2f}"}
                if self.curriculum is not None:
                    postfix["stage"] = str(self.curriculum.stage)
                if last_eval is not None:
                    postfix["greedy"] = f"{last_eval.success_rate:.2f}"
                bar.set_postfix(postfix, refresh=False)
                self.episodes_done = ep + 1
                if cfg.save_every and self.episodes_done % cfg.save_every == 0:
                    self.save_progress()
        except KeyboardInterrupt:
            # Ctrl-C or SIGTERM (the CLI turns it into this): keep what was learned.
            self.interrupted = True
            msg = f"interrupted after {self.episodes_done} episodes: writing outputs"
            bar.write(msg, file=sys.stderr)  # a parent gone with stdout must not stop the save
        bar.close()
        if self.interrupted and last_eval is not None:
            pass  # stop promptly: the last greedy evaluation stands
        elif not self.eval_rows or self.eval_rows[-1]["episode"] != self.episodes_done:
            last_eval = self.evaluate(self.episodes_done)
        assert last_eval is not None
        result = self.finish(last_eval)
        self.save_progress()  # a later run with more episodes (resume) continues from here
        return result

    def finish(self, last_eval: EvalResult) -> TrainResult:
        """Write checkpoint, stages and curve; the run's result."""
        cfg, out = self.cfg, self.out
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
            out / BEST_FILE if (out / BEST_FILE).is_file() else None,
            self.solved() and self.episodes_done < cfg.episodes,
        )


class DemoAdder(PassiveObserver):
    """Keeps the steps of a demonstration episode (a worker's or the trainer's)."""

    def __init__(self) -> None:
        self.steps: list[Step] = []

    def step(self, step: Step) -> None:
        self.steps.append(step)


class _ReplayAdder(PassiveObserver):
    """Stores each step in the trainer's replay and learns from it (one update a step)."""

    def __init__(self, trainer: Trainer) -> None:
        self.trainer = trainer
        self.losses: list[float] = []

    def step(self, step: Step) -> None:
        t = self.trainer
        with t.sections("replay_add"):
            t.replay.add(Transitions.of_steps([step]))
        t.count_env_steps(1)
        if t.ready_to_learn():
            with t.sections("learn"):
                self.losses.append(t.learn())


class _CsvLog:
    """A CSV file written row by row and flushed, so nothing is lost if the run stops;
    a resumed run appends."""

    def __init__(self, path: Path, fields: tuple[str, ...], append: bool = False) -> None:
        append = append and path.is_file() and path.stat().st_size > 0
        self._file = open(path, "a" if append else "w", newline="")  # noqa: SIM115
        self._writer = csv.DictWriter(self._file, fieldnames=fields)
        if not append:
            self._writer.writeheader()
        self._file.flush()

    def write(self, row: Mapping[str, object]) -> None:
        self._writer.writerow(row)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _keep_rows_until(path: Path, episodes: int) -> None:
    """Drop the rows of a run log (``episode`` column) past ``episodes``, in place."""
    if not path.is_file():
        return
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = tuple(reader.fieldnames or ())
        rows = list(reader)
    kept = [r for r in rows if r.get("episode") and int(r["episode"]) <= episodes]
    if len(kept) != len(rows) and fields:
        _write_csv(path, fields, kept)


def _write_csv(path: Path, fields: tuple[str, ...], rows: Sequence[Mapping[str, object]]) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
