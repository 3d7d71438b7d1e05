"""Single-process DQN training: act epsilon-greedily, store, update, evaluate greedily.

Writes into ``out``: ``metrics.csv`` (one row per episode), ``eval.csv`` (one
row per greedy evaluation), ``checkpoint.safetensors`` and ``curve.png``.
"""

from __future__ import annotations

import csv
import time
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from shared.abstraction import HistoryTracker
from shared.lattice import index_to_action
from shared.learning.checkpoint import CheckpointMeta, save_checkpoint
from shared.learning.dense import DenseDeicticQ, dense_network
from shared.learning.device import resolve_device
from shared.learning.dqn import DQN, DQNConfig, linear_epsilon
from shared.learning.networks import ConvConfig
from shared.learning.prioritized import PrioritizedReplay
from shared.learning.qmodels import (
    DeicticQ,
    FlatQ,
    ImageSpec,
    QFunction,
    build_qmodel,
    retarget,
    state_batch,
)
from shared.learning.replay import ReplayBuffer, Transition
from shared.learning.value import ValueNet
from shared.tasks import Observation, Task, make_task
from workers.curriculum import Curriculum, CurriculumConfig
from workers.curves import plot_training_curve
from workers.evaluate import EvalResult, greedy_policy, is_success, rollout

METRICS_FIELDS = ("episode", "reward", "success", "epsilon", "loss", "steps", "stage")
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
    """Seeds the task, exploration, replay sampling and network init."""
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
    """Episodes per greedy evaluation (same seeded start states each time)."""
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
    """The state of one training run: tasks, learner, replay, logs, curriculum stage."""

    def __init__(self, cfg: TrainConfig) -> None:
        self.cfg = cfg
        self.t0 = time.perf_counter()
        self.episodes_done = 0
        """Training episodes completed (what the checkpoint records)."""
        self.interrupted = False
        """Whether Ctrl-C or SIGTERM ended the run early."""
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(cfg.seed)
        self.rng = np.random.default_rng(cfg.seed)
        self.options = dict(cfg.task_options)
        self.conv = cfg.conv
        if cfg.dense:
            if cfg.algo != "deictic" or cfg.hierarchy_eta > 0:
                raise ValueError("dense evaluation is for deictic Q' without the hierarchy")
            self.options["rotated_lattice"] = True
        self.task: Task | None = None
        self.eval_task: Task | None = None
        self.curriculum: Curriculum | None = None
        self._open_tasks()
        assert self.task is not None
        if cfg.dense:
            self.conv, crop = dense_network(cfg.conv, self.task.crop_size)
            if crop != self.task.crop_size:
                # The task's patch is what Q' sees, the height heuristic tests and
                # the checkpoint declares; task_options carry it to eval and server.
                self.options["crop_size"] = crop
                self._open_tasks()
        if cfg.curriculum is not None:
            stages = getattr(self.task, "stages", None)
            if stages is None:
                raise ValueError(f"{cfg.task} has no curriculum stages to advance through")
            if "stage" not in self.options:
                self.options["stage"] = 1
                self._open_tasks()
            last = cfg.curriculum.last_stage or len(stages)
            if not 1 <= last <= len(stages):
                raise ValueError(f"{cfg.task} has stages 1-{len(stages)}, not a last stage {last}")
            self.curriculum = Curriculum(int(self.options["stage"]), last, cfg.curriculum)
        assert self.task is not None
        self.obs: Observation = self.task.reset(seed=cfg.seed)
        hm = self.obs.heightmap
        self.image: ImageSpec = ImageSpec(hm.shape, hm.pixel_size, hm.origin)
        model: QFunction | DenseDeicticQ = build_qmodel(
            cfg.algo,
            self.task.lattice,
            self.image,
            self.task.crop_size,
            cfg.k,
            self.conv,
            cfg.min_patch_height,
            cfg.hierarchy_eta,
            cfg.hand_mask,
        )
        if cfg.dense:
            assert isinstance(model, DeicticQ)
            model = DenseDeicticQ(model)
        value = ValueNet(cfg.k, self.task.crop_size, cfg.conv) if cfg.dqn.value_target else None
        self.dqn: DQN = DQN(model, cfg.dqn, self.device, value)
        self.replay: ReplayBuffer = self._new_replay()
        self.tracker: HistoryTracker = HistoryTracker(cfg.k, self.task.crop_size)
        self.ep_rows: list[dict[str, float | int | str]] = []
        self.eval_rows: list[dict[str, float | int | str]] = []
        # Rows reach disk as they are made, so an interrupted run keeps its log.
        self.out: Path = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self._metrics: _CsvLog = _CsvLog(self.out / "metrics.csv", METRICS_FIELDS)
        self._evals: _CsvLog = _CsvLog(self.out / "eval.csv", EVAL_FIELDS)
        self.env_steps: int = 0

    def _open_tasks(self) -> None:
        self._close_tasks()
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
        for log in (getattr(self, "_metrics", None), getattr(self, "_evals", None)):
            if log is not None:
                log.close()

    def _new_replay(self) -> ReplayBuffer:
        d, hm_shape = self.cfg.dqn, self.image.shape
        assert self.task is not None
        held = (self.task.crop_size, self.task.crop_size) if self.cfg.k == 2 else None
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

    def evaluate(self, episode: int) -> EvalResult:
        assert self.eval_task is not None
        res = rollout(
            greedy_policy(self.dqn.online, self.device),
            self.eval_task,
            HistoryTracker(self.cfg.k, self.eval_task.crop_size),
            self.cfg.eval_episodes,
            self.cfg.seed + 1_000_003,
        )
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
        task, dqn, cfg = self.task, self.dqn, self.cfg
        assert task is not None
        obs = self.obs
        state = self.tracker.reset(obs.hand)
        total, solved, losses, steps = 0.0, False, [], 0
        while True:
            a = dqn.act(state_batch([obs], [state], self.device), eps, self.rng)
            action = index_to_action(task.lattice, a)
            res = task.step(action)
            nxt = self.tracker.step(obs.heightmap, action, res.observation.hand)
            self.replay.add(
                Transition(
                    image=obs.heightmap.data,
                    hand=state.hand,
                    held=state.held,
                    action=a,
                    reward=res.reward,
                    next_image=res.observation.heightmap.data,
                    next_hand=nxt.hand,
                    next_held=nxt.held,
                    terminated=res.terminated,
                )
            )
            self.env_steps += 1
            steps += 1
            if len(self.replay) >= max(cfg.dqn.learning_starts, cfg.dqn.batch_size):
                losses.append(_learn(dqn, self.replay, cfg.dqn.batch_size, self.rng))
            total += res.reward
            solved = solved or is_success(res)
            obs, state = res.observation, nxt
            if res.terminated or res.truncated:
                break
        self.obs = task.reset()
        return total, solved, losses, steps

    def advance(self, stage: int) -> None:
        """Move to curriculum ``stage``: new lattice, same Q' weights, fresh replay.

        Replay is emptied because stored action indices belong to the old lattice.
        """
        self.options["stage"] = stage
        self._open_tasks()
        assert self.task is not None
        self.obs = self.task.reset()
        hm = self.obs.heightmap
        self.image = ImageSpec(hm.shape, hm.pixel_size, hm.origin)
        online = self.dqn.online
        model: QFunction | DenseDeicticQ
        if isinstance(online, FlatQ):
            model = online.with_new_head(self.task.lattice)
        elif isinstance(online, DenseDeicticQ):
            model = online.on_lattice(self.task.lattice, self.image)
        else:
            model = retarget(online, self.task.lattice, self.image)
        updates = self.dqn.updates
        value = None if self.dqn.value is None else self.dqn.value.net  # V' is lattice-free
        self.dqn = DQN(model, self.cfg.dqn, self.device, value)
        self.dqn.updates = updates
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
                self.ep_rows.append(row)
                self._metrics.write(row)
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
        return self._write(last_eval)

    def _write(self, last_eval: EvalResult) -> TrainResult:
        cfg, task = self.cfg, self.task
        assert task is not None
        out = self.out
        switches = [] if self.curriculum is None else self.curriculum.switches
        if self.curriculum is not None:
            _write_csv(
                out / "stages.csv",
                ("episode", "from_stage", "to_stage", "window_success"),
                [asdict(s) for s in switches],
            )
        ckpt = out / "checkpoint.safetensors"
        meta = CheckpointMeta(
            algo=cfg.algo,
            task=cfg.task,
            k=cfg.k,
            crop_size=task.crop_size,
            network=self.conv.to_dict(),
            lattice=task.lattice.to_dict(),
            heightmap=self.image.to_dict(),
            step=self.dqn.updates,
            episodes=self.episodes_done,
            task_options=dict(self.options),
            min_patch_height=cfg.min_patch_height,
            hierarchy_eta=cfg.hierarchy_eta,
            hand_mask=cfg.hand_mask,
        )
        online = self.dqn.online
        save_checkpoint(ckpt, online.q if isinstance(online, DenseDeicticQ) else online, meta)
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


def _learn(dqn: DQN, replay: ReplayBuffer, batch_size: int, rng: np.random.Generator) -> float:
    """One update from replay (prioritized when the buffer is); returns the loss."""
    if isinstance(replay, PrioritizedReplay):
        sample = replay.sample_prioritized(batch_size, rng)
        res = dqn.update(sample.batch, sample.weight)
        replay.update_priorities(sample.index, res.td_error)
        return res.loss
    return dqn.update(replay.sample(batch_size, rng)).loss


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
