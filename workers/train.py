"""Single-process DQN training: act epsilon-greedily, store, update, evaluate greedily.

Writes into ``out``: ``metrics.csv`` (one row per episode), ``eval.csv`` (one
row per greedy evaluation), ``checkpoint.safetensors`` and ``curve.png``.
"""

from __future__ import annotations

import csv
import time
from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from shared.abstraction import HistoryTracker
from shared.lattice import index_to_action
from shared.learning.checkpoint import CheckpointMeta, save_checkpoint
from shared.learning.device import resolve_device
from shared.learning.dqn import DQN, DQNConfig, linear_epsilon
from shared.learning.networks import ConvConfig
from shared.learning.prioritized import PrioritizedReplay
from shared.learning.qmodels import ImageSpec, build_qmodel, state_batch
from shared.learning.replay import ReplayBuffer, Transition
from shared.tasks import Task, make_task
from workers.curves import plot_training_curve
from workers.evaluate import EvalResult, greedy_policy, is_success, rollout

METRICS_FIELDS = ("episode", "reward", "success", "epsilon", "loss", "steps")
EVAL_FIELDS = ("episode", "greedy_success", "mean_steps", "env_steps", "updates", "wall_s")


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


def train(cfg: TrainConfig) -> TrainResult:
    """Train ``cfg.algo`` on ``cfg.task`` and write metrics, checkpoint and curve."""
    if cfg.episodes < 1:
        raise ValueError(f"episodes must be >= 1, got {cfg.episodes}")
    t0 = time.perf_counter()
    device = resolve_device(cfg.device)
    if device.type == "cpu":
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    rng = np.random.default_rng(cfg.seed)
    task = make_task(cfg.task, **cfg.task_options)
    eval_task = make_task(cfg.task, **cfg.task_options)
    try:
        return _train(cfg, task, eval_task, device, rng, t0)
    finally:
        task.close()
        eval_task.close()


def _train(
    cfg: TrainConfig,
    task: Task,
    eval_task: Task,
    device: torch.device,
    rng: np.random.Generator,
    t0: float,
) -> TrainResult:
    obs = task.reset(seed=cfg.seed)
    hm = obs.heightmap
    image = ImageSpec(hm.shape, hm.pixel_size, hm.origin)
    model = build_qmodel(
        cfg.algo, task.lattice, image, task.crop_size, cfg.k, cfg.conv, cfg.min_patch_height
    )
    dqn = DQN(model, cfg.dqn, device)
    held_shape = (task.crop_size, task.crop_size) if cfg.k == 2 else None
    replay: ReplayBuffer
    if cfg.dqn.prioritized:
        d = cfg.dqn
        replay = PrioritizedReplay(
            d.buffer_size, hm.shape, held_shape, d.per_alpha, d.per_beta, d.per_eps
        )
    else:
        replay = ReplayBuffer(cfg.dqn.buffer_size, hm.shape, held_shape)
    tracker = HistoryTracker(cfg.k, task.crop_size)
    eval_seed = cfg.seed + 1_000_003

    out = Path(cfg.out)
    out.mkdir(parents=True, exist_ok=True)
    ep_rows: list[dict[str, float | int | str]] = []
    eval_rows: list[dict[str, float | int]] = []
    recent: deque[float] = deque(maxlen=100)
    env_steps = 0
    greedy = greedy_policy(dqn.online, device)

    def evaluate(episode: int) -> EvalResult:
        res = rollout(
            greedy, eval_task, HistoryTracker(cfg.k, task.crop_size), cfg.eval_episodes, eval_seed
        )
        eval_rows.append(
            {
                "episode": episode,
                "greedy_success": res.success_rate,
                "mean_steps": res.mean_steps,
                "env_steps": env_steps,
                "updates": dqn.updates,
                "wall_s": round(time.perf_counter() - t0, 3),
            }
        )
        return res

    bar = tqdm(
        range(cfg.episodes), desc=f"{cfg.algo} {cfg.task}", disable=not cfg.progress, unit="ep"
    )
    last_eval: EvalResult | None = None
    for ep in bar:
        if ep:
            obs = task.reset()
        eps = linear_epsilon(cfg.eps_start, cfg.eps_end, ep / max(cfg.episodes - 1, 1))
        state = tracker.reset(obs.hand)
        total, solved, losses, steps = 0.0, False, [], 0
        while True:
            a = dqn.act(state_batch([obs], [state], device), eps, rng)
            action = index_to_action(task.lattice, a)
            res = task.step(action)
            nxt = tracker.step(obs.heightmap, action, res.observation.hand)
            replay.add(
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
            env_steps += 1
            steps += 1
            if len(replay) >= max(cfg.dqn.learning_starts, cfg.dqn.batch_size):
                losses.append(_learn(dqn, replay, cfg.dqn.batch_size, rng))
            total += res.reward
            solved = solved or is_success(res)
            obs, state = res.observation, nxt
            if res.terminated or res.truncated:
                break
        recent.append(float(solved))
        ep_rows.append(
            {
                "episode": ep + 1,
                "reward": total,
                "success": int(solved),
                "epsilon": round(eps, 5),
                "loss": f"{np.mean(losses):.6g}" if losses else "",
                "steps": steps,
            }
        )
        if cfg.eval_every and (ep + 1) % cfg.eval_every == 0:
            last_eval = evaluate(ep + 1)
        postfix = {"success": f"{np.mean(recent):.2f}", "eps": f"{eps:.2f}"}
        if last_eval is not None:
            postfix["greedy"] = f"{last_eval.success_rate:.2f}"
        bar.set_postfix(postfix, refresh=False)
    bar.close()
    if not eval_rows or eval_rows[-1]["episode"] != cfg.episodes:
        last_eval = evaluate(cfg.episodes)
    assert last_eval is not None

    _write_csv(out / "metrics.csv", METRICS_FIELDS, ep_rows)
    _write_csv(out / "eval.csv", EVAL_FIELDS, eval_rows)
    ckpt = out / "checkpoint.safetensors"
    meta = CheckpointMeta(
        algo=cfg.algo,
        task=cfg.task,
        k=cfg.k,
        crop_size=task.crop_size,
        network=cfg.conv.to_dict(),
        lattice=task.lattice.to_dict(),
        heightmap=image.to_dict(),
        step=dqn.updates,
        episodes=cfg.episodes,
        task_options=dict(cfg.task_options),
        min_patch_height=cfg.min_patch_height,
    )
    save_checkpoint(ckpt, dqn.online, meta)
    plot_training_curve(
        out / "curve.png",
        f"{cfg.algo} on {cfg.task} (seed {cfg.seed})",
        [int(r["episode"]) for r in ep_rows],
        [float(r["success"]) for r in ep_rows],
        [int(r["episode"]) for r in eval_rows],
        [float(r["greedy_success"]) for r in eval_rows],
    )
    return TrainResult(out, ckpt, last_eval, env_steps, dqn.updates, time.perf_counter() - t0)


def _learn(dqn: DQN, replay: ReplayBuffer, batch_size: int, rng: np.random.Generator) -> float:
    """One update from replay (prioritized when the buffer is); returns the loss."""
    if isinstance(replay, PrioritizedReplay):
        sample = replay.sample_prioritized(batch_size, rng)
        res = dqn.update(sample.batch, sample.weight)
        replay.update_priorities(sample.index, res.td_error)
        return res.loss
    return dqn.update(replay.sample(batch_size, rng)).loss


def _write_csv(
    path: Path,
    fields: tuple[str, ...],
    rows: list[dict[str, float | int | str]] | list[dict[str, float | int]],
) -> None:
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=fields)
        w.writeheader()
        w.writerows(rows)
