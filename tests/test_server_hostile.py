"""Hostile uploads over real HTTP: every one gets its 4xx, /livez stays fast, bad checkpoints
leave the old version serving (a uvicorn server on a free loopback port)."""

from __future__ import annotations

import gc
import json
import socket
import struct
import threading
import time
import zlib
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from mutator import mutate, npy_declaring, png_chunk, png_declaring, png_fix_crc
from server_harness import TOKEN, make_checkpoint, serve, serve_process

from shared.api import act_request, encode_npy, encode_png_mm
from shared.heightmap import centred_origin

AUTH = {"Authorization": f"Bearer {TOKEN}"}
SIDE = 32
ORIGIN = centred_origin((SIDE, SIDE), 0.005)
FORM = {
    "pixel_size": "0.005",
    "origin_x": str(ORIGIN[0]),
    "origin_y": str(ORIGIN[1]),
    "holding": "false",
}
KINDS = {
    "bad_png",
    "bad_npy",
    "bad_dtype",
    "bad_shape",
    "contract_mismatch",
    "non_finite",
    "unknown_format",
    "validation",
    "bad_base64",
    "empty_body",
}


def big_png(side: int) -> bytes:
    """A real 16-bit greyscale PNG of ``side`` x ``side`` zeros, built row by row."""
    z = zlib.compressobj(9)
    row = bytes(1 + 2 * side)
    idat = b"".join(z.compress(row) for _ in range(side)) + z.flush()
    ihdr = struct.pack(">IIBBBBB", side, side, 16, 0, 0, 0, 0)
    return (
        b"\x89PNG\r\n\x1a\n"
        + png_chunk(b"IHDR", ihdr)
        + png_chunk(b"IDAT", idat)
        + png_chunk(b"IEND", b"")
    )


@pytest.fixture(scope="module")
def ckpt(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_checkpoint(tmp_path_factory.mktemp("h") / "p.safetensors", side=SIDE, positions=3)


@pytest.fixture(scope="module")
def url(ckpt: Path) -> Iterator[str]:
    with serve(ckpt, max_checkpoint_bytes=8 << 20) as u:
        yield u


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    return (np.rint(rng.random((SIDE, SIDE)) * 60) / 1000).astype(np.float32)


def _upload(c: httpx.Client, raw: bytes) -> httpx.Response:
    return c.post("/v1/act", data=FORM, files={"heightmap": ("h", raw)})


def test_the_issues_inputs_get_their_4xx(url: str) -> None:
    with httpx.Client(base_url=url, timeout=30) as c:
        for raw, kind in (
            (png_declaring(20000, 20000), "bad_shape"),
            (big_png(9000), "bad_shape"),
            (big_png(4096), "contract_mismatch"),
            (npy_declaring((100000, 100000)), "bad_shape"),
            (npy_declaring((4096, 4096)), "contract_mismatch"),
        ):
            r = _upload(c, raw)
            assert (r.status_code, r.json()["error"]) == (422, kind), (len(raw), r.text)
        assert _send_all_then_read(url, "/v1/act", 64 << 20).startswith(b"HTTP/1.1 413 ")
        huge = b'{"heightmap": "' + b"A" * (64 << 20) + b'"}'
        chunks = (huge[i : i + (1 << 20)] for i in range(0, len(huge), 1 << 20))
        r = c.post("/v1/act", content=chunks, headers={"content-type": "application/json"})
        assert (r.status_code, r.json()["error"]) == (413, "body_too_large")
        r = c.put("/v1/policy", content=bytes(9 << 20), headers=AUTH)
        assert (r.status_code, r.json()["error"]) == (413, "body_too_large")
        assert c.get("/livez").status_code == 200


def _send_all_then_read(url: str, path: str, n: int) -> bytes:
    """POST ``n`` bytes, all of them before reading, as curl or requests do.

    (httpx reads the answer when a write fails, so it would hide a reset.)
    """
    host, port = url.removeprefix("http://").split(":")
    head = f"POST {path} HTTP/1.1\r\nHost: {host}\r\nContent-Type: application/json\r\n"
    with socket.create_connection((host, int(port)), timeout=30) as s:
        s.sendall(f"{head}Content-Length: {n}\r\n\r\n".encode())
        s.sendall(bytes(n))
        return s.recv(4096)


def _mutants(rng: np.random.Generator, n: int) -> list[tuple[str, bytes]]:
    png, npy = encode_png_mm(_image(0)), encode_npy(_image(1))
    good = act_request(_image(2), 0.005, ORIGIN, False).model_dump(mode="json")
    out: list[tuple[str, bytes]] = []
    for i in range(n):
        if i % 3 == 0:
            m = mutate(rng, png)
            out.append(("file", png_fix_crc(m) if rng.random() < 0.5 else m))
        elif i % 3 == 1:
            out.append(("file", mutate(rng, npy)))
        else:
            out.append(("json", mutate(rng, json.dumps(good).encode(), header=200)))
    return out


def _send(c: httpx.Client, how: str, raw: bytes) -> httpx.Response:
    if how == "file":
        return _upload(c, raw)
    return c.post("/v1/act", content=raw, headers={"content-type": "application/json"})


def test_mutated_uploads_over_http_get_200_or_their_4xx(url: str) -> None:
    rng = np.random.default_rng(7)
    statuses: dict[int, int] = {}
    with httpx.Client(base_url=url, timeout=30) as c:
        for how, raw in _mutants(rng, 300):
            r = _send(c, how, raw)
            statuses[r.status_code] = statuses.get(r.status_code, 0) + 1
            if r.status_code != 200:
                assert 400 <= r.status_code < 500 and r.json()["error"] in KINDS, r.text
    assert statuses.get(200, 0) > 10 and sum(v for k, v in statuses.items() if k >= 400) > 100


@pytest.fixture()
def process_url(ckpt: Path) -> Iterator[str]:
    """``deictic serve`` as its own process: /livez is timed apart from this test's heap."""
    with serve_process(ckpt) as (url, _):
        yield url


@pytest.mark.slow
def test_livez_answers_within_100ms_while_hostile_uploads_are_in_flight(
    process_url: str,
) -> None:
    url = process_url
    hostile = [
        ("file", png_declaring(20000, 20000)),
        ("file", big_png(4096)),
        ("file", npy_declaring((100000, 100000))),
        ("file", bytes(3 << 20)),
        ("file", png_fix_crc(mutate(np.random.default_rng(1), encode_png_mm(_image(3))))),
        ("json", b'{"heightmap": "' + b"A" * (16 << 20) + b'"}'),
        (
            "json",
            json.dumps(
                act_request(np.zeros((1000, 1000)), 0.005, ORIGIN, False).model_dump(mode="json")
            )[: 4 << 20].encode(),
        ),
    ]
    stop = threading.Event()
    answers: list[int] = []
    errors: list[str] = []

    def attack(offset: int) -> None:
        with httpx.Client(base_url=url, timeout=30) as c:
            i = offset
            while not stop.is_set():
                how, raw = hostile[i % len(hostile)]
                i += 1
                try:
                    answers.append(_send(c, how, raw).status_code)
                except httpx.HTTPError as e:
                    errors.append(repr(e))

    threads = [threading.Thread(target=attack, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    latencies = []
    # The server's latency, not this process's: a full collection of the test run's
    # heap (hundreds of ms after minutes of tests) would stall the sampling thread.
    gc.collect()
    gc.disable()
    try:
        time.sleep(0.3)
        with httpx.Client(base_url=url, timeout=5) as c:
            end = time.monotonic() + 3.0
            while time.monotonic() < end:
                t0 = time.perf_counter()
                assert c.get("/livez").status_code == 200
                latencies.append(time.perf_counter() - t0)
                time.sleep(0.02)
    finally:
        gc.enable()
        stop.set()
        for t in threads:
            t.join()
    assert errors == []
    assert len(answers) > 20 and all(400 <= s < 500 for s in answers), sorted(set(answers))
    worst, p99 = max(latencies), float(np.percentile(latencies, 99))
    print(
        f"livez: n={len(latencies)} p50={np.median(latencies) * 1e3:.1f} ms "
        f"p99={p99 * 1e3:.1f} ms max={worst * 1e3:.1f} ms; hostile answered: {len(answers)}"
    )
    # On a shared, niced CPU one sample can wait for a core; a blocked event loop
    # delays every sample in flight (before the fix: 1.68 s behind one 9000² PNG).
    assert p99 < 0.1 and worst < 0.25, (p99, worst)


def test_mutated_checkpoints_get_their_4xx_and_the_old_version_keeps_serving(
    url: str, ckpt: Path
) -> None:
    raw = ckpt.read_bytes()
    header = 8 + int.from_bytes(raw[:8], "little")
    rng = np.random.default_rng(11)
    act = {"files": {"heightmap": ("h.npy", encode_npy(_image(5)))}, "data": FORM}
    refused = accepted = 0
    with httpx.Client(base_url=url, timeout=30) as c:
        before = c.get("/v1/policy").json()["version"]
        for _ in range(120):
            r = c.put("/v1/policy", content=mutate(rng, raw, header=header), headers=AUTH)
            if r.status_code == 200:  # the edit hit the weights and left a valid checkpoint
                accepted += 1
                assert c.post("/v1/policy/rollback", headers=AUTH).status_code == 200
            else:
                refused += 1
                assert r.status_code in (400, 422), r.text
                assert r.json()["error"] in ("bad_checkpoint", "bad_contract", "probe_failed")
            assert c.get("/v1/policy").json()["version"] == before
        assert c.post("/v1/act", **act).status_code == 200  # type: ignore[arg-type]
    assert refused > 80, (refused, accepted)


@pytest.mark.parametrize(
    "network",
    [{"channels": [16, 8192], "hidden": 200_000}, {"channels": [4096, 4096, 4096]}],
    ids=["huge fc", "huge convs"],
)
def test_a_small_checkpoint_declaring_a_huge_network_is_refused_unbuilt(
    url: str, ckpt: Path, tmp_path: Path, network: dict[str, object]
) -> None:
    """Its weights would take gigabytes: refused from shapes alone (the meta device)."""
    from safetensors.torch import save_file

    from shared.learning.checkpoint import META_KEY, read_checkpoint

    tensors, meta = read_checkpoint(ckpt)
    doc = json.loads(meta.to_json())
    doc["network"].update(network)
    save_file(tensors, tmp_path / "bomb.safetensors", metadata={META_KEY: json.dumps(doc)})
    with httpx.Client(base_url=url, timeout=30) as c:
        before = c.get("/v1/policy").json()["version"]
        t0 = time.perf_counter()
        r = c.put("/v1/policy", content=(tmp_path / "bomb.safetensors").read_bytes(), headers=AUTH)
        assert (r.status_code, r.json()["error"]) == (422, "bad_checkpoint"), r.text
        assert time.perf_counter() - t0 < 5.0
        assert c.get("/v1/policy").json()["version"] == before
