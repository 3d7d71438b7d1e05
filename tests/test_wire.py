"""The actor-learner wire format: round trips, and every kind of bad message is a WireError."""

from __future__ import annotations

import copy
import random
from collections.abc import Callable
from dataclasses import replace
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shared.heightmap import HeightmapContract
from shared.lattice import Lattice
from shared.learning.configs import ConvConfig
from shared.learning.replay import Transitions
from shared.learning.spec import ModelSpec
from shared.wire import (
    MAX_DEMOS,
    MAX_MESSAGE_BYTES,
    WIRE_VERSION,
    ControlMeta,
    DemoRequest,
    TransitionsMeta,
    UnknownVersion,
    WireError,
    decode_control,
    decode_transitions,
    encode_control,
    encode_transitions,
)
from workers.wire import WeightsMeta, decode_weights, encode_weights


def episode(steps: int = 3, side: int = 5, k2: bool = False) -> tuple[Transitions, np.ndarray]:
    """An episode's transition columns and initial priorities."""
    rng = np.random.default_rng(0)
    held = (np.zeros((steps, 3, 3), np.float32), np.ones((steps, 3, 3), np.float32))
    t = Transitions(
        image=rng.random((steps, side, side), dtype=np.float32),
        hand=np.zeros(steps, np.float32),
        held=held[0] if k2 else None,
        action=np.arange(steps, dtype=np.int64),
        reward=np.ones(steps, np.float32),
        next_image=rng.random((steps, side, side), dtype=np.float32),
        next_hand=np.ones(steps, np.float32),
        next_held=held[1] if k2 else None,
        terminated=np.array([0.0] * (steps - 1) + [1.0], np.float32),
    )
    return t, np.full(steps, 0.5, np.float32)


def encode(m: TransitionsMeta, ep: tuple[Transitions, np.ndarray]) -> bytes:
    return encode_transitions(m, *ep)


def meta(steps: int = 3, seq: int = 0) -> TransitionsMeta:
    return TransitionsMeta(
        worker_id="w0",
        incarnation=7,
        seq=seq,
        stage=None,
        weights_version=2,
        epsilon=0.3,
        episode_return=1.0,
        success=True,
        steps=steps,
    )


@pytest.mark.parametrize("k2", [False, True])
def test_transitions_round_trip(k2: bool) -> None:
    t, priority = episode(k2=k2)
    msg = decode_transitions(encode(meta(), (t, priority)))
    assert msg.meta == meta()
    assert set(msg.transitions.arrays()) == set(t.arrays())
    for name, v in t.arrays().items():
        np.testing.assert_array_equal(msg.transitions.arrays()[name], v)
        assert msg.transitions.arrays()[name].dtype == v.dtype
    np.testing.assert_array_equal(msg.priority, priority)


def test_big_endian_input_is_sent_little_endian() -> None:
    t, priority = episode()
    big = replace(t, image=t.image.astype(">f4"), next_image=t.next_image.astype(">f4"))
    raw = encode(meta(), (big, priority))
    assert msgpack.unpackb(raw, raw=False)["arrays"]["image"]["dtype"] == "<f4"
    msg = decode_transitions(raw)
    assert msg.transitions.image.dtype.str == "<f4"
    np.testing.assert_array_equal(msg.transitions.image, t.image)


def test_weights_and_control_round_trip() -> None:
    spec = ModelSpec(
        "deictic",
        Lattice.grid(3, 3, 0.05),
        HeightmapContract((9, 9), 0.01, (0, 0)),
        5,
        1,
        ConvConfig(),
    )
    wm = WeightsMeta(version=3, updates=60, stage=2, model=spec)
    got, blob = decode_weights(encode_weights(wm, b"\x00\x01safetensors"))
    assert blob == b"\x00\x01safetensors"
    assert got.model.same_as(spec) and (got.version, got.stage) == (3, 2)
    cm = ControlMeta(
        learner_id="abc",
        task="grid-disk-5",
        epsilon=0.5,
        gamma=0.9,
        weights_version=3,
        updates=60,
        episodes=10,
        acks={"w0": (7, 4)},
        demos=DemoRequest(worker_id="w0", stage=1, indices=[2, 5], seeds=list(range(8))),
    )
    assert decode_control(encode_control(cm)) == cm
    with pytest.raises(ValueError, match="demonstration indices"):
        DemoRequest(worker_id="w0", indices=[MAX_DEMOS], seeds=[])


def _envelope(**over: object) -> bytes:
    env = msgpack.unpackb(encode(meta(), episode()), raw=False)
    env.update(over)
    return msgpack.packb(env, use_bin_type=True)


def test_unknown_version_is_its_own_error() -> None:
    with pytest.raises(UnknownVersion):
        decode_transitions(_envelope(v=WIRE_VERSION + 1))


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"\xc1",  # never-used msgpack byte
        msgpack.packb([1, 2, 3]),
        msgpack.packb({"v": WIRE_VERSION, "kind": "transitions"}),
    ],
)
def test_garbage_is_a_wire_error(raw: bytes) -> None:
    with pytest.raises(WireError):
        decode_transitions(raw)


def test_wrong_kind_and_bad_fields_are_wire_errors() -> None:
    raw = encode(meta(), episode())
    with pytest.raises(WireError):
        decode_weights(raw)
    with pytest.raises(WireError):
        decode_transitions(_envelope(meta={**meta().model_dump(), "seq": -1}))
    with pytest.raises(WireError):
        decode_transitions(_envelope(meta={**meta().model_dump(), "extra": 1}))
    env = msgpack.unpackb(raw, raw=False)
    env["arrays"]["image"]["dtype"] = "O"  # objects would need pickle
    with pytest.raises(WireError, match="dtype"):
        decode_transitions(msgpack.packb(env, use_bin_type=True))
    env = msgpack.unpackb(raw, raw=False)
    env["arrays"]["image"]["shape"] = [3, 5, 6]  # bytes do not fill it
    with pytest.raises(WireError, match="bytes"):
        decode_transitions(msgpack.packb(env, use_bin_type=True))
    env = msgpack.unpackb(raw, raw=False)
    del env["arrays"]["priority"]
    with pytest.raises(WireError, match="arrays"):
        decode_transitions(msgpack.packb(env, use_bin_type=True))
    with pytest.raises(WireError, match="steps"):
        decode_transitions(encode(meta(steps=4), episode(steps=3)))


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(min_value=0, max_value=10_000), flip=st.integers(0, 255))
def test_truncated_or_corrupted_never_crashes(cut: int, flip: int) -> None:
    raw = bytearray(encode(meta(), episode()))
    cut %= len(raw)
    truncated = bytes(raw[:cut])
    with pytest.raises(WireError):
        decode_transitions(truncated)
    raw[cut] ^= flip or 1
    try:
        msg = decode_transitions(bytes(raw))
    except WireError:
        return
    assert msg.meta.steps == 3  # a flip inside array data still decodes, consistently


# ----- mutation fuzzing: every decoder, every kind of damage -----

FUZZ_INPUTS = 10_000
"""Mutated inputs each decoder must turn into WireError (the issue asks for >= 10,000)."""
_NASTY: list[object] = [
    None, True, False, 0, -1, 1, 2**31, 2**32 + 1, 2**62, 2**63 - 1, -(2**63), 2**64 - 1,
    0.5, -0.0, float("nan"), float("inf"), "", "x", "<f4", "|b1", "O", "<U8", b"", b"\x00" * 9,
    [], [0], [-1], [2**32, 2**32], [2**40, 2**40, 2**40], [3, 5, 5], [True, 1],
    [1] * 64, {}, {"a": 1}, {"dtype": "<f4", "shape": [0], "data": b""}, [[[]]],
]  # fmt: skip


def _spec() -> ModelSpec:
    return ModelSpec(
        "deictic", Lattice.grid(3, 3, 0.05), HeightmapContract((9, 9), 0.01, (0, 0)), 5, 1,
        ConvConfig(),
    )  # fmt: skip


def _valid_messages() -> dict[str, bytes]:
    control = ControlMeta(
        learner_id="abc", task="grid-disk-5", task_options={"stage": 1}, epsilon=0.5, gamma=0.9,
        weights_version=3, updates=60, episodes=10, acks={"w0": (7, 4)},
        demos=DemoRequest(worker_id="w0", stage=1, indices=[0, 3], seeds=[11, 12, 13, 14]),
    )  # fmt: skip
    return {
        "transitions": encode(meta(), episode(k2=True)),
        "weights": encode_weights(WeightsMeta(version=1, updates=2, model=_spec()), b"blob"),
        "control": encode_control(control),
    }


def _paths(obj: object, at: tuple[object, ...] = ()) -> list[tuple[object, ...]]:
    """Every place inside a decoded envelope a value sits."""
    out = [at]
    if isinstance(obj, dict):
        for k, v in obj.items():
            out += _paths(v, (*at, k))
    elif isinstance(obj, list):
        for i, v in enumerate(obj):
            out += _paths(v, (*at, i))
    return out


def _mutate(raw: bytes, rng: random.Random) -> bytes:
    """One random mutation of a valid message: at the byte level or inside the envelope."""
    b = bytearray(raw)
    op = rng.randrange(8)
    if op == 0:  # flip bytes
        for _ in range(rng.randint(1, 8)):
            b[rng.randrange(len(b))] ^= rng.randint(1, 255)
        return bytes(b)
    if op == 1:  # truncate
        return bytes(b[: rng.randrange(len(b))])
    if op == 2:  # splice in random bytes
        i = rng.randrange(len(b))
        return bytes(b[:i] + rng.randbytes(rng.randint(1, 16)) + b[i:])
    if op == 3:  # duplicate or drop a slice
        i, j = sorted(rng.sample(range(len(b)), 2))
        return bytes(b[:j] + b[i:j] + b[j:]) if rng.random() < 0.5 else bytes(b[:i] + b[j:])
    env = msgpack.unpackb(raw, raw=False)
    for _ in range(rng.randint(1, 3)):
        path = rng.choice(_paths(env)[1:])
        parent: Any = env
        for p in path[:-1]:
            parent = parent[p]
        key = path[-1]
        if op <= 5 or not isinstance(parent, dict):  # replace a value with a nasty one
            parent[key] = copy.deepcopy(rng.choice(_NASTY))
        elif op == 6:  # remove a field
            del parent[key]
        else:  # add an unknown field
            parent[f"x{rng.randrange(9)}"] = copy.deepcopy(rng.choice(_NASTY))
    return msgpack.packb(env, use_bin_type=True)


def test_mutated_messages_only_ever_raise_wire_errors() -> None:
    """10,000 mutations of each valid message: decoding succeeds or raises WireError from
    the decoder's own checks; nothing reaches the catch-all backstop, nothing else escapes."""
    decoders: dict[str, Callable[[bytes], object]] = {
        "transitions": decode_transitions,
        "weights": decode_weights,
        "control": decode_control,
    }
    rng = random.Random(15)
    backstop: dict[str, list[str]] = {k: [] for k in decoders}
    rejected = dict.fromkeys(decoders, 0)
    for kind, raw in _valid_messages().items():
        decoders[kind](raw)  # the unmutated message decodes
        for _ in range(FUZZ_INPUTS):
            bad = _mutate(raw, rng)
            try:
                decoders[kind](bad)
            except WireError as e:  # UnknownVersion is one
                rejected[kind] += 1
                if e.__cause__ is not None:
                    backstop[kind].append(repr(e))
    assert backstop == {k: [] for k in decoders}, backstop
    assert all(n > FUZZ_INPUTS // 2 for n in rejected.values()), rejected


def test_a_shape_past_int64_is_a_wire_error() -> None:
    """The issue's message: a declared shape whose int64 product wraps to 0."""
    env = msgpack.unpackb(encode(meta(), episode()), raw=False)
    env["arrays"]["image"]["shape"] = [2**32, 2**32, 0 + 1]
    env["arrays"]["image"]["data"] = b""
    with pytest.raises(WireError, match="shape|bytes"):
        decode_transitions(msgpack.packb(env, use_bin_type=True))
    env["arrays"]["image"]["shape"] = [2**31 - 1] * 4
    with pytest.raises(WireError):
        decode_transitions(msgpack.packb(env, use_bin_type=True))
    with pytest.raises(WireError, match="exceeds"):
        decode_transitions(b"\x00" * (MAX_MESSAGE_BYTES + 1))
