"""The actor worker (Ape-X style): act epsilon-greedily with the learner's weights.

An actor keeps the task, the policy and the weights it follows; everything
else is a client it holds:

- its :class:`~workers.learner_link.LearnerLink` brings control (task, options,
  stage, epsilon, gamma) and versioned weights, taken in between steps, so an
  episode never stalls on them;
- its :class:`~shared.episode_writer.EpisodeWriter` publishes each finished
  episode, with credit, resends and the ledger.

Each episode carries each step's initial priority |r + gamma max_a' Q(s', a') -
Q(s, a)|, computed here with the local weights. Run one with
``python -m workers.actor CONFIG_JSON`` (``workers.launch`` does) or ``deictic worker``.
"""

from __future__ import annotations

import json
import os
import sys

import numpy as np
import torch

from shared import seeding
from shared.abstraction import HistoryTracker
from shared.episode import PassiveObserver, Step, StepRecorder, StopEpisode, run_episode
from shared.episode_writer import EpisodeWriter, PlayedEpisode
from shared.learning.action_selection import OraclePolicy, QPolicy
from shared.learning.configs import RefineConfig
from shared.learning.device import resolve_device
from shared.learning.replay import Transitions
from shared.tasks import Task, make_task
from shared.transport import Keys, open_session
from workers.config import ActorConfig
from workers.curriculum import WatchRule
from workers.learner_link import LearnerLink, ModelCopy


class _Priorities(PassiveObserver):
    """Gathers an episode's steps with their initial priorities, and takes in new weights
    between steps; when the model itself changed (a new stage) the episode is void.

    A step's priority |r + gamma max_a' Q(s', a') - Q(s, a)| takes max Q(s') from the
    next step's selection, or from one more evaluation when the episode is cut at
    its step limit.
    """

    def __init__(self, link: LearnerLink, copy: ModelCopy, policy: QPolicy, gamma: float) -> None:
        self.link, self.copy, self.policy, self.gamma = link, copy, policy, gamma
        self.steps: list[Step] = []
        self.priority: list[float] = []

    def _settle(self, q_next_max: float) -> None:
        last = self.steps[-1]
        q = last.decision.q
        assert q is not None
        self.priority.append(abs(last.result.reward + self.gamma * q_next_max - q))

    def step(self, step: Step) -> None:
        if self.steps:
            self._settle(float(step.decision.info["q_max"]))
        self.steps.append(step)
        if step.result.terminated:
            self._settle(0.0)
        elif step.done:
            q_next = self.policy.q_values(step.result.observation, step.next_state)
            self._settle(float(q_next.max()))
        else:
            self.link.update()  # new weights are taken between steps
            if self.link.model is not self.copy:
                raise StopEpisode  # the model changed (new stage): this episode is void


class Actor:
    """One worker: a task, a policy copy, a link and a writer; :meth:`run` acts until told
    to stop."""

    def __init__(self, cfg: ActorConfig) -> None:
        self.cfg = cfg
        keys = Keys(cfg.run)
        device = resolve_device(cfg.device)
        if device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        self.rng = seeding.generator(cfg.seed, "explore")
        self.episodes = 0
        self.demos = 0
        """Oracle demonstrations played for a learner that asked (wire.DemoRequest)."""
        self._demos_played: set[tuple[str, int | None, int]] = set()
        """(learner id, stage, index) of the demonstrations played: each once per learner."""
        self.task: Task | None = None
        self._task_key: tuple[str, str] | None = None
        self.session = open_session(cfg.transport)
        self.link = LearnerLink(self.session, keys, cfg.follow, device, cfg.worker_id)
        self.writer = EpisodeWriter(
            self.session,
            keys.transitions(cfg.worker_id),
            cfg.worker_id,
            self.link,
            self.orphaned,
            cfg.ledger,
        )

    def close(self) -> None:
        if self.task is not None:
            self.task.close()
            self.task = None
        self.writer.close()
        self.session.close()

    def _ready(self) -> bool:
        """Control and weights of the same stage are in hand, and the task matches them."""
        c, p = self.link.control, self.link.model
        if c is None or p is None or p.stage != c.stage:
            return False
        key = (c.task, repr(sorted(c.task_options.items())))
        if key != self._task_key:
            if self.task is not None:
                self.task.close()
            self.task = make_task(c.task, **c.task_options)
            self._task_key = key
            self.task.reset(seed=self.cfg.seed)
        return True

    def orphaned(self) -> bool:
        """The launcher that started us (``parent_pid``) is gone."""
        return bool(self.cfg.parent_pid) and os.getppid() != self.cfg.parent_pid

    def run(self) -> int:
        """Act until the learner says stop (or ``max_episodes``); returns episodes published.

        Without a learner (none yet, or its control stopped) the actor does not act:
        acting into the void only burns a core. It waits on the next message with a
        back-off sleep (20 ms doubling to ``idle_max_s``), so it idles at near-zero CPU
        and resumes the moment control arrives again.
        """
        idle, waiting = 0.0, False
        link, wid = self.link, self.cfg.worker_id
        while True:
            if self.orphaned():
                print(f"worker {wid}: parent gone, exiting", file=sys.stderr)
                return self.episodes
            link.update()
            if link.stopped():
                return self.episodes
            if not link.learner_alive() or not self._ready():
                if not link.learner_alive() or not self.writer.heard():
                    self.writer.lost_sight()
                if not waiting and not link.learner_alive():
                    print(f"worker {wid}: waiting for the learner", file=sys.stderr)
                    waiting = True
                idle = min(max(2 * idle, 0.02), self.cfg.follow.idle_max_s)
                link.wait(idle)
                continue
            if waiting:
                print(f"worker {wid}: learner found, acting", file=sys.stderr)
            idle, waiting = 0.0, False
            self.writer.follow(link.control)
            due = self._demo_due()
            if due is not None:
                self.play_demo(*due)
                continue
            self.run_episode()
            if self.cfg.max_episodes and self.episodes >= self.cfg.max_episodes:
                return self.episodes

    def run_episode(self) -> None:
        """One epsilon-greedy episode, published as one message."""
        c, copy, task = self.link.control, self.link.model, self.task
        assert c is not None and copy is not None and task is not None
        eps = WatchRule(c.greedy_every).epsilon(self.episodes, c.epsilon)
        policy = QPolicy(
            copy.model,
            copy.device,
            eps,
            self.rng,
            always_q=True,
            refine=RefineConfig.parse(c.refine),
            explore_offsets=c.explore_offsets,
        )
        episode = _Priorities(self.link, copy, policy, c.gamma)
        tracker = HistoryTracker(copy.spec.k, task.crop_size)
        start = seeding.episode_seed(self.cfg.seed, "train", self.episodes)
        summary = run_episode(task, policy, tracker, (episode,), seed=start)
        if summary.stopped:
            return
        q_max = np.asarray([s.decision.info["q_max"] for s in episode.steps], np.float32)
        played = PlayedEpisode(summary, c.stage, copy.version, eps)
        transitions = Transitions.of_steps(episode.steps)
        if self.writer.write(played, transitions, np.asarray(episode.priority), q_max):
            self.episodes += 1

    def _demo_due(self) -> tuple[int, int] | None:
        """(index, reset seed) of the next demonstration the learner asks of us, if any."""
        c = self.link.control
        r = None if c is None else c.demos
        if c is None or r is None or r.worker_id != self.cfg.worker_id or r.stage != c.stage:
            return None
        for i in r.indices:
            if i < len(r.seeds) and (c.learner_id, r.stage, i) not in self._demos_played:
                return i, r.seeds[i]
        return None

    def play_demo(self, index: int, seed: int) -> None:
        """Play demonstration ``index`` with the task's oracle on the current lattice and
        publish it like an episode (acknowledged, resent), marked as a demonstration."""
        c, copy, task = self.link.control, self.link.model, self.task
        assert c is not None and copy is not None and task is not None
        self._demos_played.add((c.learner_id, c.stage, index))
        recorder = StepRecorder()
        policy = OraclePolicy(task, copy.spec.lattice, exact=c.exact_demos)
        tracker = HistoryTracker(copy.spec.k, task.crop_size)
        summary = run_episode(task, policy, tracker, (recorder,), seed=seed)
        if summary.stopped or not recorder.steps:
            return
        n = len(recorder.steps)
        ones, zeros = np.ones(n, np.float32), np.zeros(n, np.float32)
        played = PlayedEpisode(summary, c.stage, copy.version, 0.0, demo=index)
        if self.writer.write(played, Transitions.of_steps(recorder.steps), ones, zeros):
            self.demos += 1


def run_actor(cfg: ActorConfig) -> int:
    """Run one worker until its learner stops; returns the episodes it published."""
    actor = Actor(cfg)
    try:
        return actor.run()
    finally:
        actor.close()


def main(argv: list[str] | None = None) -> int:
    """``python -m workers.actor CONFIG_JSON``: one worker from an ActorConfig as JSON
    (the embedded launcher's entry point); prints the episodes it published."""
    args = sys.argv[1:] if argv is None else argv
    if len(args) != 1:
        print("usage: python -m workers.actor CONFIG_JSON", file=sys.stderr)
        return 2
    cfg = ActorConfig.from_json(args[0])
    episodes = run_actor(cfg)
    print(json.dumps({"worker": cfg.worker_id, "episodes": episodes}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
