"""The learner's resumable state: one safetensors file of tensors plus JSON, never pickle.

Tensors: ``online/*``, ``target/*`` and ``value/*`` (V', if any) state dicts, and
the optimizers' per-parameter tensors as ``optim/<name>/<param>/<key>``. JSON
(the safetensors header's ``deictic_learner`` entry): the optimizers' param
groups and non-tensor state, plus the run's counters (updates, episodes, env
steps, stage, epsilon, weights version). Written to a temporary file and moved
into place with ``os.replace``, so a reader (or a restart after ``kill -9``)
only ever sees a whole file.

Beside it, ``replay.safetensors`` holds the replay buffer's rows (oldest first,
bounded in bytes: the newest rows that fit) and, for prioritized replay, their
sum-tree leaves, with JSON naming the counters it was written at. A learner
killed with ``kill -9`` restarts with both, so it loses only the transitions
that arrived after the last checkpoint.
"""

from __future__ import annotations

import json
import zipfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from safetensors import SafetensorError, safe_open
from safetensors.numpy import load_file as load_numpy
from safetensors.numpy import save_file as save_numpy
from safetensors.torch import load_file, save_file

from shared.atomic import atomic_write

STATE_KEY = "deictic_learner"
STATE_VERSION = 1
REPLAY_KEY = "deictic_replay"
REPLAY_VERSION = 1
COMPRESSED_SUFFIX = ".npz"
"""Replay files with this suffix are written compressed (:func:`save_replay`)."""


class LearnerStateError(ValueError):
    """A learner state file that cannot be read back."""


SUCCESSORS = (("next_image", "image"), ("next_held", "held"))
"""Replay columns whose row i is usually, bit for bit, the other column's row i + 1: an
episode's next heightmap (and held patch) is its next transition's state."""
PACKED = "_packed_"
"""Prefix of the mask column naming which successor rows :func:`pack_successors` left out."""


def _bits(a: NDArray[Any]) -> NDArray[Any]:
    """The array's bytes as unsigned integers: equal exactly when bit for bit equal
    (-0.0 and 0.0 differ; a NaN equals itself)."""
    return a.view(np.dtype(f"u{a.dtype.itemsize}"))


def pack_successors(arrays: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
    """The columns with each successor row that equals the next row's state left out, and
    a mask (``_packed_<column>``) saying which; :func:`unpack_successors` undoes it."""
    out = dict(arrays)
    for succ, state in SUCCESSORS:
        if succ not in arrays or state not in arrays or PACKED + succ in arrays:
            continue
        nxt, cur = arrays[succ], arrays[state]
        n = len(nxt)
        same = np.zeros(n, dtype=bool)
        if n > 1 and nxt.shape == cur.shape and nxt.dtype == cur.dtype:
            rows = _bits(nxt[:-1]).reshape(n - 1, -1) == _bits(cur[1:]).reshape(n - 1, -1)
            same[:-1] = rows.all(axis=1)
        out[succ] = np.ascontiguousarray(nxt[~same])
        out[PACKED + succ] = same
    return out


def unpack_successors(arrays: dict[str, NDArray[Any]]) -> dict[str, NDArray[Any]]:
    """Columns as they were before :func:`pack_successors` (a file without masks passes
    through unchanged)."""
    out = dict(arrays)
    for succ, state in SUCCESSORS:
        same = out.pop(PACKED + succ, None)
        if same is None:
            continue
        kept, cur = out[succ], out[state]
        last_left_out = len(same) > 0 and bool(same[-1])  # the last row has no next row
        if int((~same).sum()) != len(kept) or len(same) != len(cur) or last_left_out:
            raise ValueError(f"packed replay column {succ!r} does not match its mask")
        full = np.empty_like(cur)
        full[~same] = kept
        full[:-1][same[:-1]] = cur[1:][same[:-1]]
        out[succ] = full
    return out


@dataclass(frozen=True)
class Counters:
    """Where the run stood when the state was written."""

    updates: int
    episodes: int
    env_steps: int
    stage: int | None
    epsilon: float
    weights_version: int


def flatten_optimizer(
    name: str, opt: torch.optim.Optimizer
) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """An optimizer's state dict as (tensors, JSON-able rest)."""
    sd = opt.state_dict()
    tensors: dict[str, torch.Tensor] = {}
    scalars: dict[str, dict[str, Any]] = {}
    for pid, st in sd["state"].items():
        for key, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim/{name}/{pid}/{key}"] = v.detach().cpu().contiguous()
            else:
                scalars.setdefault(str(pid), {})[key] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def unflatten_optimizer(
    name: str, tensors: dict[str, torch.Tensor], rest: dict[str, Any]
) -> dict[str, Any]:
    """The state dict :func:`flatten_optimizer` took apart."""
    state: dict[int, dict[str, Any]] = {}
    prefix = f"optim/{name}/"
    for k, v in tensors.items():
        if k.startswith(prefix):
            pid, key = k[len(prefix) :].split("/", 1)
            state.setdefault(int(pid), {})[key] = v
    for pid, st in rest["scalars"].items():
        state.setdefault(int(pid), {}).update(st)
    return {"state": state, "param_groups": rest["param_groups"]}


def save_state(
    path: Path,
    modules: dict[str, torch.nn.Module],
    optimizers: dict[str, torch.optim.Optimizer],
    counters: Counters,
    extra: dict[str, Any] | None = None,
) -> None:
    """Write modules, optimizers, counters and ``extra`` (JSON) atomically to ``path``."""
    tensors: dict[str, torch.Tensor] = {}
    for name, m in modules.items():
        for k, v in m.state_dict().items():
            tensors[f"{name}/{k}"] = v.detach().cpu().contiguous()
    optim: dict[str, Any] = {}
    for name, opt in optimizers.items():
        t, rest = flatten_optimizer(name, opt)
        tensors.update(t)
        optim[name] = rest
    meta = {
        "version": STATE_VERSION,
        "counters": asdict(counters),
        "optim": optim,
        "extra": extra or {},
    }
    atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata={STATE_KEY: json.dumps(meta)}))


def save_replay(path: Path, state: dict[str, NDArray[Any]], counters: Counters) -> None:
    """Write a replay buffer's ``state_dict()`` atomically, tagged with ``counters``.

    A ``.npz`` path is written deflate-compressed (:data:`COMPRESSED_SUFFIX`): heightmaps
    of a few objects on a bare table shrink about 80-fold, so a 10k-transition buffer
    of 100 x 100 heightmaps (800 MB in memory) takes about 10 MB on disk; and each
    successor heightmap that is the next row's state is stored once
    (:func:`pack_successors`; in an episode's rows all but the last are). Any other
    path is written as safetensors. Both are lossless and read back by :func:`load_replay`.
    """
    meta = {"version": REPLAY_VERSION, "counters": asdict(counters)}
    arrays = {k: np.ascontiguousarray(v) for k, v in state.items()}
    if path.suffix == COMPRESSED_SUFFIX:
        if REPLAY_KEY in arrays:
            raise ValueError(f"replay column name {REPLAY_KEY!r} is reserved")
        columns: dict[str, Any] = {
            **pack_successors(arrays),
            REPLAY_KEY: np.frombuffer(json.dumps(meta).encode(), dtype=np.uint8),
        }

        def write(tmp: str) -> None:
            with open(tmp, "wb") as f:  # a file object: savez would append ".npz"
                np.savez_compressed(f, **columns)

        atomic_write(path, write)
        return
    atomic_write(path, lambda tmp: save_numpy(arrays, tmp, metadata={REPLAY_KEY: json.dumps(meta)}))


def load_replay(path: Path) -> tuple[dict[str, NDArray[Any]], Counters]:
    """A replay state file's arrays and counters, or raise LearnerStateError."""
    try:
        if path.suffix == COMPRESSED_SUFFIX:
            with np.load(path, allow_pickle=False) as z:
                arrays = {k: z[k] for k in z.files}
            meta = json.loads(arrays.pop(REPLAY_KEY).tobytes().decode())
            arrays = unpack_successors(arrays)
        else:
            with safe_open(str(path), framework="np") as f:
                header = f.metadata() or {}
            meta = json.loads(header[REPLAY_KEY])
            arrays = load_numpy(str(path))
        version, counters = meta.get("version"), Counters(**meta["counters"])
    except (
        SafetensorError,
        OSError,
        KeyError,
        TypeError,
        ValueError,
        zipfile.BadZipFile,
    ) as e:
        raise LearnerStateError(f"{path}: {e}") from e
    if version != REPLAY_VERSION:
        raise LearnerStateError(f"replay state version {version!r}")
    return arrays, counters


@dataclass(frozen=True, eq=False)
class LoadedState:
    """A learner state read back from disk."""

    counters: Counters
    tensors: dict[str, torch.Tensor]
    optim: dict[str, Any]
    extra: dict[str, Any] = field(default_factory=dict)
    """What the writer added as JSON (the learner: the episodes its replay holds)."""

    def module(self, name: str) -> dict[str, torch.Tensor]:
        prefix = f"{name}/"
        return {k[len(prefix) :]: v for k, v in self.tensors.items() if k.startswith(prefix)}

    def optimizer(self, name: str) -> dict[str, Any]:
        return unflatten_optimizer(name, self.tensors, self.optim[name])

    def restore(
        self, modules: dict[str, torch.nn.Module], optimizers: dict[str, torch.optim.Optimizer]
    ) -> None:
        """Load every module and optimizer saved under the same names."""
        try:
            for name, m in modules.items():
                m.load_state_dict(self.module(name), strict=True)
            for name, opt in optimizers.items():
                opt.load_state_dict(self.optimizer(name))
        except (KeyError, RuntimeError, ValueError) as e:
            raise LearnerStateError(f"learner state does not fit this model: {e}") from e


def load_state(path: Path) -> LoadedState:
    """Read a learner state file, or raise LearnerStateError."""
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        tensors = load_file(str(path))
        meta = json.loads(header[STATE_KEY])
        if meta.get("version") != STATE_VERSION:
            raise LearnerStateError(f"learner state version {meta.get('version')!r}")
        extra = meta.get("extra") or {}
        return LoadedState(Counters(**meta["counters"]), tensors, meta["optim"], dict(extra))
    except (SafetensorError, OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise LearnerStateError(f"{path}: {e}") from e
