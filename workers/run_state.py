"""A run's resumable state: the one format both drivers write and read.

A run directory's ``state.safetensors`` holds the tensors of the learner core
(``online/*``, ``target/*`` and ``value/*`` state dicts, and the optimizers'
per-parameter tensors as ``optim/<name>/<param>/<key>``) and, as JSON in its
header, everything else a resumed run continues from: the optimizers' param
groups and scalars, the core's counters, curriculum, options and random
streams, the run log's best choice and clock, and what the driver adds (the
Zenoh learner: the episodes its replay holds, the weights version). Never pickle.

Beside it, ``state_replay.npz`` holds the replay rows (oldest first, at most the
newest ``max_rows``) deflate-compressed, each successor heightmap that equals the
next row's state stored once (:func:`pack_successors`): a 10k-transition buffer of
100 x 100 heightmaps (800 MB in memory) takes about 10 MB.

Both are written to a temporary file and moved into place (``shared.atomic``),
the replay first, so a reader, or a restart after ``kill -9``, sees a whole state:
the replay of a state is never newer than it. ``kill -9`` loses only what came
after the last save.
"""

from __future__ import annotations

import json
import threading
import zipfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from numpy.typing import NDArray
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from shared.atomic import atomic_write

STATE_FILE = "state.safetensors"
"""The run's resumable state, in its output directory."""
REPLAY_FILE = "state_replay.npz"
"""The replay rows that go with it."""
STATE_KEY = "deictic_state"
STATE_VERSION = 2
REPLAY_KEY = "deictic_replay"
REPLAY_VERSION = 2


class RunStateError(ValueError):
    """A run state that cannot be read back, or does not fit the run."""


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


def module_tensors(modules: dict[str, torch.nn.Module]) -> dict[str, torch.Tensor]:
    """Every module's state dict under ``<name>/``, copied to the CPU (a snapshot)."""
    return {
        f"{name}/{k}": v.detach().to("cpu", copy=True).contiguous()
        for name, m in modules.items()
        for k, v in m.state_dict().items()
    }


@dataclass(frozen=True, eq=False)
class RunState:
    """A snapshot of a run: tensors, JSON sections, replay rows."""

    tensors: dict[str, torch.Tensor]
    doc: dict[str, Any]
    """JSON sections by owner: ``optim``, ``core``, ``log``, and the driver's own."""
    replay: dict[str, NDArray[Any]] | None = None
    """The replay's ``state_dict`` rows (None: not saved, or not read back)."""

    @classmethod
    def of(
        cls,
        modules: dict[str, torch.nn.Module],
        optimizers: dict[str, torch.optim.Optimizer],
        doc: dict[str, Any],
        replay: dict[str, NDArray[Any]] | None,
    ) -> RunState:
        tensors = module_tensors(modules)
        optim: dict[str, Any] = {}
        for name, opt in optimizers.items():
            t, rest = flatten_optimizer(name, opt)
            tensors.update({k: v.clone() for k, v in t.items()})
            optim[name] = rest
        return cls(tensors, {**doc, "optim": json.loads(json.dumps(optim))}, replay)

    def module(self, name: str) -> dict[str, torch.Tensor]:
        prefix = f"{name}/"
        return {k[len(prefix) :]: v for k, v in self.tensors.items() if k.startswith(prefix)}

    def restore(
        self, modules: dict[str, torch.nn.Module], optimizers: dict[str, torch.optim.Optimizer]
    ) -> None:
        """Load every module and optimizer saved under the same names."""
        try:
            for name, m in modules.items():
                m.load_state_dict(self.module(name), strict=True)
            for name, opt in optimizers.items():
                saved = unflatten_optimizer(name, self.tensors, self.doc["optim"][name])
                opt.load_state_dict(saved)
        except (KeyError, RuntimeError, ValueError) as e:
            raise RunStateError(f"the saved state does not fit this model: {e}") from e

    def section(self, name: str) -> dict[str, Any]:
        """One owner's JSON section ({} when the writer had none)."""
        value = self.doc.get(name) or {}
        return dict(value)


def has_run_state(out: Path) -> bool:
    """Whether ``out`` holds a run state to resume."""
    return (out / STATE_FILE).is_file()


def save_run_state(out: Path, state: RunState) -> None:
    """Write ``state`` into run directory ``out``: the replay, then the state, each atomically."""
    if state.replay is not None:
        save_replay(out / REPLAY_FILE, state.replay)
    meta = json.dumps({"version": STATE_VERSION, **state.doc}, default=str)
    tensors = state.tensors
    atomic_write(out / STATE_FILE, lambda tmp: save_file(tensors, tmp, metadata={STATE_KEY: meta}))


class BackgroundSaver:
    """Writes run states off the caller's thread (compressing replay takes seconds), one
    at a time: a new save waits for the one before."""

    def __init__(self) -> None:
        self._thread: threading.Thread | None = None

    def save(self, out: Path, state: RunState, wait: bool = False) -> None:
        self.join()
        self._thread = threading.Thread(target=save_run_state, args=(out, state), name="save")
        self._thread.start()
        if wait:
            self.join()

    def join(self) -> None:
        if self._thread is not None:
            self._thread.join()
            self._thread = None


def load_run_state(out: Path, with_replay: bool = True) -> RunState:
    """The run state in ``out``, or raise RunStateError (a missing replay file is no error:
    the replay refills)."""
    path = out / STATE_FILE
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        tensors = load_file(str(path))
        doc = json.loads(header[STATE_KEY])
    except (SafetensorError, OSError, KeyError, TypeError, json.JSONDecodeError) as e:
        raise RunStateError(f"{path}: {e}") from e
    if doc.pop("version", None) != STATE_VERSION:
        raise RunStateError(f"{path}: not a run state of this version ({STATE_VERSION})")
    replay = None
    if with_replay and (out / REPLAY_FILE).is_file():
        replay = load_replay(out / REPLAY_FILE)
    return RunState(tensors, doc, replay)


def save_replay(path: Path, state: dict[str, NDArray[Any]]) -> None:
    """Write a replay buffer's ``state_dict()`` atomically, deflate-compressed and with
    successor rows packed (:func:`pack_successors`); lossless (:func:`load_replay`)."""
    arrays = {k: np.ascontiguousarray(v) for k, v in state.items()}
    if REPLAY_KEY in arrays:
        raise ValueError(f"replay column name {REPLAY_KEY!r} is reserved")
    meta = json.dumps({"version": REPLAY_VERSION}).encode()
    columns: dict[str, Any] = {
        **pack_successors(arrays),
        REPLAY_KEY: np.frombuffer(meta, dtype=np.uint8),
    }

    def write(tmp: str) -> None:
        with open(tmp, "wb") as f:  # a file object: savez would append ".npz"
            np.savez_compressed(f, **columns)

    atomic_write(path, write)


def load_replay(path: Path) -> dict[str, NDArray[Any]]:
    """A replay file's arrays, or raise RunStateError."""
    try:
        with np.load(path, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
        meta = json.loads(arrays.pop(REPLAY_KEY).tobytes().decode())
        arrays = unpack_successors(arrays)
    except (OSError, KeyError, TypeError, ValueError, zipfile.BadZipFile) as e:
        raise RunStateError(f"{path}: {e}") from e
    if meta.get("version") != REPLAY_VERSION:
        raise RunStateError(f"{path}: replay version {meta.get('version')!r}")
    return arrays
