"""The actor-learner wire format: round trips, and every kind of bad message is a WireError."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from workers.wire import (
    WIRE_VERSION,
    ControlMeta,
    TransitionsMeta,
    UnknownVersion,
    WeightsMeta,
    WireError,
    decode_control,
    decode_transitions,
    decode_weights,
    encode_control,
    encode_transitions,
    encode_weights,
)


def episode(steps: int = 3, side: int = 5, k2: bool = False) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    a: dict[str, np.ndarray] = {
        "image": rng.random((steps, side, side), dtype=np.float32),
        "hand": np.zeros(steps, np.float32),
        "action": np.arange(steps, dtype=np.int64),
        "reward": np.ones(steps, np.float32),
        "next_image": rng.random((steps, side, side), dtype=np.float32),
        "next_hand": np.ones(steps, np.float32),
        "terminated": np.array([False] * (steps - 1) + [True]),
        "priority": np.full(steps, 0.5, np.float32),
    }
    if k2:
        a["held"] = np.zeros((steps, 3, 3), np.float32)
        a["next_held"] = np.ones((steps, 3, 3), np.float32)
    return a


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
    a = episode(k2=k2)
    msg = decode_transitions(encode_transitions(meta(), a))
    assert msg.meta == meta()
    assert set(msg.arrays) == set(a)
    for name, v in a.items():
        np.testing.assert_array_equal(msg.arrays[name], v)
        assert msg.arrays[name].dtype == v.dtype


def test_big_endian_input_is_sent_little_endian() -> None:
    a = episode()
    a["image"] = a["image"].astype(">f4")
    a["next_image"] = a["next_image"].astype(">f4")
    msg = decode_transitions(encode_transitions(meta(), a))
    assert msg.arrays["image"].dtype.str == "<f4"
    np.testing.assert_array_equal(msg.arrays["image"], a["image"])


def test_weights_and_control_round_trip() -> None:
    wm = WeightsMeta(version=3, updates=60, stage=2, model={"algo": "deictic"}, dense=True)
    got, blob = decode_weights(encode_weights(wm, b"\x00\x01safetensors"))
    assert got == wm and blob == b"\x00\x01safetensors"
    cm = ControlMeta(
        learner_id="abc",
        task="grid-disk-5",
        epsilon=0.5,
        gamma=0.9,
        weights_version=3,
        updates=60,
        episodes=10,
        acks={"w0": (7, 4)},
    )
    assert decode_control(encode_control(cm)) == cm


def _envelope(**over: object) -> bytes:
    env = msgpack.unpackb(encode_transitions(meta(), episode()), raw=False)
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
    raw = encode_transitions(meta(), episode())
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
        decode_transitions(encode_transitions(meta(steps=4), episode(steps=3)))


@settings(max_examples=200, deadline=None)
@given(cut=st.integers(min_value=0, max_value=10_000), flip=st.integers(0, 255))
def test_truncated_or_corrupted_never_crashes(cut: int, flip: int) -> None:
    raw = bytearray(encode_transitions(meta(), episode()))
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
