"""The gate a fine-tuned policy passes before the learner pushes it to the policy server.

Fine-tuning on a cell's episodes closes the cell's gap, but it may also forget
what the simulator taught: a version that learned to compensate a camera offset
should not have unlearned the task. So before a push the learner plays the
candidate greedily on ``episodes`` validation scenes of the simulated task
(floating gripper, nominal scenes, the same scenes every time) and compares it
with the policy the run started from on the same scenes, measured once at the
start: the candidate passes when its success is no more than ``margin`` below.
Every decision is a row of ``gate.csv``.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from shared.abstraction import HistoryTracker
from shared.tables import CsvLog
from shared.tasks import make_task
from workers.core import LearnerCore
from workers.evaluate import EvalResult, rollout

GATE_FIELDS = (
    "updates",
    "cell_episodes",
    "candidate",
    "reference",
    "margin",
    "passed",
    "pushed",
)


@dataclass(frozen=True)
class GateDecision:
    candidate: EvalResult
    reference: float
    passed: bool


class Gate:
    """Sim validation success of a candidate against the starting policy's."""

    def __init__(self, core: LearnerCore, episodes: int, margin: float, out: Path) -> None:
        if episodes < 1:
            raise ValueError(f"the gate plays at least 1 episode, not {episodes}")
        self.episodes, self.margin = episodes, margin
        self.seed = core.cfg.seed
        self.reference: float | None = None
        """The starting policy's success on the gate's scenes (set by :meth:`measure_reference`,
        or restored from a saved run)."""
        self._log = CsvLog(out / "gate.csv", GATE_FIELDS, append=True)

    def _play(self, core: LearnerCore) -> EvalResult:
        task = make_task(core.cfg.task, **core.options)
        try:
            tracker = HistoryTracker(core.cfg.k, task.crop_size)
            policy = core.greedy_policy()
            return rollout(policy, task, tracker, self.episodes, self.seed, stream="validation")
        finally:
            task.close()

    def measure_reference(self, core: LearnerCore) -> float:
        """The starting policy's figure (call before the first update)."""
        self.reference = self._play(core).success_rate
        return self.reference

    def check(self, core: LearnerCore) -> GateDecision:
        """Play the candidate; whether it may be pushed."""
        if self.reference is None:
            raise RuntimeError("the gate has no reference figure yet")
        res = self._play(core)
        return GateDecision(res, self.reference, res.success_rate >= self.reference - self.margin)

    def record(self, core: LearnerCore, decision: GateDecision, pushed: bool) -> None:
        row = (
            core.updates,
            core.cell_episodes,
            decision.candidate.success_rate,
            decision.reference,
            self.margin,
            int(decision.passed),
            int(pushed),
        )
        self._log.write(dict(zip(GATE_FIELDS, row, strict=True)))

    def close(self) -> None:
        self._log.close()
