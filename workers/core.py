"""The learner core (Acme's shape): what learns, and nothing of how episodes arrive.

``LearnerCore`` owns the model spec, the DQN (online, target, V'), the replays
(training and the stage's demonstrations), the curriculum, the epsilon schedule
and the watched-episode rule. Its public face is small:

- :meth:`add_transitions` and :meth:`add_episode` (what an adder or the Zenoh
  ingest hands it; the outcome is the curriculum's stage switch, if any);
- :meth:`step` (one update; its loss);
- :meth:`weights` (what actors follow);
- :meth:`state` / :meth:`restore` (the one resume format, ``workers.run_state``).

The one-process loop (``workers.train``) and the Zenoh learner
(``workers.learner``) are thin drivers around it; neither reaches inside.
"""

from __future__ import annotations

import sys
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray

from shared import seeding
from shared.lattice import Lattice, relocate
from shared.learning.action_selection import QPolicy
from shared.learning.checkpoint import CheckpointError, CheckpointMeta, read_checkpoint
from shared.learning.configs import RefineConfig
from shared.learning.dense import dense_network
from shared.learning.device import resolve_device
from shared.learning.dqn import DQN, linear_epsilon
from shared.learning.prioritized import PrioritizedReplay
from shared.learning.qmodels import FlatQ, QFunction, retarget
from shared.learning.replay import ReplayBuffer, Transitions
from shared.learning.spec import ModelSpec, evaluator, trainable
from shared.learning.value import ValueNet
from shared.profiling import OFF, Sections
from shared.shipped_policies import shipped_policy, shipped_tasks
from shared.tasks import TaskLayout, task_layout
from workers.config import TrainConfig
from workers.curriculum import Curriculum, StageSwitch, WatchRule
from workers.run_state import RunState, RunStateError

Priorities = NDArray[np.floating] | None
QMax = NDArray[np.float32] | None
DEMO_INDEX = 1 << 40
"""Demonstration episodes take training-stream seeds from this index on (training
episodes count from 0, so the two never share a start state in practice)."""


def _rows(replay: ReplayBuffer | None) -> Transitions | None:
    """Every row of ``replay``, oldest first; None for none."""
    if replay is None or len(replay) == 0:
        return None
    return Transitions.from_arrays(replay.state_dict())


def _relocated(t: Transitions, old: Lattice, new: Lattice) -> Transitions:
    """``t`` with each action re-indexed from lattice ``old`` onto ``new``, at the same
    executed pose (``shared.lattice.relocate``)."""
    moved = [
        relocate(old, new, int(a), (float(dx), float(dy), float(dt)))
        for a, (dx, dy, dt) in zip(t.action, t.offset, strict=True)
    ]
    action = np.asarray([m[0] for m in moved], np.int64)
    offset = np.asarray([m[1] for m in moved], np.float32).reshape(-1, 3)
    return replace(t, action=action, offset=offset)


class LearnerCore:
    """One run's learning state; see the module docstring for its interface."""

    def __init__(self, cfg: TrainConfig, saved: RunState | None = None) -> None:
        self.cfg = cfg
        self.device = resolve_device(cfg.device)
        if self.device.type == "cpu":
            torch.set_num_threads(cfg.threads)
        torch.manual_seed(seeding.int_seed(cfg.seed, "init"))
        self.explore_rng = seeding.generator(cfg.seed, "explore")
        """Exploration draws of the one-process loop (and nothing else)."""
        self.replay_rng = seeding.generator(cfg.seed, "replay")
        """Replay sampling and V' batches."""
        core = {} if saved is None else saved.section("core")
        self.options: dict[str, Any] = dict(core.get("options", cfg.task_options))
        """The task options of the current stage: what actors, evaluation and the
        checkpoint open the task with."""
        conv = replace(cfg.conv, symmetric=True) if cfg.symmetric else cfg.conv
        if cfg.fovea:
            conv = replace(conv, fovea=cfg.fovea)
        if cfg.stem_stride > 1:
            conv = replace(conv, stem_stride=cfg.stem_stride)
        off_lattice = [n for n in ("exact_demos", "explore_offsets") if getattr(cfg, n)]
        if cfg.refine != "off":
            off_lattice.append("refine")
        if off_lattice and cfg.algo != "deictic":
            raise ValueError(f"{', '.join(off_lattice)}: poses between the lattice's are deictic's")
        self.refine = RefineConfig.parse(cfg.refine)
        """Greedy actions searched between lattice poses (training and validation)."""
        if cfg.cell_search and self.refine is None:
            raise ValueError("--cell-search ranks cells for a refinement: give --refine too")
        if cfg.dense:
            if cfg.algo != "deictic" or cfg.hierarchy_eta > 0:
                raise ValueError("dense evaluation is for deictic Q' without the hierarchy")
            self.options["rotated_lattice"] = True
        if cfg.pixel_size:
            own = task_layout(cfg.task, **self.options)
            scale = own.heightmap.pixel_size / cfg.pixel_size
            self.options["pixel_size"] = cfg.pixel_size
            self.options["crop_size"] = round(own.crop_size * scale)
        layout = task_layout(cfg.task, **self.options)
        if cfg.dense:
            conv, crop = dense_network(conv, layout.crop_size)
            if crop != layout.crop_size:
                # The task's patch is what Q' sees, the height heuristic tests and
                # the checkpoint declares; task_options carry it to eval and server.
                self.options["crop_size"] = crop
        self.curriculum: Curriculum | None = None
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
        self.watch = WatchRule(0 if cfg.curriculum is None else cfg.curriculum.greedy_every)
        """Which episodes the curriculum watches (played greedily)."""
        self.layout: TaskLayout = task_layout(cfg.task, **self.options)
        self.spec = ModelSpec(
            cfg.algo,
            self.layout.lattice,
            self.layout.heightmap,
            self.layout.crop_size,
            cfg.k,
            conv,
            cfg.min_patch_height,
            cfg.hierarchy_eta,
            cfg.hand_mask,
            cfg.cell_search,
        )
        """What the model is: the checkpoint and the weights messages carry it."""
        self.parent: CheckpointMeta | None = None
        """The policy the run started from (``init_from``), or None."""
        model: QFunction = self.spec.build()
        updates = 0
        if cfg.init_from:
            model, updates = self._init_from(init_checkpoint(cfg.init_from, cfg.task), saved)
        # A checkpoint carries no V', and one fresh on a cell's few hundred maxima took
        # the fine-tuned policies apart (docs/flywheel.md): max Q' targets instead.
        dqn_cfg = cfg.dqn if self.parent is None else replace(cfg.dqn, value_target=False)
        value = ValueNet(cfg.k, self.layout.crop_size, cfg.conv) if dqn_cfg.value_target else None
        self.dqn = DQN(evaluator(model), dqn_cfg, self.device, value, updates)
        self.replay: ReplayBuffer = self._new_replay()
        self.demo_replay: ReplayBuffer | None = None
        """Oracle demonstrations of the current stage (never overwritten), or None."""
        self.demos_taken: set[int] = set()
        """Indices of this stage's demonstrations in ``demo_replay``."""
        self.stage_pretrain_due = False
        """The curriculum advanced and the new stage's ``cfg.stage_pretrain`` updates on
        its demonstrations are still to come (:meth:`pretrain_on_demos`)."""
        self.episodes = 0 if self.parent is None else self.parent.episodes
        """Training episodes added (demonstrations are not training episodes); a run
        started from a policy counts on from its checkpoint's."""
        self.cell_replay: ReplayBuffer | None = None
        """A robot cell's transitions (``add_cell_transitions``), or None before the first."""
        self.cell_demos: ReplayBuffer | None = None
        """The transitions of the cell's episodes added as demonstrations (its successes,
        with ``FlywheelConfig.cell_demos``), or None before the first."""
        self.cell_episodes = 0
        self.cell_steps = 0
        self.env_steps = 0
        """Environment steps of those episodes."""
        self.demo_steps = 0
        """Environment steps spent on demonstrations."""
        self.sections: Sections = OFF
        self.replay_restored = 0
        """Transitions read back from a saved state's replay."""
        if saved is not None:
            self.restore(saved)

    def _init_from(self, path: Path, saved: RunState | None) -> tuple[QFunction, int]:
        """Take the model, task options and counters of checkpoint ``path``; its Q-function
        (with its weights unless a saved state will restore newer ones) and updates."""
        tensors, meta = read_checkpoint(path)
        if meta.task != self.cfg.task:
            raise ValueError(f"--init-from {path} is a {meta.task} policy, not {self.cfg.task}")
        if meta.k != self.cfg.k:
            raise ValueError(f"--init-from {path} has k = {meta.k}; the run says --k {self.cfg.k}")
        self.parent = meta
        self.curriculum = None  # the checkpoint's stage is where the run stays
        self.options = dict(meta.task_options)
        self.layout = task_layout(self.cfg.task, **self.options)
        self.spec = meta.spec
        model = meta.spec.build()
        if saved is None:
            try:
                model.load_state_dict(tensors, strict=True)
            except (KeyError, RuntimeError) as e:
                raise CheckpointError(f"{path} does not match its metadata: {e}") from e
        return model, meta.step

    # ----- the stage -----
    @property
    def scene_options(self) -> dict[str, Any]:
        """The task options training scenes open with: the stage's (:attr:`options`,
        which the checkpoint declares) and the run's domain randomisation on top."""
        return {**self.options, **self.cfg.randomize.task_options()}

    @property
    def stage(self) -> int | None:
        """The curriculum stage (or the task's fixed stage option); None for neither."""
        if self.curriculum is not None:
            return self.curriculum.stage
        stage = self.options.get("stage")
        return stage if isinstance(stage, int) else None

    @property
    def final_stage(self) -> int | None:
        """The stage the early stop waits for (None: the task's own, any)."""
        return None if self.curriculum is None else self.curriculum.last

    def _stage_conditions(self) -> None:
        """The curriculum's spawn condition for the current stage, in the task options."""
        cur = self.curriculum
        if cur is not None and cur.cfg.off_lattice(int(self.options["stage"])):
            self.options["off_lattice"] = True

    def advance(self, stage: int) -> None:
        """Move to curriculum ``stage``: new lattice, same Q' weights, fresh replay
        (:meth:`add_episode` does when a stage is solved; a tool may force it).

        Stored action indices belong to the old lattice: replay is emptied, or with
        ``curriculum.keep_replay`` its rows and the demonstrations are re-indexed onto
        the new one.
        """
        keep = self.curriculum is not None and self.curriculum.cfg.keep_replay
        old_lattice = self.layout.lattice
        carried = [_rows(r) if keep else None for r in (self.replay, self.demo_replay)]
        self.options["stage"] = stage
        self._stage_conditions()
        self.layout = task_layout(self.cfg.task, **self.options)
        image = self.spec.heightmap  # the workspace grid does not change with the stage
        self.spec = self.spec.on(self.layout.lattice, image)
        online = self.q_function()
        model: QFunction
        if isinstance(online, FlatQ):
            model = online.with_new_head(self.layout.lattice)
        else:
            model = retarget(online, self.layout.lattice, image)
        value = None if self.dqn.value is None else self.dqn.value.net  # V' is lattice-free
        self.dqn = DQN(evaluator(model), self.cfg.dqn, self.device, value, self.dqn.updates)
        self.dqn.sections = self.sections
        self.replay = self._new_replay()
        self.demo_replay = None
        self.demos_taken = set()
        self.stage_pretrain_due = True
        kept, kept_demos = (
            None if t is None else _relocated(t, old_lattice, self.layout.lattice) for t in carried
        )
        if kept is not None:
            self.replay.add(kept)
        if kept_demos is not None:
            rows = len(kept_demos) + max(self.cfg.demos, 1) * self.layout.max_steps
            self.demo_replay = self._uniform_replay(rows)
            self.demo_replay.add(kept_demos)

    # ----- exploration and the watched episodes -----
    def epsilon(self, episode: int | None = None) -> float:
        """The exploration rate of training ``episode`` (default: the next one): linear
        from ``eps_start`` to ``eps_end`` over the run's episodes."""
        ep = (self.episodes if episode is None else episode) - self.first_episode
        cfg = self.cfg
        return linear_epsilon(cfg.eps_start, cfg.eps_end, ep / max(cfg.episodes - 1, 1))

    @property
    def first_episode(self) -> int:
        """The episode count the run started from: its parent's (``init_from``), else 0."""
        return 0 if self.parent is None else self.parent.episodes

    @property
    def budget(self) -> int:
        """The episode count at which the run ends: ``cfg.episodes`` more than it began at."""
        return self.first_episode + self.cfg.episodes

    def acting_policy(self, epsilon: float) -> QPolicy:
        """The online model, epsilon-greedy on this core's exploration stream (V' sees
        its selections)."""
        hook = self.dqn.selection_hook(self.replay_rng)
        return QPolicy(
            self.dqn.online,
            self.device,
            epsilon,
            self.explore_rng,
            on_q=hook,
            refine=self.refine,
            explore_offsets=self.cfg.explore_offsets,
        )

    def greedy_policy(self) -> QPolicy:
        return QPolicy(self.dqn.online, self.device, refine=self.refine)

    # ----- what adders hand in -----
    def add_transitions(
        self, t: Transitions, *, priority: Priorities = None, q_max: QMax = None
    ) -> None:
        """Transitions of a training episode into replay, with their initial ``priority``;
        ``q_max``: the max Q of each selection, made elsewhere (V' learns from them)."""
        self.replay.add(t, priority)
        self.env_steps += len(t)
        if q_max is not None:
            self.dqn.observe_selections(t, q_max, self.replay_rng)

    def add_cell_transitions(self, t: Transitions, q_max: QMax = None, demo: bool = False) -> None:
        """A robot cell's episode into the cell replay (uniform; never the curriculum's);
        ``q_max``: the server's max Q at each of its selections (V' learns from them);
        ``demo``: also into the cell's demonstrations (:meth:`step`)."""
        if self.cell_replay is None:
            self.cell_replay = self._uniform_replay(self.cfg.dqn.buffer_size)
        self.cell_replay.add(t)
        if demo:
            if self.cell_demos is None:
                self.cell_demos = self._uniform_replay(self.cfg.dqn.buffer_size)
            self.cell_demos.add(t)
        self.cell_episodes += 1
        self.cell_steps += len(t)
        if q_max is not None and np.any(q_max):
            self.dqn.observe_selections(t, q_max, self.replay_rng)

    def _uniform_replay(self, capacity: int) -> ReplayBuffer:
        """An empty uniform replay of ``capacity`` rows with this run's columns (the
        demonstrations', the cell's)."""
        crop = self.spec.crop_size
        held = (crop, crop) if self.cfg.k == 2 else None
        maps = self.cfg.dqn.replay_maps
        return ReplayBuffer(capacity, self.spec.heightmap.shape, held, maps)

    def add_episode(self, score: float, watched: bool) -> StageSwitch | None:
        """A training episode ended (its transitions are in) with ``score``, its measure
        (1/0 for solved or not; hits per attempt where its task scores attempts,
        shared.episode.EpisodeSummary.score); the stage switch it made."""
        self.episodes += 1
        if self.curriculum is None or not watched:
            return None
        switch = self.curriculum.record(self.episodes, score)
        if switch is not None:
            self.advance(switch.to_stage)
        return switch

    def demo_seeds(self) -> list[int]:
        """Reset seeds of this stage's ``cfg.demos`` oracle demonstrations, from the
        training stream (a Zenoh learner hands them to the worker that plays them)."""
        stage = self.stage or 0
        n = self.cfg.demos
        return seeding.episode_seeds(self.cfg.seed, "train", n, start=DEMO_INDEX + stage * n)

    def add_demo(self, index: int, t: Transitions) -> bool:
        """Demonstration ``index`` of this stage into ``demo_replay``; False when it is
        one already taken (or beyond ``cfg.demos``)."""
        if index >= self.cfg.demos or index in self.demos_taken:
            return False
        if self.demo_replay is None:
            self.demo_replay = self._uniform_replay(max(self.cfg.demos, 1) * self.layout.max_steps)
        self.demo_replay.add(t)
        self.demos_taken.add(index)
        self.demo_steps += len(t)
        return True

    def demos_missing(self) -> list[int]:
        """This stage's demonstrations not taken yet."""
        return [i for i in range(self.cfg.demos) if i not in self.demos_taken]

    def pretrain_on_demos(self) -> None:
        """``cfg.demo_pretrain`` updates on the demonstrations alone (DQfD's pre-training)
        before the run's first update, and ``cfg.stage_pretrain`` on a stage's own once
        the curriculum has advanced to it; none for a run resumed within a stage, which
        has learned already."""
        if self.demo_replay is None:
            return
        if self.dqn.updates == 0:
            n = self.cfg.demo_pretrain
        elif self.stage_pretrain_due:
            n = self.cfg.stage_pretrain
        else:
            return
        self.stage_pretrain_due = False
        for _ in range(n):
            self.dqn.learn(self.replay, self.replay_rng, self.demo_replay)

    # ----- learning -----
    def ready_to_learn(self) -> bool:
        """Replay holds enough transitions for the first update (with demonstrations,
        learning starts at once)."""
        d = self.cfg.dqn
        if self.demo_replay is not None and len(self.replay) > 0:
            return True
        return self._rows() >= max(d.learning_starts, d.batch_size)

    def _rows(self) -> int:
        return len(self.replay) + (0 if self.cell_replay is None else len(self.cell_replay))

    def can_sample(self) -> bool:
        """Replay (sim and cell together) holds a whole batch."""
        return self._rows() >= self.cfg.dqn.batch_size

    def step(self, cell_fraction: float = 0.0) -> float:
        """One update from replay (the demonstrations, and ``cell_fraction`` of the batch
        from the cell replay); its loss. The demonstrations are the run's oracle ones, or
        else the cell's (:meth:`add_cell_transitions`)."""
        demos = self.demo_replay if self.demo_replay is not None else self.cell_demos
        return self.dqn.learn(
            self.replay, self.replay_rng, demos, self.cell_replay, cell_fraction
        ).loss

    @property
    def updates(self) -> int:
        return self.dqn.updates

    def q_function(self) -> QFunction:
        """The online Q-function (what a checkpoint and the weights hold)."""
        return trainable(self.dqn.online)

    def weights(self) -> dict[str, torch.Tensor]:
        """The online weights, on the CPU (what actors follow)."""
        return {k: v.detach().cpu().contiguous() for k, v in self.q_function().state_dict().items()}

    def checkpoint_meta(self) -> CheckpointMeta:
        """The checkpoint metadata of the model as it is now."""
        return CheckpointMeta(
            spec=self.spec,
            task=self.cfg.task,
            step=self.dqn.updates,
            episodes=self.episodes,
            task_options=dict(self.options),
        )

    def profile(self, sections: Sections) -> None:
        """Time the parts of every update into ``sections`` from now on."""
        self.sections = sections
        self.dqn.sections = sections

    # ----- the one resume format -----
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

    def state(self, replay_rows: int | None = None, **sections: dict[str, Any]) -> RunState:
        """A snapshot of everything :meth:`restore` continues from, with at most
        ``replay_rows`` of replay (None: all; 0: none); ``sections``: the drivers' own."""
        modules, optimizers = self._modules()
        core = {
            "episodes": self.episodes,
            "env_steps": self.env_steps,
            "demo_steps": self.demo_steps,
            "updates": self.dqn.updates,
            "stage": self.stage,
            "options": self.options,
            "curriculum": None if self.curriculum is None else self.curriculum.state(),
            "rng": {
                "explore": self.explore_rng.bit_generator.state,
                "replay": self.replay_rng.bit_generator.state,
            },
        }
        replay = None if replay_rows == 0 else self.replay.state_dict(replay_rows)
        return RunState.of(modules, optimizers, {"core": core, **sections}, replay)

    def restore(self, state: RunState) -> None:
        """Continue from :meth:`state` (this core was built with its options)."""
        core = state.section("core")
        if core.get("stage") != self.stage:
            raise RunStateError(f"a state of stage {core.get('stage')}, the run at {self.stage}")
        modules, optimizers = self._modules()
        state.restore(modules, optimizers)
        self.replay_restored = 0
        if state.replay is not None:
            try:
                self.replay.load_state_dict(state.replay)
                self.replay_restored = len(self.replay)
            except (KeyError, ValueError) as e:  # data: replay refills
                print(f"not restoring replay: {e}", file=sys.stderr)
        self.episodes = int(core["episodes"])
        self.env_steps = int(core["env_steps"])
        self.demo_steps = int(core.get("demo_steps", 0))
        self.dqn.updates = int(core["updates"])
        if self.curriculum is not None and core.get("curriculum") is not None:
            self.curriculum.restore(core["curriculum"])
        self.explore_rng.bit_generator.state = core["rng"]["explore"]
        self.replay_rng.bit_generator.state = core["rng"]["replay"]

    def _new_replay(self) -> ReplayBuffer:
        d, hm_shape = self.cfg.dqn, self.spec.heightmap.shape
        crop = self.spec.crop_size
        held = (crop, crop) if self.cfg.k == 2 else None
        if d.prioritized:
            return PrioritizedReplay(
                d.buffer_size, hm_shape, held, d.per_alpha, d.per_beta, d.per_eps, d.replay_maps
            )
        return self._uniform_replay(d.buffer_size)


def init_checkpoint(ref: str, task: str) -> Path:
    """The checkpoint ``--init-from`` names: a file, or a task whose policy ships."""
    path = Path(ref)
    if path.is_file():
        return path
    if ref in shipped_tasks():
        if ref != task:
            raise ValueError(
                f"--init-from {ref}: the shipped {ref} policy cannot start a {task} run"
            )
        return shipped_policy(ref)
    raise ValueError(
        f"--init-from {ref!r}: no such checkpoint file, nor a task with a shipped policy"
    )
