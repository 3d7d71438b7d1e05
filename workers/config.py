"""What one training run is: its settings (``TrainConfig``) and how it ended.

Every field is documented where it is declared, and its metadata says the rest
(:mod:`shared.settings`): the ``deictic train`` flag, the source of its
default, whether a resumed run may change it. The recipes, the flags,
``settings.json`` and the resume check are all derived from these fields.
"""

from __future__ import annotations

import json
import os
import re
import socket
from collections.abc import Callable, Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from shared.control_link import FollowConfig
from shared.learning.configs import ConvConfig, DQNConfig, RefineConfig
from shared.settings import run_field, setting
from shared.transport import TransportConfig
from workers.curriculum import CurriculumConfig
from workers.evaluate import EvalResult
from workers.randomization import Randomization
from workers.rate_limit import RateLimitConfig

PublishFn = Callable[[str, Path, str], Any]
"""Pushes a checkpoint file to a policy server: (url, path, token)."""


def _fovea(text: str) -> int:
    """0 (no foveated patch) or a sample spacing >= 2."""
    try:
        v = int(text)
    except ValueError:
        raise ValueError(f"expected 0 (off) or a spacing >= 2, got {text!r}") from None
    if v < 0 or v == 1:
        raise ValueError(f"expected 0 (off) or a spacing >= 2, got {v}")
    return v


@dataclass(frozen=True)
class TrainConfig:
    """One training run: what to learn, how, and where to write it."""

    task: str = run_field()
    """Registered task name."""
    algo: str = run_field("deictic")
    """'deictic' (Q' over deictic patches) or 'dqn' (flat dueling baseline)."""
    episodes: int = setting(1000, flag="--episodes", low=1, resume=True)
    """Training episodes; epsilon decays linearly over all of them."""
    seed: int = run_field(0)
    """Every random stream of the run derives from it (shared.seeding): training and
    validation episodes, exploration, replay sampling, network init, the workers."""
    out: Path = run_field(Path("runs/default"))
    """Output directory."""
    k: int = setting(1, flag="--k", low=1, high=2)
    """Abstract-state history (Eq. 3): 1, or 2 with the held-object patch."""
    eps_start: float = setting(
        1.0, flag="--eps-start", low=0.0, high=1.0, source="paper §2.2 (1.0, linear decay)"
    )
    """Initial exploration rate."""
    eps_end: float = setting(0.1, source="paper §2.2 (0.1)")
    """Final exploration rate."""
    eval_every: int = setting(50, flag="--eval-every", low=0, resume=True)
    """Episodes between greedy evaluations; 0 evaluates only at the end."""
    eval_episodes: int = setting(50, flag="--eval-episodes", low=1, resume=True)
    """Validation episodes per greedy evaluation: the same validation-stream scenes each time."""
    device: str = run_field("auto")
    """'auto', 'cpu' or 'cuda'."""
    threads: int = run_field(1)
    """torch intra-op threads on the CPU."""
    progress: bool = run_field(True)
    """Show a progress bar."""
    min_patch_height: float = setting(0.0, flag="--min-patch-height", low=0.0)
    """Height heuristic (§4): skip poses whose patch is lower than this (m) everywhere; 0: off."""
    hierarchy_eta: float = setting(0.0, flag="--eta", low=0.0, high=1.0)
    """Q1'/Q2' hierarchy (§4): share of positions Q2' examines; 0 is off."""
    hand_mask: bool = setting(False, flag="--hand-mask")
    """Only picks with an empty hand and places holding (qmodels.hand_keep)."""
    cell_search: bool = setting(False, flag="--cell-search")
    """A cell value Q'_c of its own, trained on the targets of every action executed in
    a lattice cell, ranks the lattice, and refinement (``refine``) then searches Q' about
    its best: for a tolerance finer than the lattice (qmodels.CellQ)."""
    dense: bool = setting(False, flag="--dense")
    """Exact dense evaluation of every action (rotated lattice, valid convolutions).

    Deictic on a simulated task: the task gets a rotated lattice, and Q' valid
    convolutions on the smallest patch at least the task's crop that they see whole
    (shared.learning.dense.dense_network)."""
    symmetric: bool = setting(False, flag="--symmetric")
    """Gripper symmetry: Q' exactly invariant to a half turn of its patch, the same grasp.

    Sets ``conv.symmetric`` (shared.learning.networks)."""
    fovea: int = setting(0, flag="--fovea", parse=_fovea)
    """M >= 2: also a foveated patch, samples M px apart (M times the context); 0: off.

    Sets ``conv.fovea`` (shared.learning.networks)."""
    stem_stride: int = setting(1, flag="--stem-stride", low=1)
    """S >= 2: the first convolution at stride S with a wider kernel, for a heightmap S
    times finer (``pixel_size``) at about today's cost; 1: as the paper.

    Sets ``conv.stem_stride`` (shared.learning.networks)."""
    pixel_size: float = setting(0.0, flag="--pixel-size", low=0.0)
    """Metres per heightmap pixel of a simulated task; 0 keeps the task's (5 mm).

    The task renders its heightmap at it, and its patch keeps its extent (the crop
    side scaled); the checkpoint declares both, so evaluation and the server see
    the same grid."""
    curriculum: CurriculumConfig | None = setting(None, switch="--curriculum")
    """Advance through the task's stages as each is solved (from ``stage``, default 1)."""
    randomize: Randomization = setting(default_factory=Randomization)
    """Domain randomisation of the training scenes (workers.randomization); the
    checkpoint declares the task without it."""
    task_options: Mapping[str, Any] = run_field(default_factory=dict)
    """Task config overrides, e.g. split and stage of a simulated task."""
    dqn: DQNConfig = setting(default_factory=DQNConfig)
    """The DQN update's hyperparameters."""
    conv: ConvConfig = run_field(default_factory=ConvConfig)
    """The network's shape (paper §2.2: conv+relu+pool 16, 32, stride 3; fc 48); not a
    recipe setting yet."""
    resume: bool = run_field(False)
    """Continue the run in ``out`` from its saved state (``state/``), exactly where it
    stood; without it a run starts afresh."""
    save_every: int = run_field(100)
    """Training episodes between saves of the resumable state (and at the end)."""
    demos: int = setting(0, flag="--demos", low=0)
    """Oracle demonstration episodes per stage (DQfD), kept in their own replay.

    Played at the start of each stage and learned from with DQfD's large-margin
    loss (0: none)."""
    demo_pretrain: int = setting(0, flag="--demo-pretrain", low=0)
    """Updates on the demonstrations alone before acting (DQfD's pre-training)."""
    stage_pretrain: int = setting(0, flag="--stage-pretrain", low=0)
    """Updates on a new curriculum stage's demonstrations alone, once they are in and
    before the stage's first episode (DQfD's pre-training at every stage); 0: at the
    run's first stage only (``demo_pretrain``)."""
    exact_demos: bool = setting(False, flag="--exact-demos")
    """Demonstrations execute the oracle's own pose instead of the nearest lattice
    action's, and are learned at that pose (``Decision.offset``): the precision a task
    whose tolerance is finer than its lattice asks for (deictic only)."""
    refine: str = setting("off", flag="--refine", parse=RefineConfig.spelled)
    """Greedy actions of training and validation searched between lattice poses
    (shared.learning.refine, ``CxOxT``), executed and learned where they were found;
    'off': the lattice's (deictic only)."""
    explore_offsets: bool = setting(False, flag="--explore-offsets")
    """Exploratory actions executed at a pose drawn uniformly within half a lattice step
    and half an orientation step of the drawn lattice action, and learned there, so
    Q' sees the poses between the lattice's (deictic only)."""
    stop_after: int = setting(0, flag="--stop-after", low=0, resume=True)
    """Early stop: end once this many validation evaluations in a row at the final stage
    reach ``stop_success``; 0 runs the whole budget.

    The final stage is the curriculum's last, or the task's own without one. Chosen
    on validation episodes only."""
    stop_success: float = setting(0.95, flag="--stop-success", low=0.0, high=1.0, resume=True)
    """Validation success that counts towards ``stop_after``."""
    init_from: str = setting("", flag="--init-from")
    """Start from this policy instead of fresh weights: a checkpoint file, or a task name
    for its shipped policy ('': none). The run takes the checkpoint's model, task options
    (its stage) and counters, and trains without a curriculum (docs/flywheel.md)."""
    recipe: Mapping[str, Any] = run_field(default_factory=dict)
    """The resolved settings with the source of each (workers.recipes); written to
    settings.json. Empty for a config built in code."""


@dataclass(frozen=True)
class FlywheelConfig:
    """A learner that fine-tunes on a robot cell's episodes (docs/flywheel.md)."""

    cell_fraction: float = setting(0.5, flag="--cell-fraction", low=0.0, high=1.0)
    """Share of each batch drawn from the cell replay once it holds transitions (all of
    it while the sim replay is empty: a learner without sim workers)."""
    push_every_cells: int = setting(0, flag="--push-every-cells", low=0)
    """Offer a new version to the policy server after every N accepted cell episodes;
    0: at every checkpoint instead."""
    gate_episodes: int = setting(0, flag="--gate-episodes", low=0)
    """Sim validation episodes a version plays before a push (workers.gate); 0: no gate."""
    gate_margin: float = setting(0.05, flag="--gate-margin", low=0.0, high=1.0)
    """A version is pushed only when its gate success is at most this far below that of
    the policy the run started from."""
    cell_demos: bool = setting(False, flag="--cell-demos")
    """The cell's successful episodes are also demonstrations: each update adds
    ``dqn.demo.batch`` of their transitions with DQfD's large-margin loss, so the actions
    that worked on the cell outscore the rest (docs/flywheel.md). A run with oracle
    demonstrations of its own (``demos``) keeps learning from those instead."""


@dataclass(frozen=True)
class LearnerConfig:
    """The distributed learner."""

    train: TrainConfig
    """Task, algorithm, episodes, epsilon schedule, DQN and curriculum, as for one process
    (``train.resume``: continue from the run state in ``train.out``)."""
    transport: TransportConfig
    """The learner's Zenoh session (a router that listens, or a client of a router)."""
    run: str = "default"
    """Run name: the ``<run>`` of the key expressions."""
    publish_every: int = setting(20, flag="--publish-every", low=1)
    """K: updates between weight publications."""
    checkpoint_every: int = setting(500, flag="--checkpoint-every", low=1)
    """M: updates between checkpoints (policy and run state)."""
    replay_checkpoint_mb: float = 512.0
    """Most megabytes of replay each checkpoint writes (its newest rows); 0: none."""
    rate: RateLimitConfig | None = None
    """Samples-per-insert limiter; None: one update per transition, like one process."""
    queue_size: int = 64
    """Messages the receive queue holds before Zenoh's callback blocks."""
    control_every_s: float = 0.5
    """Seconds between control broadcasts."""
    status_every_s: float = 1.0
    """Seconds between metric rows and status updates."""
    tensorboard: bool = True
    """Also write TensorBoard scalars under ``out/tb``."""
    publish: tuple[str, PublishFn, str] | None = None
    """(url, publish_checkpoint function, token): push each checkpoint to a policy server."""
    flywheel: FlywheelConfig = field(default_factory=FlywheelConfig)
    """Cell episodes: their share of the batch, when to push, the gate."""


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

    def summary(self) -> dict[str, Any]:
        """The run's one JSON line (what ``deictic train`` prints)."""
        return {
            "out": str(self.out),
            "checkpoint": str(self.checkpoint),
            "best": None if self.best is None else str(self.best),
            **self.final_eval.to_dict(),
            "env_steps": self.env_steps,
            "updates": self.updates,
            "wall_s": round(self.wall_s, 2),
            "episodes_done": self.episodes,
            "interrupted": self.interrupted,
            "solved": self.solved,
        }


@dataclass(frozen=True)
class ActorConfig:
    """One actor worker process."""

    transport: TransportConfig
    """How to reach the learner (or the router in front of it)."""
    run: str = setting("default", flag="--run")
    """Run name: the <run> in the key expressions deictic/<run>/*."""
    worker_id: str = field(default_factory=lambda: default_worker_id())
    """Names this worker's transitions key (unique per host and process by default)."""
    seed: int = setting(0, flag="--seed", low=0)
    """Seeds the task and exploration (worker i should get its own)."""
    device: str = setting("cpu", flag="--device")
    """'auto', 'cpu' or 'cuda'."""
    threads: int = setting(1, flag="--threads", low=1)
    """torch CPU threads."""
    max_episodes: int = setting(0, flag="--episodes", low=0)
    """Stop after this many episodes (0: until the learner says stop)."""
    follow: FollowConfig = field(default_factory=FollowConfig)
    """Weight queries, flow-control credit and back-off without a learner."""
    parent_pid: int = setting(0, flag="--parent-pid", low=0)
    """Exit once this process is no longer our parent (an embedded launcher); 0: never."""
    ledger: Path | None = setting(None, flag="--ledger")
    """Append one CSV row per published episode here: worker, incarnation, seq, time
    (shared.episode_writer)."""

    def to_json(self) -> str:
        """This config as JSON (what ``python -m workers.actor`` reads)."""
        return json.dumps(asdict(self), default=str)

    @classmethod
    def from_json(cls, text: str) -> ActorConfig:
        d: dict[str, Any] = json.loads(text)
        d["transport"] = TransportConfig.from_dict(d["transport"])
        d["follow"] = FollowConfig(**d["follow"])
        d["ledger"] = None if d.get("ledger") is None else Path(d["ledger"])
        return cls(**d)


def default_worker_id() -> str:
    """``<hostname>-<pid>``: unique across containers, where every pid may be 1."""
    host = re.sub(r"[^A-Za-z0-9_.-]", "-", socket.gethostname()) or "host"
    return f"{host}-{os.getpid()}"
