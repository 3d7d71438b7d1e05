"""Dynamic batching of /v1/act: concurrent requests share one forward pass, and each
answer is what the request would get alone."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from server_harness import make_checkpoint, serve

from server.batching import Batcher
from shared.api import act_request
from shared.learning.checkpoint import load_model
from shared.learning.qmodels import StateBatch
from shared.learning.spec import evaluator

CPU = torch.device("cpu")


def _states(n: int, k: int, crop: int) -> list[tuple[np.ndarray, float, np.ndarray | None]]:
    rng = np.random.default_rng(7)
    out = []
    for i in range(n):
        image = (rng.random((100, 100)) * 0.06).astype(np.float32)
        held = (rng.random((crop, crop)) * 0.05).astype(np.float32) if k == 2 else None
        out.append((image, float(i % 2), held))
    return out


def _alone(ev, image, hand, held) -> torch.Tensor:  # type: ignore[no-untyped-def]
    states = StateBatch(
        torch.from_numpy(image)[None],
        torch.tensor([hand]),
        None if held is None else torch.from_numpy(held)[None],
    )
    with torch.inference_mode():
        return ev.all_q(states)[0].float()


@pytest.mark.parametrize("k", [1, 2])
def test_concurrent_states_share_a_pass_and_each_gets_its_own_answer(
    tmp_path: Path, k: int
) -> None:
    model, meta = load_model(make_checkpoint(tmp_path / "p.safetensors", k=k, positions=9))
    ev = evaluator(model).eval()
    first = threading.Event()

    def run(states: StateBatch) -> torch.Tensor:
        if not first.is_set():  # hold the first pass so the others queue behind it
            first.set()
            time.sleep(0.3)
        with torch.inference_mode():
            return ev.all_q(states)

    batcher = Batcher(run, CPU, max_batch=8)
    states = _states(9, k, meta.spec.crop_size)
    with ThreadPoolExecutor(9) as pool:
        futures = [pool.submit(batcher, *states[0])]
        first.wait(5)
        futures += [pool.submit(batcher, *s) for s in states[1:]]
        got = [f.result(30) for f in futures]
    assert batcher.stats.passes == 2 and batcher.stats.largest == 8
    for (image, hand, held), q in zip(states, got, strict=True):
        ref = _alone(ev, image, hand, held)
        assert torch.equal(torch.isinf(q), torch.isinf(ref))
        fin = torch.isfinite(ref)
        torch.testing.assert_close(q[fin], ref[fin], rtol=1e-5, atol=1e-7)
        assert torch.equal(q.topk(5).indices, ref.topk(5).indices)


def test_a_failed_pass_fails_every_request_in_it_and_the_next_pass_runs() -> None:
    calls = []

    def run(states: StateBatch) -> torch.Tensor:
        calls.append(states.image.shape[0])
        if len(calls) == 1:
            time.sleep(0.2)
            raise RuntimeError("boom")
        return torch.zeros(states.image.shape[0], 3)

    batcher = Batcher(run, CPU, max_batch=4)
    image = np.zeros((4, 4), np.float32)
    with ThreadPoolExecutor(4) as pool:
        first = pool.submit(batcher, image, 0.0, None)
        time.sleep(0.05)
        rest = [pool.submit(batcher, image, 0.0, None) for _ in range(3)]
        with pytest.raises(RuntimeError, match="boom"):
            first.result(10)
        assert all(f.result(10).shape == (3,) for f in rest)
    assert calls == [1, 3]
    with pytest.raises(ValueError, match="max_batch"):
        Batcher(run, CPU, max_batch=0)


def test_the_server_batches_concurrent_requests_with_the_answers_of_lone_ones(
    tmp_path: Path,
) -> None:
    """Through a real uvicorn server: 16 concurrent requests get, each, the answer the same
    request gets alone (poses and Q), and the passes ran fewer than the requests."""
    ckpt = make_checkpoint(tmp_path / "p.safetensors", positions=29, orientations=16)
    states = _states(16, 1, 26)
    bodies = [
        act_request(image, 0.005, (-0.2475, 0.2475), bool(hand), None, 3).model_dump(mode="json")
        for image, hand, _ in states
    ]
    with serve(ckpt, max_batch=8) as url:
        with httpx.Client(timeout=60) as c:
            origin = c.get(f"{url}/v1/policy").json()["heightmap"]["origin"]
            for b in bodies:
                b["origin"] = origin
            alone = [c.post(f"{url}/v1/act", json=b).json() for b in bodies]
            metrics = c.get(f"{url}/metrics").text

        def post(b: dict[str, object]) -> dict[str, object]:
            with httpx.Client(timeout=60) as c:
                r = c.post(f"{url}/v1/act", json=b)
                assert r.status_code == 200, r.text
                return dict(r.json())

        with ThreadPoolExecutor(16) as pool:
            together = list(pool.map(post, bodies))
        with httpx.Client(timeout=60) as c:
            after = c.get(f"{url}/metrics").text
    for a, t in zip(alone, together, strict=True):
        assert [(x["action"], x["x"], x["y"], x["theta"]) for x in a["top_k"]] == [
            (x["action"], x["x"], x["y"], x["theta"]) for x in t["top_k"]
        ]
        np.testing.assert_allclose([x["q"] for x in a["top_k"]], [x["q"] for x in t["top_k"]], 1e-5)
    passes = _metric(after, "deictic_batch_states_count") - _metric(
        metrics, "deictic_batch_states_count"
    )
    states_scored = _metric(after, "deictic_batch_states_sum") - _metric(
        metrics, "deictic_batch_states_sum"
    )
    assert states_scored == 16 and 1 <= passes < 16


def _metric(text: str, name: str) -> float:
    return sum(
        float(line.split()[-1])
        for line in text.splitlines()
        if line.startswith(name) and not line.startswith("#")
    )
