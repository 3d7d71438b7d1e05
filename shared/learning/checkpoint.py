"""Checkpoints: one safetensors file, weights plus JSON metadata, never unpickled.

The metadata (under the safetensors header key ``deictic``) is everything a
consumer needs to rebuild the Q-function and to check its input: algorithm,
task, network shape, lattice, crop size, heightmap contract, k, training step
and code version. Loading reads tensors and JSON only, so opening a checkpoint
from a stranger cannot execute code.
"""

from __future__ import annotations

import json
import os
import tempfile
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError, safe_open
from safetensors.torch import load_file, save_file

from shared import __version__
from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.learning.networks import ConvConfig
from shared.learning.qmodels import QFunction, build_qmodel

FORMAT_VERSION = 1
META_KEY = "deictic"


class CheckpointError(ValueError):
    """A checkpoint file is missing, unreadable or inconsistent."""


@dataclass(frozen=True)
class CheckpointMeta:
    """What a checkpoint declares about the policy it holds."""

    algo: str
    task: str
    k: int
    crop_size: int
    network: dict[str, Any]
    lattice: dict[str, Any]
    heightmap: dict[str, Any]
    step: int
    """Gradient updates performed."""
    episodes: int
    """Training episodes run."""
    task_options: dict[str, Any] = field(default_factory=dict)
    """Options the task was built with (e.g. its curriculum stage)."""
    min_patch_height: float = 0.0
    """Height heuristic threshold in metres (0: off)."""
    hierarchy_eta: float = 0.0
    """Fraction of positions the Q1'/Q2' hierarchy examines (0: no hierarchy)."""
    hand_mask: bool = False
    """Only the effectors the gripper state makes sense of (qmodels.hand_keep)."""
    code_version: str = __version__
    format_version: int = FORMAT_VERSION

    def to_json(self) -> str:
        return json.dumps(asdict(self), separators=(",", ":"))

    @classmethod
    def from_json(cls, text: str) -> CheckpointMeta:
        d = json.loads(text)
        if d.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"checkpoint format {d.get('format_version')!r} is not {FORMAT_VERSION}"
            )
        return cls(**d)


def save_checkpoint(path: str | Path, model: QFunction, meta: CheckpointMeta) -> None:
    """Write weights and metadata atomically: a reader never sees half a file."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()}
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    os.close(fd)
    try:
        save_file(tensors, tmp, metadata={META_KEY: meta.to_json()})
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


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
        model = build_qmodel(
            meta.algo,
            Lattice.from_dict(meta.lattice),
            HeightmapContract.from_dict(meta.heightmap),
            meta.crop_size,
            meta.k,
            ConvConfig.from_dict(meta.network),
            meta.min_patch_height,
            meta.hierarchy_eta,
            meta.hand_mask,
        )
        model.load_state_dict(tensors, strict=True)
    except (KeyError, TypeError, ValueError, RuntimeError) as e:
        raise CheckpointError(f"{path} does not match its metadata: {e}") from e
    return model.to(device).eval(), meta
