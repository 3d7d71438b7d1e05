"""The weights message of the actor-learner wire (``shared.wire`` has the envelope).

It lives with the workers because it carries the model's description
(:class:`~shared.learning.spec.ModelSpec`, which needs torch); the envelope,
transitions and control messages are torch-free in ``shared.wire``, so the
robot client publishes cell episodes in the same format.
"""

from __future__ import annotations

import numpy as np
from pydantic import Field, field_validator

from shared.learning.spec import ModelSpec
from shared.wire import TransitionsMsg, WireError, WireMeta, decode, encode, guard


class WeightsMeta(WireMeta):
    """A versioned set of online Q weights; the blob is the safetensors state dict."""

    version: int = Field(ge=0)
    updates: int = Field(ge=0)
    stage: int | None = None
    model: ModelSpec
    """The model the weights belong to (the actor builds it and its fastest evaluator)."""

    @field_validator("model")
    @classmethod
    def _buildable(cls, spec: ModelSpec) -> ModelSpec:
        spec.check()
        return spec


def encode_weights(meta: WeightsMeta, safetensors_bytes: bytes) -> bytes:
    return encode("weights", meta, blob=safetensors_bytes)


def decode_weights(raw: bytes) -> tuple[WeightsMeta, bytes]:
    """A weights message: its meta and the safetensors blob (parsed by the receiver)."""
    return guard(_decode_weights, raw)


def _decode_weights(raw: bytes) -> tuple[WeightsMeta, bytes]:
    msg = decode(raw, "weights", WeightsMeta)
    assert isinstance(msg.meta, WeightsMeta)
    if msg.blob is None:
        raise WireError("weights message without a blob")
    return msg.meta, msg.blob


def fits_model(msg: TransitionsMsg, spec: ModelSpec) -> bool:
    """Whether a decoded episode's arrays fit model ``spec``: heightmap and held-patch
    shapes, action indices on its lattice, every number finite, each offset within the
    heightmap's extent and a quarter turn (``shared.lattice.pose_offset``'s range)."""
    t = msg.transitions
    if t.image.shape[1:] != spec.heightmap.shape or (t.held is not None) != (spec.k == 2):
        return False
    if t.held is not None and t.held.shape[1:] != (spec.crop_size, spec.crop_size):
        return False
    n = spec.lattice.size
    finite = (t.reward, t.image, t.next_image, t.hand, t.next_hand, msg.priority, t.offset)
    if not all(np.isfinite(a).all() for a in finite):
        return False
    extent = max(spec.heightmap.shape) * spec.heightmap.pixel_size
    near = np.all(np.abs(t.offset[:, :2]) <= extent) and np.all(
        np.abs(t.offset[:, 2]) <= np.pi / 2 + 1e-6
    )
    return bool(np.all((t.action >= 0) & (t.action < n)) and near)
