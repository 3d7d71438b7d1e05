"""The server's wire format and state tokens, as pure functions (no server)."""

from __future__ import annotations

import base64
import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pydantic import ValidationError

from server.state_token import HandState, StateTokenCodec, StateTokenError, contract_id
from shared.api import (
    ActRequest,
    HeightmapDecodeError,
    act_request,
    decode_heightmap,
    decode_npy,
    decode_png_mm,
    encode_npy,
    encode_png_mm,
)

finite = st.floats(0.0, 1.0, width=32)


@settings(max_examples=30, deadline=None)
@given(arrays(np.float32, st.tuples(st.integers(1, 12), st.integers(1, 12)), elements=finite))
def test_json_round_trip_is_exact(a: np.ndarray) -> None:
    req = act_request(a, 0.005, (-0.1, 0.2), False)
    back = ActRequest.model_validate_json(req.model_dump_json())
    np.testing.assert_array_equal(decode_heightmap(back.heightmap), a)


def test_npy_and_png_round_trips() -> None:
    a = (np.random.default_rng(0).random((7, 9)) * 0.2).astype(np.float32)
    np.testing.assert_array_equal(decode_npy(encode_npy(a)), a)
    assert np.abs(decode_png_mm(encode_png_mm(a)) - a).max() <= 0.0005 + 1e-7


@pytest.mark.parametrize(
    ("mutate", "kind"),
    [
        (lambda p: {**p, "data": "!!notbase64"}, "bad_base64"),
        (lambda p: {**p, "shape": [3, 5]}, "bad_shape"),
        (
            lambda p: {
                **p,
                "data": base64.b64encode(np.full(16, np.nan, "<f4").tobytes()).decode(),
            },
            "non_finite",
        ),
    ],
)
def test_bad_payloads_name_their_kind(mutate, kind) -> None:  # type: ignore[no-untyped-def]
    good = act_request(np.zeros((4, 4), np.float32), 0.005, (0, 0), False).heightmap.model_dump(
        mode="json"
    )
    req = ActRequest.model_validate_json(
        json.dumps(
            {"heightmap": mutate(good), "pixel_size": 0.005, "origin": [0, 0], "holding": False}
        )
    )
    with pytest.raises(HeightmapDecodeError) as e:
        decode_heightmap(req.heightmap)
    assert e.value.kind == kind


def test_request_model_refuses_extras_nan_and_other_dtypes() -> None:
    base = act_request(np.zeros((2, 2), np.float32), 0.005, (0, 0), False).model_dump(mode="json")
    ActRequest.model_validate_json(json.dumps(base))
    for bad in (
        {**base, "colour": "red"},
        {**base, "pixel_size": float("nan")},
        {**base, "heightmap": {**base["heightmap"], "dtype": "float64"}},
        {**base, "top_k": 0},
        {**base, "holding": 0},
    ):
        with pytest.raises(ValidationError):
            ActRequest.model_validate_json(json.dumps(bad))


def test_truncated_png_and_pickled_npy_are_refused() -> None:
    png = encode_png_mm(np.ones((20, 20), np.float32) * 0.01)
    with pytest.raises(HeightmapDecodeError) as e:
        decode_png_mm(png[: len(png) // 2])
    assert e.value.kind == "bad_png"
    import io

    buf = io.BytesIO()
    np.save(buf, np.array([{"a": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(HeightmapDecodeError) as e:
        decode_npy(buf.getvalue())
    assert e.value.kind == "bad_npy"


def test_state_token_round_trip_and_refusals() -> None:
    now = [1000.0]
    codec = StateTokenCodec(b"k" * 32, ttl_s=60, clock=lambda: now[0])
    c = contract_id(2, 24, {"shape": [100, 100]})
    patch = np.arange(576, dtype=np.float32).reshape(24, 24)
    tok = codec.mint(c, HandState(patch, 0.02, "v1"))
    back = codec.read(tok, c)
    assert back.held is not None
    np.testing.assert_array_equal(back.held, patch)
    assert back.held_below == 0.02
    head, payload, mac = tok.split(".")
    flipped = payload[:-1] + ("A" if payload[-1] != "A" else "B")
    for forged in (f"{head}.{flipped}.{mac}", tok[:-3], "v1.x", ""):
        with pytest.raises(StateTokenError) as e:
            codec.read(forged, c)
        assert e.value.kind == "bad_state_token"
    with pytest.raises(StateTokenError) as e:
        StateTokenCodec(b"o" * 32).read(tok, c)
    assert e.value.kind == "bad_state_token"
    with pytest.raises(StateTokenError) as e:
        codec.read(tok, contract_id(1, 24, {"shape": [100, 100]}))
    assert e.value.kind == "state_token_mismatch"
    now[0] += 61
    with pytest.raises(StateTokenError) as e:
        codec.read(tok, c)
    assert e.value.kind == "state_token_expired"
