"""The actor-learner wire format: versioned msgpack envelopes, never pickle.

Every message is one msgpack map::

    {"v": WIRE_VERSION, "kind": "transitions" | "weights" | "control",
     "meta": {...},                     # a pydantic model, validated on decode
     "arrays": {name: {"dtype": "<f4", "shape": [...], "data": <raw bytes>}},
     "blob": <bytes> | None}            # weights: the safetensors file, as bytes

Arrays travel as raw little-endian numpy bytes with their dtype and shape;
decoding checks the dtype against a whitelist and the byte count against the
shape. Every size is bounded before it is used (message bytes, arrays per
message, dimensions per array, rows per dimension) and computed with Python
integers, so no declared shape can overflow into a false match. Anything that
does not parse raises :class:`WireError` (:class:`UnknownVersion` for another
version), so a receiver can drop the message and count it; an unforeseen
exception inside a decoder is turned into a WireError too, so no bytes from
the network can raise anything else. ``docs/distributed.md`` documents the
fields.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any, Literal, TypeVar

import msgpack
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from shared.learning.configs import RefineConfig
from shared.learning.replay import Transitions

WIRE_VERSION = 1
Kind = Literal["transitions", "weights", "control"]
Source = Literal["sim", "cell"]
Label = Literal["sim", "depth", "operator"]
_DTYPES = frozenset({"<f4", "<f8", "<i8", "<i4", "|u1", "|b1"})
_M = TypeVar("_M", bound=BaseModel)
_T = TypeVar("_T")
MAX_MESSAGE_BYTES = 256 * 2**20
"""Largest envelope a decoder reads (weights of the biggest model are a few MB)."""
MAX_ARRAYS = 32
"""Most arrays one message may carry (a k = 2 transitions message has 13)."""
MAX_NDIM = 8
"""Most dimensions one array may declare."""
MAX_DIM = 2**31 - 1
"""Largest extent of one dimension."""
MAX_DEMOS = 1000
"""Most oracle demonstrations per curriculum stage one request may ask for."""


class WireError(ValueError):
    """A message that cannot be decoded: malformed, truncated or of the wrong kind."""


class UnknownVersion(WireError):
    """A well-formed envelope of a wire version this code does not speak."""


class WireMeta(BaseModel):
    """The base of every message's meta: closed, frozen, validated on decode."""

    model_config = ConfigDict(extra="forbid", frozen=True, arbitrary_types_allowed=True)


class TransitionsMeta(WireMeta):
    """One episode's transitions from one worker (the arrays hold the steps)."""

    worker_id: str = Field(min_length=1, max_length=200)
    incarnation: int = Field(ge=0)
    """Random per worker process, so a restarted worker's sequence restarts cleanly."""
    seq: int = Field(ge=0)
    """Batch number within (worker_id, incarnation): 0, 1, 2, ..."""
    stage: int | None = None
    """Curriculum stage the episode ran on (None for tasks without stages)."""
    weights_version: int = Field(ge=-1)
    """Version of the weights that acted (-1: none yet)."""
    epsilon: float = Field(ge=0.0, le=1.0)
    episode_return: float
    success: bool
    score: float | None = Field(default=None, ge=0.0, le=1.0)
    """The episode's measure where its task scores attempts, not episodes: hits per
    attempt (shared.episode.EpisodeSummary.score; stack-rect's stacks per place), which the
    learner's curriculum counts; None: ``success`` is the measure."""
    steps: int = Field(ge=1)
    demo: int = Field(default=-1, ge=-1, le=MAX_DEMOS - 1)
    """Index of the oracle demonstration this episode is (a :class:`DemoRequest`'s), for
    the learner's demonstrations, not its replay; -1: a training episode."""
    source: Source = "sim"
    """Who played it: a sim worker, or a robot cell (the cell replay, ``docs/flywheel.md``)."""
    label: Label | None = None
    """A cell episode's reward came from: the simulator's own check ('sim', the twin),
    the task's check on the next heightmap ('depth'), or an operator ('operator')."""
    served_version: str = Field(default="", max_length=64)
    """A cell episode: the policy server's version that chose its actions ('' otherwise)."""


class DemoRequest(WireMeta):
    """The learner asks one worker to play oracle demonstrations of the current stage."""

    worker_id: str = Field(min_length=1, max_length=200)
    """The worker that plays them (the others ignore the request)."""
    stage: int | None = None
    indices: list[int] = Field(max_length=MAX_DEMOS)
    """Demonstrations still missing at the learner: index i is played from ``seeds[i]``."""
    seeds: list[int] = Field(max_length=MAX_DEMOS)
    """Reset seed of each demonstration of the stage (the run's training stream)."""

    @field_validator("indices")
    @classmethod
    def _in_range(cls, v: list[int]) -> list[int]:
        if any(not 0 <= i < MAX_DEMOS for i in v):
            raise ValueError(f"demonstration indices lie in [0, {MAX_DEMOS})")
        return v


class ControlMeta(WireMeta):
    """What the learner broadcasts a few times a second: task, stage, epsilon, progress."""

    learner_id: str
    task: str
    task_options: dict[str, Any] = Field(default_factory=dict)
    stage: int | None = None
    epsilon: float = Field(ge=0.0, le=1.0)
    gamma: float = Field(ge=0.0, le=1.0)
    """Discount, for the actors' initial priorities."""
    weights_version: int = Field(ge=-1)
    updates: int = Field(ge=0)
    episodes: int = Field(ge=0)
    greedy_every: int = Field(default=0, ge=0)
    """Workers play every n-th episode greedily (epsilon 0): the episodes the curriculum
    watches (workers.curriculum); 0: none."""
    stop: bool = False
    """The run is over: workers exit."""
    demos: DemoRequest | None = None
    """Oracle demonstrations the learner still needs for this stage, and who plays them."""
    acks: dict[str, tuple[int, int]] = Field(default_factory=dict)
    """worker id -> (incarnation, seq) of the last episode the learner took off its queue:
    a worker keeps at most a few episodes in flight beyond it (flow control)."""
    refine: str = Field(default="off", max_length=32)
    """Greedy actions searched between lattice poses and executed there: 'off' or CxOxT
    (the run's ``TrainConfig.refine``)."""
    explore_offsets: bool = False
    """Exploratory actions executed between lattice poses (``TrainConfig.explore_offsets``)."""
    exact_demos: bool = False
    """Demonstrations at the oracle's own pose (``TrainConfig.exact_demos``)."""

    @field_validator("refine")
    @classmethod
    def _refine_spelled(cls, v: str) -> str:
        return RefineConfig.spelled(v)  # ValueError: pydantic's ValidationError, a WireError


@dataclass(frozen=True, eq=False)
class Message:
    """A decoded message."""

    kind: Kind
    meta: BaseModel
    arrays: dict[str, NDArray[Any]]
    blob: bytes | None


PRIORITY = "priority"
"""An array beside the transition columns: the actors' initial (Ape-X) priorities."""
Q_MAX = "q_max"
"""An array beside the transition columns: max Q of each action selection, V's targets."""


def encode(
    kind: Kind,
    meta: BaseModel,
    arrays: Mapping[str, NDArray[Any]] | None = None,
    blob: bytes | None = None,
) -> bytes:
    """One envelope of ``kind``; arrays are sent little-endian and C-contiguous."""
    packed: dict[str, dict[str, Any]] = {}
    for name, a in (arrays or {}).items():
        le = np.ascontiguousarray(a, dtype=a.dtype.newbyteorder("<"))
        if le.dtype.str not in _DTYPES:
            raise ValueError(f"array {name!r}: dtype {le.dtype.str} is not sendable")
        packed[name] = {"dtype": le.dtype.str, "shape": list(le.shape), "data": le.tobytes()}
    envelope = {
        "v": WIRE_VERSION,
        "kind": kind,
        "meta": meta.model_dump(mode="json"),
        "arrays": packed,
        "blob": blob,
    }
    return msgpack.packb(envelope, use_bin_type=True)


def decode(raw: bytes, kind: Kind, model: type[BaseModel]) -> Message:
    """Parse and validate one envelope of ``kind`` whose meta is a ``model``; raises
    WireError on anything wrong."""
    return guard(_decode, raw, kind, model)


def guard(fn: Callable[..., _T], raw: bytes, *args: Any) -> _T:
    """``fn(raw, *args)`` with any exception but a WireError turned into one.

    The checks below are meant to catch every malformed message themselves; this is
    the backstop that keeps a missed case from killing a receive thread. Its errors
    keep their cause (``__cause__``), so tests can tell a backstop catch from a check.
    """
    if not isinstance(raw, bytes | bytearray | memoryview):
        raise WireError(f"a message is bytes, not {type(raw).__name__}")
    if len(raw) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(raw)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        return fn(raw, *args)
    except WireError:
        raise
    except Exception as e:  # a missed case: still a malformed message, not a crash
        raise WireError(f"undecodable message: {type(e).__name__}: {e}") from e


def _decode(raw: bytes, kind: Kind, model: type[BaseModel]) -> Message:
    try:
        env = msgpack.unpackb(raw, raw=False, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated types on bad bytes
        raise WireError(f"not a msgpack envelope: {type(e).__name__}: {e}") from None
    if not isinstance(env, dict):
        raise WireError("envelope is not a map")
    if env.get("v") != WIRE_VERSION:
        raise UnknownVersion(f"wire version {env.get('v')!r}, expected {WIRE_VERSION}")
    if env.get("kind") != kind:
        raise WireError(f"expected a {kind} message, got {env.get('kind')!r}")
    blob = env.get("blob")
    if blob is not None and not isinstance(blob, bytes):
        raise WireError("blob is not bytes")
    arrays = _arrays(env.get("arrays"))
    meta = _validate(model, env.get("meta"))
    return Message(kind, meta, arrays, blob)


def _shape(name: object, shape: object) -> tuple[int, ...]:
    """A declared shape, checked: a short list of non-negative, bounded ints (no bools)."""
    if not isinstance(shape, list) or len(shape) > MAX_NDIM:
        raise WireError(f"array {name!r}: bad shape {shape!r}")
    for n in shape:
        if type(n) is not int or not 0 <= n <= MAX_DIM:
            raise WireError(f"array {name!r}: bad shape {shape!r}")
    return tuple(shape)


def _arrays(packed: object) -> dict[str, NDArray[Any]]:
    if not isinstance(packed, dict):
        raise WireError("arrays is not a map")
    if len(packed) > MAX_ARRAYS:
        raise WireError(f"{len(packed)} arrays, at most {MAX_ARRAYS}")
    out: dict[str, NDArray[Any]] = {}
    for name, spec in packed.items():
        if not isinstance(name, str):
            raise WireError(f"array name {name!r} is not a string")
        if not isinstance(spec, dict):
            raise WireError(f"array {name!r} is not a map")
        dtype, data = spec.get("dtype"), spec.get("data")
        if not isinstance(dtype, str) or dtype not in _DTYPES:
            raise WireError(f"array {name!r}: dtype {dtype!r} not allowed")
        shape = _shape(name, spec.get("shape"))
        if not isinstance(data, bytes):
            raise WireError(f"array {name!r}: data is not bytes")
        dt = np.dtype(dtype)
        # Python ints: a product of bounded extents cannot wrap around as int64 would.
        if math.prod(shape) * dt.itemsize != len(data):
            raise WireError(f"array {name!r}: {len(data)} bytes do not fill shape {shape}")
        out[name] = np.frombuffer(data, dtype=dt).reshape(shape)
    return out


def _validate(model: type[_M], meta: object) -> _M:
    if not isinstance(meta, dict):
        raise WireError(f"bad {model.__name__}: not a map")
    try:
        return model.model_validate(meta)
    except ValidationError as e:
        raise WireError(f"bad {model.__name__}: {e.error_count()} errors") from None
    except (TypeError, KeyError, AttributeError, IndexError, ValueError) as e:
        # Nested types (ModelSpec's lattice, heightmap) validate in their own
        # constructors, whose errors pydantic does not all wrap.
        raise WireError(f"bad {model.__name__}: {type(e).__name__}: {e}") from None


@dataclass(frozen=True, eq=False)
class TransitionsMsg:
    """A decoded, shape-checked transitions message: one episode's columns."""

    meta: TransitionsMeta
    transitions: Transitions
    priority: NDArray[np.float32]
    """(steps,) initial priorities."""
    q_max: NDArray[np.float32]
    """(steps,) max Q of each step's action selection (for V' on the learner)."""


def encode_transitions(
    meta: TransitionsMeta,
    transitions: Transitions,
    priority: NDArray[np.floating],
    q_max: NDArray[np.floating] | None = None,
) -> bytes:
    """One episode's columns; ``q_max`` defaults to zeros (an actor that computes none)."""
    qm = np.zeros(len(transitions), np.float32) if q_max is None else q_max
    arrays = {
        **transitions.arrays(),
        PRIORITY: np.asarray(priority, np.float32),
        Q_MAX: np.asarray(qm, np.float32),
    }
    arrays["terminated"] = arrays["terminated"].astype(np.bool_)
    return encode("transitions", meta, arrays)


def decode_transitions(raw: bytes) -> TransitionsMsg:
    """A transitions message whose columns all agree on the episode's number of steps."""
    return guard(_decode_transitions, raw)


def _decode_transitions(raw: bytes) -> TransitionsMsg:
    msg = _decode(raw, "transitions", TransitionsMeta)
    assert isinstance(msg.meta, TransitionsMeta)
    a, n = dict(msg.arrays), msg.meta.steps
    priority, q_max = a.pop(PRIORITY, None), a.pop(Q_MAX, None)
    if priority is None or q_max is None:
        raise WireError("transitions arrays lack the priorities or the selection maxima")
    try:
        t = Transitions.from_arrays(a)
    except ValueError as e:
        raise WireError(f"bad transitions: {e}") from None
    if len(t) != n or priority.shape != (n,) or q_max.shape != (n,):
        raise WireError(f"transitions arrays do not all have {n} steps")
    unknown = set(a) - set(t.arrays())
    if unknown:  # a left-out defaulted column (Transitions.DEFAULTED) reads as zeros
        raise WireError(f"transitions arrays {sorted(unknown)} are not columns of a record")
    return TransitionsMsg(msg.meta, t, priority.astype(np.float32), q_max.astype(np.float32))


def encode_control(meta: ControlMeta) -> bytes:
    return encode("control", meta)


def decode_control(raw: bytes) -> ControlMeta:
    """A control message's meta."""
    return guard(_decode_control, raw)


def _decode_control(raw: bytes) -> ControlMeta:
    msg = _decode(raw, "control", ControlMeta)
    assert isinstance(msg.meta, ControlMeta)
    return msg.meta
