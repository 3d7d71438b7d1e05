"""The Zenoh learner's status: what its receive path counts, ``learner.csv``, TensorBoard
and the progress bar, written together every status interval."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from tqdm import tqdm

from shared.procfs import resident_mb
from shared.tables import CsvLog
from shared.wire import TransitionsMeta
from workers.core import LearnerCore
from workers.evaluate import EvalResult

STATS = {
    "received": "messages taken off the receive queue",
    "accepted": "episodes inserted into replay",
    "malformed": "messages that did not decode, or whose arrays do not fit the model",
    "unknown_version": "messages of another wire version",
    "duplicates": "episodes seen before (same worker, incarnation and seq)",
    "stale": "episodes of another curriculum stage than the current one",
    "late": "episodes that arrived after the run had all it needed",
    "demos": "oracle demonstrations taken into the demonstrations' replay",
    "cell_episodes": "robot cells' episodes taken into the cell store and cell replay",
    "backpressure_waits": "times the Zenoh callback waited for room in the queue",
    "ingest_errors": "unexpected exceptions while handling a message (logged; dropped)",
}
"""What the receive path counts, by name (also learner.csv columns)."""
LEARNER_FIELDS = (
    "wall_s",
    "updates",
    "episodes",
    "env_steps",
    "updates_per_s",
    "env_steps_per_s",
    "stage",
    "epsilon",
    "success",
    "greedy",
    "loss",
    "weights_version",
    "received",
    "accepted",
    "malformed",
    "unknown_version",
    "duplicates",
    "stale",
    "late",
    "demos",
    "queue_depth",
    "replay",
    "ingest_errors",
    "workers_alive",
    "worker_restarts",
    "rss_mb",
    "replay_mb",
)
"""``rss_mb``: the learner's resident memory; ``replay_mb``: what the replay's rows take of
it (growth beyond it is a leak, benchmarks/soak.py)."""
TENSORBOARD = (
    "success",
    "updates_per_s",
    "env_steps_per_s",
    "epsilon",
    "malformed",
    "duplicates",
    "unknown_version",
    "stale",
    "queue_depth",
    "ingest_errors",
)
"""The learner.csv columns also written as TensorBoard scalars (``learner/<name>``)."""


EPISODES_FILE = "episodes.csv"
"""One row per decoded transitions message and what became of it (appended across
restarts): the learner's side of an episode audit (benchmarks/soak.py)."""
EPISODE_FIELDS = (
    "time", "worker_id", "incarnation", "seq", "stage", "steps", "outcome", "episode",
    "learner_id",
)  # fmt: skip
"""``episode``: the learner's episode count after the message (accepted ones count)."""


class EpisodeLog:
    """``episodes.csv``: each decoded episode and what became of it, appended across
    restarts (what an audit matches against the workers' ledgers)."""

    def __init__(self, out: Path) -> None:
        self._log = CsvLog(out / EPISODES_FILE, EPISODE_FIELDS, append=True)

    def write(self, meta: TransitionsMeta, outcome: str, episode: int, learner_id: str) -> None:
        self._log.write(
            {
                "time": f"{time.time():.3f}",
                "worker_id": meta.worker_id,
                "incarnation": meta.incarnation,
                "seq": meta.seq,
                "stage": "" if meta.stage is None else meta.stage,
                "steps": meta.steps,
                "outcome": outcome,
                "episode": episode,
                "learner_id": learner_id,
            }
        )

    def close(self) -> None:
        self._log.close()


def new_stats() -> Counter[str]:
    """Every counter of :data:`STATS` at zero."""
    return Counter(dict.fromkeys(STATS, 0))


class StatusWriter:
    """``learner.csv`` (appended across restarts), TensorBoard scalars, the progress bar."""

    def __init__(self, out: Path, tensorboard: bool) -> None:
        self._log = CsvLog(out / "learner.csv", LEARNER_FIELDS, append=True)
        self._tb: Any = None
        if tensorboard:
            from torch.utils.tensorboard import SummaryWriter

            self._tb = SummaryWriter(str(out / "tb"))
        self.extra: Callable[[], Mapping[str, int]] | None = None
        """More counters for each row and the bar (the embedded launcher's restarts)."""
        self._last: tuple[float, int, int] | None = None
        """(time, updates, env steps) at the last row: the rates."""

    def start(self, core: LearnerCore) -> None:
        """The counts the first row's rates start from."""
        self._last = (time.monotonic(), core.updates, core.env_steps)

    def due(self, every_s: float) -> bool:
        """Whether ``every_s`` passed since the last row (the first is due at once)."""
        return self._last is None or time.monotonic() - self._last[0] >= every_s

    def write(
        self,
        bar: tqdm,
        core: LearnerCore,
        *,
        wall_s: float,
        success: float,
        last_eval: EvalResult | None,
        loss: str,
        weights_version: int,
        queue_depth: int,
        stats: Counter[str],
    ) -> None:
        """One status row (and scalars, and the bar)."""
        now = time.monotonic()
        then, updates, env_steps = self._last or (now, core.updates, core.env_steps)
        dt = max(now - then, 1e-9)
        ups, eps = (core.updates - updates) / dt, (core.env_steps - env_steps) / dt
        self._last = (now, core.updates, core.env_steps)
        replay = core.replay
        greedy = "" if last_eval is None else f"{last_eval.success_rate:.2f}"
        rss = resident_mb()
        row: dict[str, float | int | str] = {
            "wall_s": round(wall_s, 2),
            "updates": core.updates,
            "episodes": core.episodes,
            "env_steps": core.env_steps,
            "updates_per_s": round(ups, 2),
            "env_steps_per_s": round(eps, 2),
            "stage": "" if core.stage is None else core.stage,
            "epsilon": round(core.epsilon(), 4),
            "success": round(success, 4),
            "greedy": greedy,
            "loss": loss,
            "weights_version": weights_version,
            "queue_depth": queue_depth,
            "replay": len(replay),
            "rss_mb": "" if rss is None else rss,
            "replay_mb": round(len(replay) * replay.row_nbytes / 2**20, 1),
            **{k: v for k, v in stats.items() if k in LEARNER_FIELDS},
        }
        extra = dict(self.extra()) if self.extra is not None else {}
        row.update(extra)
        self._log.write(row)
        if self._tb is not None:
            for k in TENSORBOARD:
                self._tb.add_scalar(f"learner/{k}", float(row[k]), core.updates)
            if last_eval is not None:
                self._tb.add_scalar("learner/greedy_success", last_eval.success_rate, core.updates)
        bar.n = min(core.episodes, bar.total)
        restarts = {"restarts": str(extra["worker_restarts"])} if "worker_restarts" in extra else {}
        bar.set_postfix(
            {
                "stage": row["stage"] or "-",
                "success": f"{success:.2f}",
                "greedy": greedy or "-",
                "upd/s": f"{ups:.0f}",
                "env/s": f"{eps:.0f}",
                **restarts,
            },
            refresh=True,
        )

    def close(self) -> None:
        self._log.close()
        if self._tb is not None:
            self._tb.close()
