"""Checkpoints: one safetensors file, weights plus JSON metadata, never unpickled.

The metadata (under the safetensors header key ``deictic``) is everything a
consumer needs to rebuild the Q-function and to check its input: algorithm,
task, network shape, lattice, crop size, heightmap contract, k, training step
and code version. Loading reads tensors and JSON only, so opening a checkpoint
from a stranger cannot execute code.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from shared import __version__
from shared.atomic import atomic_write
from shared.learning.qmodels import QFunction
from shared.learning.spec import ModelSpec

FORMAT_VERSION = 1
META_KEY = "deictic"


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint declares: the model's spec plus the run's counters.

    In the file the spec's fields sit at the top level of the JSON, beside the
    counters (the layout of format 1).
    """

    spec: ModelSpec
    """Architecture, lattice, heightmap contract, k and masks."""
    task: str
    step: int
    """Gradient updates performed."""
    episodes: int
    """Training episodes run."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """Options the task was built with (e.g. its curriculum stage)."""
    code_version: str = __version__
    format_version: int = FORMAT_VERSION
    card: dict[str, Any] | None = None
    """A shipped policy's model card (task, stage, recipe, seed, training command, code
    version, held-out success with its interval; :func:`with_card`); None otherwise."""

    # The spec's fields, read through (what most consumers look at).
    @property
    def algo(self) -> str:
        return self.spec.algo

    @property
    def k(self) -> int:
        return self.spec.k

    @property
    def crop_size(self) -> int:
        return self.spec.crop_size

    def to_json(self) -> str:
        d = {f.name: getattr(self, f.name) for f in fields(self) if f.name != "spec"}
        if d["card"] is None:
            del d["card"]  # a training checkpoint's header is as it always was
        return json.dumps({**self.spec.to_dict(), **d}, separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> CheckpointMeta:
        d = json.loads(text)
        if not isinstance(d, dict):
            raise CheckpointError("checkpoint metadata is not a JSON object")
        if d.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint format {d.get('format_version')!r} is not {FORMAT_VERSION}"
            )
        spec_keys = {f.name for f in fields(ModelSpec)}
        try:
            spec = ModelSpec.from_dict({k: v for k, v in d.items() if k in spec_keys})
        except ValueError as e:
            raise CheckpointError(f"checkpoint model spec is invalid: {e}") from e
        return cls(spec=spec, **{k: v for k, v in d.items() if k not in spec_keys})


def save_checkpoint(path: str | Path, model: QFunction, meta: CheckpointMeta) -> None:
    """Write weights and metadata atomically: a reader never sees half a file."""
    _write(
        Path(path), {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}, meta
    )


def _write(path: Path, tensors: dict[str, torch.Tensor], meta: CheckpointMeta) -> None:
    header = {META_KEY: meta.to_json()}
    # 0644: others (a server running as its own user) read it too.
    atomic_write(path, lambda tmp: save_file(tensors, tmp, metadata=header), 0o644)


def weights_sha256(tensors: dict[str, torch.Tensor]) -> str:
    """SHA-256 of a checkpoint's weights alone: each tensor's name, dtype, shape and bytes,
    in name order. A card cannot hold the hash of the file it is written into, so a card
    names this (checkable from the shipped file) beside the run's checkpoint file hash."""
    h = hashlib.sha256()
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        h.update(f"{name}\0{t.dtype}\0{tuple(t.shape)}\0".encode())
        h.update(t.reshape(-1).view(torch.uint8).numpy().tobytes())
    return h.hexdigest()


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes (a run's ``best.safetensors``, as a release manifest has it)."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def with_card(src: str | Path, dst: str | Path, card: dict[str, Any]) -> CheckpointMeta:
    """Copy checkpoint ``src`` to ``dst`` with ``card`` in its metadata (a shipped policy).
    The card gains ``weights_sha256`` (:func:`weights_sha256`) and, unless it names one,
    ``checkpoint_sha256``: the hash of ``src``, the file the run chose."""
    tensors, meta = read_checkpoint(src)
    card = {**card, "weights_sha256": weights_sha256(tensors)}
    card.setdefault("checkpoint_sha256", file_sha256(src))
    meta = replace(meta, card=card)
    _write(Path(dst), tensors, meta)
    return meta


def read_checkpoint(path: str | Path) -> tuple[dict[str, torch.Tensor], CheckpointMeta]:
    """Tensors and metadata of a checkpoint file, or CheckpointError."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"checkpoint {path} does not exist")
    try:
        with safe_open(str(path), framework="pt") as f:
            header = f.metadata() or {}
        tensors = load_file(str(path))
    except (SafetensorError, OSError, ValueError) as e:
        raise CheckpointError(f"{path} is not a safetensors checkpoint: {e}") from e
    if META_KEY not in header:
        raise CheckpointError(f"{path} has no deictic metadata")
    try:
        meta = CheckpointMeta.from_json(header[META_KEY])
    except (TypeError, KeyError, json.JSONDecodeError) as e:
        raise CheckpointError(f"{path} has malformed metadata: {e}") from e
    return tensors, meta


def load_model(
    path: str | Path, device: torch.device | str = "cpu"
) -> tuple[QFunction, CheckpointMeta]:
    """Rebuild the Q-function a checkpoint holds, with its weights loaded."""
    tensors, meta = read_checkpoint(path)
    try:
        model = meta.spec.build()
        model.load_state_dict(tensors, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path} does not match its metadata: {e}") from e
    return model.to(device).eval(), meta
