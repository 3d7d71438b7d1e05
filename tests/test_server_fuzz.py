"""Property tests of the heightmap decoders: 10,000 seeded mutations of valid inputs each.

Every mutant either decodes to a finite float32 array of the contract's shape
or is refused with an :class:`shared.api.ApiError` of a documented kind; any
other exception is a bug. Decoding is in-process (``tests/test_server_hostile.py``
sends a smaller sample over HTTP).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections import Counter
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import torch
from mutator import mutate, npy_declaring, png_declaring, png_fix_crc
from server_harness import make_checkpoint

from server.routes.act import decode_upload, parse_json_act
from server.scoring import PolicyRejected, Runtime, load_policy
from shared.api import ApiError, act_request, encode_npy, encode_png_mm

N = 10_000
N_CHECKPOINTS = N
"""Checkpoints take about 1.6 ms each to refuse or load (16 s for all of them here)."""
SHAPE = (24, 32)
FILE_KINDS = {"bad_png", "bad_npy", "bad_dtype", "bad_shape", "contract_mismatch", "non_finite"}
JSON_KINDS = {"validation", "bad_base64", "bad_shape", "contract_mismatch", "non_finite"}


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (np.rint(rng.random(SHAPE) * 60) / 1000).astype(np.float32)


def _run(decode: Callable[[bytes], object], mutants: list[bytes], kinds: set[str]) -> Counter:
    """Outcome counts; fails on an exception that is not a documented refusal."""
    outcomes: Counter[str] = Counter()
    unexpected: list[tuple[bytes, BaseException]] = []
    slowest = 0.0
    for raw in mutants:
        t0 = time.perf_counter()
        try:
            out = decode(raw)
        except ApiError as e:
            outcomes[e.kind] += 1
            if e.kind not in kinds:
                unexpected.append((raw, e))
        except Exception as e:  # noqa: BLE001 - what the test counts
            unexpected.append((raw, e))
        else:
            image = out if isinstance(out, np.ndarray) else out.image  # type: ignore[attr-defined]
            assert image.shape == SHAPE and image.dtype == np.float32
            assert np.isfinite(image).all()
            outcomes["decoded"] += 1
        slowest = max(slowest, time.perf_counter() - t0)
    print(f"{len(mutants)} mutants, slowest {slowest * 1e3:.1f} ms:", dict(outcomes.most_common()))
    assert not unexpected, [(r[:80], repr(e)) for r, e in unexpected[:5]]
    assert sum(outcomes.values()) == len(mutants)
    assert slowest < 0.5, slowest
    return outcomes


def _file_mutants(
    seeds: list[bytes], rng: np.random.Generator, fix: Callable[[bytes], bytes]
) -> list[bytes]:
    out = []
    for i in range(N):
        m = mutate(rng, seeds[i % len(seeds)])
        out.append(fix(m) if rng.random() < 0.5 else m)
    return out


def test_png_mutants_decode_or_are_refused_by_kind() -> None:
    rng = np.random.default_rng(15)
    seeds = [encode_png_mm(_image(s)) for s in range(4)]
    seeds += [png_declaring(20000, 20000), png_declaring(32, 24, 8), png_declaring(32, 24)]
    outcomes = _run(
        lambda r: decode_upload(r, SHAPE),
        _file_mutants(seeds, rng, png_fix_crc),
        FILE_KINDS | {"unknown_format"},
    )
    assert outcomes["decoded"] > 100 and outcomes["bad_png"] > 1000, outcomes


def _npy_fix(rng: np.random.Generator) -> Callable[[bytes], bytes]:
    shapes: list[object] = [
        (24, 32),
        (100000, 100000),
        (24,),
        (24, 32, 1),
        (0, 32),
        (-1, 32),
        (2**62, 2**62),
        "x",
        (24.0, 32),
    ]
    descrs: list[object] = ["<f4", ">f8", "<i2", "|O", "<c8", [("a", "<f4")], ("<f4", (2,)), "?"]

    def fix(m: bytes) -> bytes:
        head = npy_declaring(
            shapes[int(rng.integers(0, len(shapes)))],
            descrs[int(rng.integers(0, len(descrs)))],
            bool(rng.random() < 0.3),
        )
        return head + m[128:]

    return fix


def test_npy_mutants_decode_or_are_refused_by_kind() -> None:
    rng = np.random.default_rng(16)
    seeds = [encode_npy(_image(s)) for s in range(3)] + [encode_npy(_image(3).astype(np.float64))]
    seeds.append(encode_npy(np.asfortranarray(_image(4))))
    outcomes = _run(
        lambda r: decode_upload(r, SHAPE),
        _file_mutants(seeds, rng, _npy_fix(rng)),
        FILE_KINDS | {"unknown_format"},
    )
    assert outcomes["decoded"] > 100 and outcomes["bad_npy"] > 1000, outcomes
    assert outcomes["bad_shape"] > 100 and outcomes["bad_dtype"] > 100, outcomes


def _json_edit(rng: np.random.Generator, body: dict[str, Any]) -> dict[str, Any]:
    """One structural edit: a field set to a hostile value, removed or added."""
    values: list[object] = [
        None,
        0,
        -1,
        2**64,
        1e308,
        float("nan"),
        "",
        "x" * 1000,
        [],
        {},
        [24, 32],
        [4097, 4097],
        [20000, 20000],
        [32, 24],
        [24, 32, 1],
        True,
        "AAAA",
        "====",
        "QUJD" * 5,
    ]
    hm = dict(body["heightmap"])
    target = hm if rng.random() < 0.5 else dict(body)
    key = list(target)[int(rng.integers(0, len(target)))]
    op = rng.random()
    if op < 0.8:
        target[key] = values[int(rng.integers(0, len(values)))]
    elif op < 0.9:
        del target[key]
    else:
        target["extra"] = 1
    if target is hm:
        return {**body, "heightmap": hm}
    return target


def test_json_mutants_decode_or_are_refused_by_kind() -> None:
    rng = np.random.default_rng(17)
    bodies = [
        act_request(_image(s), 0.005, (0.0, 0.0), bool(s % 2), None, 1 + s).model_dump(mode="json")
        for s in range(4)
    ]
    mutants = []
    for i in range(N):
        b = bodies[i % len(bodies)]
        if rng.random() < 0.5:
            mutants.append(json.dumps(_json_edit(rng, b)).encode())
        else:
            mutants.append(mutate(rng, json.dumps(b).encode(), header=200))
    outcomes = _run(lambda r: parse_json_act(r, SHAPE), mutants, JSON_KINDS)
    assert outcomes["decoded"] > 100 and outcomes["validation"] > 1000, outcomes


@pytest.mark.parametrize(
    ("raw", "kind"),
    [
        (png_declaring(20000, 20000), "bad_shape"),
        (png_declaring(4000, 4000), "contract_mismatch"),
        (png_declaring(32, 24, 8), "bad_dtype"),
        (npy_declaring((100000, 100000)), "bad_shape"),
        (npy_declaring((4000, 4000)), "contract_mismatch"),
        (npy_declaring((24, 32)), "bad_npy"),
        (npy_declaring((24, 32), "|O"), "bad_npy"),
    ],
)
def test_headers_are_refused_before_anything_is_decoded(raw: bytes, kind: str) -> None:
    with pytest.raises(ApiError) as e:
        decode_upload(raw, SHAPE)
    assert e.value.kind == kind


@pytest.mark.slow
def test_checkpoint_mutants_load_or_are_refused_by_kind(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """load_policy, the validation of PUT /v1/policy, on N_CHECKPOINTS mutated safetensors.

    Besides the kinds, no mutant may reach load_policy's catch-all (its log line).
    """
    raw = make_checkpoint(tmp_path / "p.safetensors", side=SHAPE[1], positions=3).read_bytes()
    header = 8 + int.from_bytes(raw[:8], "little")
    rng = np.random.default_rng(18)
    gate = threading.Semaphore(1)
    mutants = [mutate(rng, raw, header=header) for _ in range(N_CHECKPOINTS)]
    outcomes: Counter[str] = Counter()
    unexpected = []
    with caplog.at_level(logging.WARNING, logger="deictic.server"):
        for m in mutants:
            try:
                load_policy(m, 1, Runtime(torch.device("cpu"), gate))
                outcomes["loaded"] += 1
            except PolicyRejected as e:
                outcomes[e.kind] += 1
            except Exception as e:  # noqa: BLE001 - what the test counts
                unexpected.append(repr(e))
    print(f"{len(mutants)} checkpoint mutants:", dict(outcomes.most_common()))
    assert not unexpected, unexpected[:5]
    caught_all = [
        r for r in caplog.records if r.getMessage() in ("checkpoint load failed", "probe failed")
    ]
    assert not caught_all, [str(r.exc_info[1]) for r in caught_all[:5] if r.exc_info]
    assert set(outcomes) <= {"loaded", "bad_checkpoint", "bad_contract", "probe_failed"}
    assert outcomes["bad_checkpoint"] > N_CHECKPOINTS // 2, outcomes
