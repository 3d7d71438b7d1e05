"""The curriculum manager (paper §4): train a stage until it is solved, then advance.

It watches the success of training episodes; when the success rate over the
last ``window`` watched episodes of the current stage reaches ``threshold``
(after at least ``window`` of them there), it moves to the next stage and logs
the switch. The stage table itself is the task's (block-align: Table 1). A task
scored per attempt (stack-rect: stacks per place, shared.episode.attempt_effector)
counts each episode's hits per attempt instead of whether it was solved.

By default it watches every ``greedy_every``-th training episode, which the
trainer plays greedily (epsilon 0; stored and learned from like the others).
Success under exploration is a poor test of a stage: with epsilon still near
0.5 a policy that solves the stage greedily succeeds in barely half its
episodes, and a threshold on that holds the curriculum back for thousands of
episodes. ``greedy_every=0`` watches every episode as played.
"""

from __future__ import annotations

from collections import deque
from dataclasses import asdict, dataclass
from typing import Any

from shared.settings import setting


@dataclass(frozen=True)
class CurriculumConfig:
    """When a stage counts as solved."""

    threshold: float = setting(0.8, flag="--stage-threshold", low=0.0, high=1.0)
    """Training success rate over the window that ends a stage."""
    window: int = setting(100, flag="--stage-window", low=1)
    """Watched episodes in the moving window (also the fewest a stage gets)."""
    last_stage: int | None = setting(None, flag="--last-stage", low=1)
    """Stop advancing at this stage (a short curriculum); None: the task's last."""
    greedy_every: int = setting(4, flag="--stage-greedy-every", low=0)
    """Play every n-th training episode greedily and watch only those; 0 watches all."""
    off_lattice_from: int = setting(0, flag="--off-lattice-from", low=0)
    """From this stage on, objects spawn off the lattice (continuous poses and yaws, as
    on a real table; the lattice stays), in training and validation; 0: never. The
    coarse stages need objects on their lattice: a step of several centimetres is far
    wider than a grasp tolerates."""

    keep_replay: bool = setting(False, flag="--stage-keep-replay")
    """A new stage's replay and demonstrations start with the old stage's, each
    transition re-indexed onto the new lattice at the pose it was executed
    (``shared.lattice.relocate``, ``Transitions.offset``); off: both start empty. Q' is
    a function of the patch at a pose, so a transition means the same on any lattice."""

    def off_lattice(self, stage: int) -> bool:
        """Whether ``stage``'s objects spawn off the lattice."""
        return 0 < self.off_lattice_from <= stage

    @property
    def watch(self) -> WatchRule:
        return WatchRule(self.greedy_every)


@dataclass(frozen=True)
class WatchRule:
    """Which training episodes the curriculum watches: the one place this rule lives.

    With ``greedy_every`` = n > 0 every n-th episode an actor plays (its own count,
    0-based) is played greedily, at epsilon 0, and only those count toward a stage;
    with 0 every episode counts, as played. The learner, which gets episodes from
    many actors, knows a watched one by the epsilon it was played at.
    """

    greedy_every: int = 0

    def watched(self, episode: int) -> bool:
        """Whether an actor's 0-based ``episode`` is one the curriculum watches."""
        n = self.greedy_every
        return n <= 0 or episode % n == n - 1

    def epsilon(self, episode: int, epsilon: float) -> float:
        """The exploration rate to play ``episode`` at: 0 for a watched greedy one."""
        return 0.0 if self.greedy_every > 0 and self.watched(episode) else epsilon

    def counts(self, played_epsilon: float) -> bool:
        """Whether an episode played at ``played_epsilon`` counts toward the stage."""
        return self.greedy_every <= 0 or played_epsilon == 0.0


@dataclass(frozen=True)
class StageSwitch:
    """One advance of the curriculum."""

    episode: int
    """Training episodes completed when the switch happened."""
    from_stage: int
    to_stage: int
    window_success: float


class Curriculum:
    """Tracks the current stage and decides when to move on."""

    def __init__(self, first: int, last: int, cfg: CurriculumConfig) -> None:
        if not 1 <= first <= last:
            raise ValueError(
                f"curriculum stages must satisfy 1 <= first <= last, got {first}, {last}"
            )
        if (
            not 0 < cfg.threshold <= 1
            or cfg.window < 1
            or cfg.greedy_every < 0
            or cfg.off_lattice_from < 0
        ):
            raise ValueError(f"bad curriculum config {cfg}")
        self.cfg = cfg
        self.stage = first
        self.last = last
        self.switches: list[StageSwitch] = []
        self._recent: deque[float] = deque(maxlen=cfg.window)

    def state(self) -> dict[str, Any]:
        """What a resumed run needs to continue exactly: stage, window, switches."""
        return {
            "stage": self.stage,
            "recent": list(self._recent),
            "switches": [asdict(s) for s in self.switches],
        }

    def restore(self, state: dict[str, Any]) -> None:
        """Continue from :meth:`state`."""
        self.stage = int(state["stage"])
        self._recent = deque((float(x) for x in state["recent"]), maxlen=self.cfg.window)
        self.switches = [StageSwitch(**s) for s in state["switches"]]

    def record(self, episode: int, score: float) -> StageSwitch | None:
        """Log one finished training episode's measure (1/0, or hits per attempt for a task
        scored per attempt); returns the switch if the stage changes."""
        self._recent.append(float(score))
        if self.stage >= self.last or len(self._recent) < self.cfg.window:
            return None
        rate = sum(self._recent) / len(self._recent)
        if rate < self.cfg.threshold:
            return None
        switch = StageSwitch(episode, self.stage, self.stage + 1, rate)
        self.switches.append(switch)
        self.stage += 1
        self._recent.clear()
        return switch
