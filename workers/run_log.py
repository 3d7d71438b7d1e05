"""The run log: what a training run writes for a reader, and its choice of policy.

``RunLog`` owns ``settings.json`` (the resolved settings, each with its source),
``metrics.csv`` (one row per training episode), ``eval.csv`` and
``eval_episodes.csv`` (greedy evaluations on the validation stream), the
best-on-validation checkpoint ``best.safetensors`` with ``best.json``, the early
stop, and at the end ``checkpoint.safetensors``, ``stages.csv`` and ``curve.png``.
Both drivers (one process, the Zenoh learner) write through it, so a run
directory reads the same whichever made it.

Rows reach disk as they are made (``shared.tables.CsvLog``). A resumed run keeps
the rows up to the episode its state was saved at and appends from there, so a
run killed and resumed writes what an unbroken one writes.
"""

from __future__ import annotations

import csv
import json
import time
from collections.abc import Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

from shared import __version__
from shared.abstraction import HistoryTracker
from shared.code_hash import code_hash
from shared.learning.checkpoint import save_checkpoint
from shared.tables import CsvLog, write_csv
from shared.tasks import Task, make_task
from workers.config import TrainConfig, TrainResult
from workers.core import LearnerCore
from workers.evaluate import EvalResult, rollout
from workers.recipes import changed_settings
from workers.run_state import RunState, has_run_state, load_run_state

METRICS_FIELDS = ("episode", "reward", "success", "epsilon", "loss", "steps", "stage")
EVAL_FIELDS = ("episode", "stage", "greedy_success", "mean_steps", "env_steps", "updates", "wall_s")
EVAL_EPISODE_FIELDS = (
    "episode", "stage", "seed", "scene_hash", "success", "steps", "hits", "attempts",
)  # fmt: skip
"""eval_episodes.csv: every evaluation episode, for audits (which scenes, which result;
``hits``/``attempts``: its scored attempts, shared.episode.EpisodeSummary)."""
STAGE_FIELDS = ("episode", "from_stage", "to_stage", "window_success")
BEST_FILE = "best.safetensors"
"""The model of the best validation evaluation (:meth:`RunLog.evaluate`)."""
CHECKPOINT_FILE = "checkpoint.safetensors"
"""The model at the end of the run (the Zenoh learner also writes it as it goes)."""
LOGS = ("metrics.csv", "eval.csv", "eval_episodes.csv")


class RunLog:
    """One run's logs, evaluations and chosen checkpoint, in ``cfg.out``."""

    def __init__(self, cfg: TrainConfig, resumed: Mapping[str, Any] | None = None) -> None:
        """``resumed``: the ``log`` section of the state a run continues from."""
        self.cfg = cfg
        self.out = Path(cfg.out)
        self.out.mkdir(parents=True, exist_ok=True)
        self.t0 = time.perf_counter()
        self.best_key: tuple[int, float] | None = None
        """(stage, validation success) of the best evaluation so far."""
        self.ep_rows: list[dict[str, Any]] = []
        self.eval_rows: list[dict[str, Any]] = []
        if resumed is not None:
            episodes = int(resumed["episodes"])
            # Rows logged after the last save (a run killed between saves) are done again.
            kept = {name: _keep_rows_until(self.out / name, episodes) for name in LOGS}
            self.ep_rows = kept["metrics.csv"]
            self.eval_rows = kept["eval.csv"]
            self.t0 -= float(resumed.get("wall_s", 0.0))  # wall_s counts every part
            key = resumed.get("best_key")
            self.best_key = None if key is None else (int(key[0]), float(key[1]))
        again = resumed is not None
        self._metrics = CsvLog(self.out / "metrics.csv", METRICS_FIELDS, again)
        self._evals = CsvLog(self.out / "eval.csv", EVAL_FIELDS, again)
        self._eval_episodes = CsvLog(self.out / "eval_episodes.csv", EVAL_EPISODE_FIELDS, again)
        self._eval_task: Task | None = None
        self._eval_options: dict[str, Any] | None = None

    @property
    def wall_s(self) -> float:
        return time.perf_counter() - self.t0

    def write_settings(
        self, options: Mapping[str, Any], extra: Mapping[str, Any] | None = None
    ) -> None:
        """settings.json: what this run resolved, so it can be audited and repeated;
        ``extra``: the sections a caller adds (the learner's ``flywheel``)."""
        cfg = self.cfg
        doc = {
            "task": cfg.task,
            "algo": cfg.algo,
            "seed": cfg.seed,
            "task_options": dict(options),
            "recipe": dict(cfg.recipe),
            "code_version": __version__,
            "code_hash": code_hash(),
            **(extra or {}),
        }
        (self.out / "settings.json").write_text(json.dumps(doc, indent=1, default=str) + "\n")

    def log_episode(self, row: Mapping[str, Any]) -> None:
        """One training episode's row of ``metrics.csv`` (:data:`METRICS_FIELDS`)."""
        self.ep_rows.append(dict(row))
        self._metrics.write(row)

    def _evaluation_task(self, options: Mapping[str, Any]) -> Task:
        """The validation task of the current stage (opened again when the stage moves)."""
        if self._eval_task is None or self._eval_options != dict(options):
            self.close_task()
            self._eval_task = make_task(self.cfg.task, **options)
            self._eval_options = dict(options)
        return self._eval_task

    def evaluate(self, core: LearnerCore, episode: int) -> EvalResult:
        """Greedy success of ``core``'s model on the validation scenes; logged, and kept
        as ``best.safetensors`` when it is the best so far."""
        task = self._evaluation_task(core.scene_options)
        res = rollout(
            core.greedy_policy(),
            task,
            HistoryTracker(self.cfg.k, task.crop_size),
            self.cfg.eval_episodes,
            self.cfg.seed,
            stream="validation",
        )
        stage = "" if core.stage is None else core.stage
        for r in res.records:
            self._eval_episodes.write({"episode": episode, "stage": stage, **asdict(r)})
        self._keep_if_best(core, episode, res)
        row = {
            "episode": episode,
            "stage": stage,
            "greedy_success": res.success_rate,
            "mean_steps": res.mean_steps,
            "env_steps": core.env_steps,
            "updates": core.updates,
            "wall_s": round(self.wall_s, 3),
        }
        self.eval_rows.append(row)
        self._evals.write(row)
        return res

    def evaluated_at(self, episode: int) -> bool:
        """Whether the last evaluation was made after ``episode`` training episodes."""
        return bool(self.eval_rows) and int(self.eval_rows[-1]["episode"]) == episode

    def solved(self, final_stage: int | None) -> bool:
        """The early stop: the last ``stop_after`` evaluations were all at ``final_stage``
        (any, when None) with validation success of at least ``stop_success``."""
        n = self.cfg.stop_after
        if n <= 0 or len(self.eval_rows) < n:
            return False
        return all(
            (final_stage is None or int(r["stage"]) == final_stage)
            and float(r["greedy_success"]) >= self.cfg.stop_success
            for r in self.eval_rows[-n:]
        )

    def _keep_if_best(self, core: LearnerCore, episode: int, res: EvalResult) -> None:
        """Keep the best evaluated model as ``best.safetensors``: the policy a run ships.

        Chosen on validation episodes only: the furthest curriculum stage first, then
        the greedy success there; a tie goes to the later evaluation.
        """
        key = (core.stage or 0, res.success_rate)
        if self.best_key is not None and key < self.best_key:
            return
        self.best_key = key
        save_checkpoint(self.out / BEST_FILE, core.q_function(), core.checkpoint_meta())
        chosen = {
            "episode": episode,
            "stage": "" if core.stage is None else core.stage,
            "validation_success": res.success_rate,
            "ci95": [res.ci_low, res.ci_high],
            "validation_episodes": res.episodes,
            "updates": core.updates,
        }
        (self.out / "best.json").write_text(json.dumps(chosen, indent=1) + "\n")

    def state(self, core: LearnerCore) -> dict[str, Any]:
        """The ``log`` section of the run state."""
        return {
            "episodes": core.episodes,
            "best_key": self.best_key,
            "wall_s": round(self.wall_s, 3),
        }

    def finish(self, core: LearnerCore, last_eval: EvalResult, interrupted: bool) -> TrainResult:
        """Write the checkpoint, stages and curve; the run's result."""
        from workers.curves import plot_training_curve  # the drivers' only plotting

        cfg, out = self.cfg, self.out
        switches = [] if core.curriculum is None else core.curriculum.switches
        if core.curriculum is not None:
            write_csv(out / "stages.csv", switches, STAGE_FIELDS)
        ckpt = out / CHECKPOINT_FILE
        save_checkpoint(ckpt, core.q_function(), core.checkpoint_meta())
        plot_training_curve(
            out / "curve.png",
            f"{cfg.algo} on {cfg.task} (seed {cfg.seed})",
            [int(r["episode"]) for r in self.ep_rows],
            [float(r["success"]) for r in self.ep_rows],
            [int(r["episode"]) for r in self.eval_rows],
            [float(r["greedy_success"]) for r in self.eval_rows],
            switches=[s.episode for s in switches],
        )
        solved = self.solved(core.final_stage) and core.episodes < cfg.episodes
        return TrainResult(
            out=out,
            checkpoint=ckpt,
            final_eval=last_eval,
            env_steps=core.env_steps,
            updates=core.updates,
            wall_s=self.wall_s,
            episodes=core.episodes,
            interrupted=interrupted,
            best=out / BEST_FILE if (out / BEST_FILE).is_file() else None,
            solved=solved,
        )

    def close_task(self) -> None:
        if self._eval_task is not None:
            self._eval_task.close()
        self._eval_task = None

    def close(self) -> None:
        """Release the evaluation task and close the logs."""
        self.close_task()
        for log in (self._metrics, self._evals, self._eval_episodes):
            log.close()


def resume_state(cfg: TrainConfig) -> RunState | None:
    """The run state ``cfg`` continues from: None without ``cfg.resume`` or when ``cfg.out``
    holds none; ValueError naming each setting that differs from the run's own (budget,
    evaluations and the early stop may change), before anything is built."""
    out = Path(cfg.out)
    if not cfg.resume or not has_run_state(out):
        return None
    path = out / "settings.json"
    if cfg.recipe and path.is_file():
        before = json.loads(path.read_text()).get("recipe", {}).get("settings", {})
        changed = changed_settings(before, cfg.recipe.get("settings", {}))
        if changed:
            raise ValueError(
                f"cannot resume {out}: its settings differ: {'; '.join(changed)}. "
                "Give the run's values back (flags override the recipe), or start afresh"
            )
    return load_run_state(out)


def _keep_rows_until(path: Path, episodes: int) -> list[dict[str, Any]]:
    """Drop the rows of a run log (``episode`` column) past ``episodes``, in place; the
    rows kept."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        fields = list(reader.fieldnames or ())
        rows: list[dict[str, Any]] = list(reader)
    kept = [r for r in rows if r.get("episode") and int(r["episode"]) <= episodes]
    if len(kept) != len(rows) and fields:
        write_csv(path, kept, fields)
    return kept
