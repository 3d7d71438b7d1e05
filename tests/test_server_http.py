"""The policy server over real HTTP: a uvicorn server on a free loopback port, httpx clients."""

from __future__ import annotations

import base64
import io
import json
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
import torch
from server_harness import STATE_KEY, TOKEN, make_checkpoint, serve

from server.state_token import StateTokenCodec
from shared.abstraction import action_patch
from shared.api import act_request, encode_npy, encode_png_mm, raw_act_request
from shared.api_client import ApiClient, ApiClientConfig, publish_checkpoint
from shared.api_client import PolicyServerError as PublishError
from shared.footprint import pick_height, place_height, support_height
from shared.heightmap import Heightmap, centred_origin
from shared.lattice import index_to_action
from shared.learning.checkpoint import load_model
from shared.learning.qmodels import StateBatch

AUTH = {"Authorization": f"Bearer {TOKEN}"}
ORIGIN = centred_origin((100, 100), 0.005)


def scene(seed: int = 0) -> np.ndarray:
    """A 100 x 100 heightmap with two blocks."""
    rng = np.random.default_rng(seed)
    hm = np.zeros((100, 100), np.float32)
    r, c = rng.integers(20, 70, size=2)
    hm[r : r + 10, c : c + 10] = 0.04
    hm[60:70, 20:30] = 0.03
    return hm


def body(hm: np.ndarray, holding: bool = False, token: str | None = None, top_k: int = 1) -> dict:
    return act_request(hm, 0.005, ORIGIN, holding, token, top_k).model_dump(mode="json")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("ckpt")
    return {
        "a": make_checkpoint(d / "a.safetensors", seed=0),
        "b": make_checkpoint(d / "b.safetensors", seed=1),
        "c": make_checkpoint(d / "c.safetensors", seed=2),
        "k2": make_checkpoint(d / "k2.safetensors", k=2, seed=10),  # ranks picks in its top 32
        "crop": make_checkpoint(d / "crop.safetensors", valid=False, seed=4),
        "small": make_checkpoint(d / "small.safetensors", side=80, seed=5),
    }


@pytest.fixture(scope="module")
def url(ckpts: dict[str, Path]) -> Iterator[str]:
    with serve(ckpts["a"], keep_versions=3) as u:
        yield u


@pytest.fixture()
def client(url: str) -> Iterator[httpx.Client]:
    with httpx.Client(base_url=url, timeout=30) as c:
        yield c


def test_live_ready_and_policy_metadata(client: httpx.Client, ckpts: dict[str, Path]) -> None:
    assert client.get("/livez").json() == {"status": "alive"}
    ready = client.get("/readyz")
    assert ready.status_code == 200 and ready.json()["ready"] is True
    info = client.get("/v1/policy").json()
    assert info["evaluation"] == "dense"
    assert info["n_actions"] == 100 and info["k"] == 1
    assert info["heightmap"] == {"shape": [100, 100], "pixel_size": 0.005, "origin": list(ORIGIN)}


def test_act_matches_the_checkpoints_own_q(client: httpx.Client, ckpts: dict[str, Path]) -> None:
    """The answer is the crop-and-batch argmax on the same weights, posed on its lattice."""
    hm = scene(1)
    r = client.post("/v1/act", json=body(hm, top_k=5))
    assert r.status_code == 200, r.text
    out = r.json()
    model, _ = load_model(ckpts["a"])
    with torch.no_grad():
        q = model.all_q(StateBatch(torch.from_numpy(hm)[None], torch.zeros(1), None))[0]
    best = int(q.argmax())
    a = index_to_action(model.lattice, best)
    assert out["index"] == best and out["action"] == a.effector
    assert (out["x"], out["y"], out["theta"]) == pytest.approx((a.x, a.y, a.theta))
    assert out["q"] == pytest.approx(float(q[best]), rel=1e-4, abs=1e-5)
    assert [c["index"] for c in out["top_k"]] == q.topk(5).indices.tolist()
    h = Heightmap(hm, 0.005, ORIGIN)
    for c in out["top_k"]:
        z = (pick_height if c["action"] == "pick" else _place0)(h, c["x"], c["y"], c["theta"])
        assert c["z"] == pytest.approx(z)
    assert out["policy_version"] == client.get("/v1/policy").json()["version"]


def _place0(h: Heightmap, x: float, y: float, theta: float) -> float:
    return place_height(h, x, y, theta, 0.0)


def test_an_answer_says_where_the_server_spent_its_time(client: httpx.Client) -> None:
    t0 = time.perf_counter()
    r = client.post("/v1/act", json=body(scene()))
    total = (time.perf_counter() - t0) * 1000
    assert r.status_code == 200, r.text
    parts = {}
    for part in r.headers["server-timing"].split(","):
        name, _, dur = part.strip().partition(";dur=")
        parts[name] = float(dur)
    assert set(parts) == {"parse", "forward", "answer"}, r.headers["server-timing"]
    assert all(v >= 0 for v in parts.values()) and parts["forward"] > 0
    assert sum(parts.values()) <= total
    bad = client.post("/v1/act", json={**body(scene()), "pixel_size": 0.004})
    assert bad.status_code == 422 and "server-timing" not in bad.headers


def test_multipart_npy_and_png_answer_like_json(client: httpx.Client) -> None:
    hm = (np.rint(scene(2) * 1000) / 1000).astype(np.float32)  # exactly representable in mm
    j = client.post("/v1/act", json=body(hm)).json()
    form = {"pixel_size": "0.005", "origin_x": str(ORIGIN[0]), "origin_y": str(ORIGIN[1])}
    form["holding"] = "false"
    for name, raw in (("h.npy", encode_npy(hm)), ("h.png", encode_png_mm(hm))):
        r = client.post("/v1/act", data=form, files={"heightmap": (name, raw)})
        assert r.status_code == 200, r.text
        assert r.json()["index"] == j["index"]
        assert r.json()["q"] == pytest.approx(j["q"], abs=1e-5)


def test_raw_float32_and_uint16_bodies_answer_like_json(client: httpx.Client) -> None:
    hm = (np.rint(scene(3) * 1000) / 1000).astype(np.float32)  # exactly representable in mm
    j = client.post("/v1/act", json=body(hm, top_k=3)).json()
    for dtype in ("float32", "uint16"):
        content, headers = raw_act_request(hm, 0.005, ORIGIN, False, None, 3, dtype)  # type: ignore[arg-type]
        r = client.post("/v1/act", content=content, headers=headers)
        assert r.status_code == 200, r.text
        assert {"parse", "forward", "answer"} == {
            p.split(";")[0].strip() for p in r.headers["server-timing"].split(",")
        }
        out = r.json()
        assert [c["index"] for c in out["top_k"]] == [c["index"] for c in j["top_k"]]
        assert out["q"] == pytest.approx(j["q"], abs=1e-5)
        assert out["z"] == pytest.approx(j["z"], abs=1e-6)


def test_the_client_sends_raw_bodies_and_json_when_it_must(url: str) -> None:
    """``ApiClient.act``: raw body by default, JSON with a mask; the same answers."""
    hm = Heightmap(scene(4), 0.005, ORIGIN)
    with (
        ApiClient(ApiClientConfig(url)) as raw,
        ApiClient(ApiClientConfig(url, raw_body=False)) as js,
    ):
        a, b = raw.act(hm, False, None, top_k=2), js.act(hm, False, None, top_k=2)
        assert a.index == b.index and a.q == pytest.approx(b.q, abs=1e-6)
        assert raw._raw  # the server took the raw body
        masked = raw.act(hm, False, None, valid=np.ones((100, 100), bool))
        assert masked.index == a.index
        # k = 1: the token of a pick travels back in a header.
        again = raw.act(hm, True, a.state_token)
        assert again.policy_version == a.policy_version


def _raw_bad_cases() -> list[tuple[str, bytes, dict[str, str], int, str]]:
    hm = scene(0)
    good, headers = raw_act_request(hm, 0.005, ORIGIN, False)
    nan = hm.copy()
    nan[5, 6] = np.nan
    return [
        ("raw short body", good[:-4], headers, 422, "bad_shape"),
        ("raw long body", good + b"\0\0\0\0", headers, 422, "bad_shape"),
        ("raw empty body", b"", headers, 400, "empty_body"),
        (
            "raw NaN pixel",
            raw_act_request(nan, 0.005, ORIGIN, False)[0],
            headers,
            422,
            "non_finite",
        ),
        (
            "raw no shape",
            good,
            {k: v for k, v in headers.items() if k != "Deictic-Shape"},
            422,
            "bad_shape",
        ),
        ("raw bad shape", good, {**headers, "Deictic-Shape": "100,abc"}, 422, "bad_shape"),
        ("raw 3-D shape", good, {**headers, "Deictic-Shape": "10,10,100"}, 422, "bad_shape"),
        ("raw huge shape", good, {**headers, "Deictic-Shape": "5000,2"}, 422, "bad_shape"),
        (
            "raw size vs contract",
            good,
            {**headers, "Deictic-Shape": "50,200"},
            422,
            "contract_mismatch",
        ),
        ("raw dtype", good, {**headers, "Deictic-Dtype": "float64"}, 422, "bad_dtype"),
        (
            "raw pixel size",
            good,
            {**headers, "Deictic-Pixel-Size": "0.004"},
            422,
            "contract_mismatch",
        ),
        ("raw NaN field", good, {**headers, "Deictic-Pixel-Size": "nan"}, 422, "validation"),
        (
            "raw missing field",
            good,
            {k: v for k, v in headers.items() if k != "Deictic-Holding"},
            422,
            "validation",
        ),
        ("raw unknown header", good, {**headers, "Deictic-Colour": "red"}, 422, "validation"),
        ("raw top_k", good, {**headers, "Deictic-Top-K": "1000"}, 422, "validation"),
        (
            "raw forged token",
            good,
            {**headers, "Deictic-Holding": "true", "Deictic-State-Token": "v1.a.b"},
            400,
            "bad_state_token",
        ),
    ]


RAW_BAD = _raw_bad_cases()


@pytest.mark.parametrize(
    ("name", "raw", "headers", "status", "kind"), RAW_BAD, ids=[c[0] for c in RAW_BAD]
)
def test_bad_raw_bodies_get_a_clear_4xx(client, name, raw, headers, status, kind) -> None:  # type: ignore[no-untyped-def]
    r = client.post("/v1/act", content=raw, headers=headers)
    assert r.status_code == status, r.text
    assert r.json()["error"] == kind
    assert r.json()["detail"]


def _bad_cases() -> list[tuple[str, dict | None, bytes | None, dict, int, str]]:
    hm = scene(0)
    good = body(hm)
    b64 = good["heightmap"]["data"]
    nan = hm.copy()
    nan[3, 4] = np.nan
    inf = hm.copy()
    inf[0, 0] = np.inf
    hm80 = np.zeros((80, 80), np.float32)
    png = encode_png_mm(hm)
    form = {"pixel_size": "0.005", "origin_x": str(ORIGIN[0]), "origin_y": str(ORIGIN[1])}
    form["holding"] = "false"
    ints = io.BytesIO()
    np.save(ints, hm.astype(np.int32))
    cases: list[tuple[str, dict | None, bytes | None, dict, int, str]] = [
        (
            "shape vs data",
            {**good, "heightmap": {**good["heightmap"], "shape": [99, 100]}},
            None,
            {},
            422,
            "bad_shape",
        ),
        (
            "3-D shape",
            {**good, "heightmap": {**good["heightmap"], "shape": [10, 10, 100]}},
            None,
            {},
            422,
            "validation",
        ),
        (
            "dtype",
            {**good, "heightmap": {**good["heightmap"], "dtype": "float64"}},
            None,
            {},
            422,
            "validation",
        ),
        ("NaN pixel", body(nan), None, {}, 422, "non_finite"),
        ("inf pixel", body(inf), None, {}, 422, "non_finite"),
        (
            "size vs contract",
            act_request(hm80, 0.005, ORIGIN, False).model_dump(mode="json"),
            None,
            {},
            422,
            "contract_mismatch",
        ),
        (
            "pixel size vs contract",
            {**good, "pixel_size": 0.004},
            None,
            {},
            422,
            "contract_mismatch",
        ),
        ("origin vs contract", {**good, "origin": [0.0, 0.0]}, None, {}, 422, "contract_mismatch"),
        ("empty body", None, b"", {"content-type": "application/json"}, 400, "empty_body"),
        (
            "oversized body",
            None,
            b"{" + b" " * (5 << 20),
            {"content-type": "application/json"},
            413,
            "body_too_large",
        ),
        (
            "bad base64",
            {**good, "heightmap": {**good["heightmap"], "data": "@@" + b64[2:]}},
            None,
            {},
            400,
            "bad_base64",
        ),
        ("unknown field", {**good, "extra": 1}, None, {}, 422, "validation"),
        (
            "unknown nested field",
            {**good, "heightmap": {**good["heightmap"], "x": 1}},
            None,
            {},
            422,
            "validation",
        ),
        (
            "NaN literal",
            None,
            json.dumps(good).replace('"pixel_size": 0.005', '"pixel_size": NaN').encode(),
            {"content-type": "application/json"},
            422,
            "validation",
        ),
        ("not JSON", None, b"{not json", {"content-type": "application/json"}, 422, "validation"),
        (
            "wrong media type",
            None,
            b"abc",
            {"content-type": "text/plain"},
            415,
            "unsupported_media_type",
        ),
        (
            "forged token",
            {**good, "holding": True, "state_token": "v1.abc.def"},
            None,
            {},
            400,
            "bad_state_token",
        ),
        ("top_k too big", {**good, "top_k": 1000}, None, {}, 422, "validation"),
    ]
    # Multipart cases: (form, files) packed into the body slot via a marker.
    mp = [
        ("truncated PNG", {"heightmap": ("h.png", png[: len(png) // 2])}, 400, "bad_png"),
        ("8-bit PNG", {"heightmap": ("h.png", _png8(hm))}, 422, "bad_dtype"),
        ("int npy", {"heightmap": ("h.npy", ints.getvalue())}, 422, "bad_dtype"),
        ("not an image", {"heightmap": ("h.bin", b"hello")}, 400, "unknown_format"),
        ("empty file", {"heightmap": ("h.npy", b"")}, 400, "unknown_format"),
    ]
    for name, files, status, kind in mp:
        cases.append((name, {"__form__": form, "__files__": files}, None, {}, status, kind))
    cases.append(
        (
            "unknown form field",
            {
                "__form__": {**form, "colour": "red"},
                "__files__": {"heightmap": ("h.npy", encode_npy(hm))},
            },
            None,
            {},
            422,
            "validation",
        )
    )
    return cases


def _png8(hm: np.ndarray) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray((hm * 1000).astype(np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


BAD = _bad_cases()


@pytest.mark.parametrize(
    ("name", "js", "raw", "headers", "status", "kind"), BAD, ids=[c[0] for c in BAD]
)
def test_bad_input_gets_a_clear_4xx(client, name, js, raw, headers, status, kind) -> None:  # type: ignore[no-untyped-def]
    if js is not None and "__form__" in js:
        r = client.post("/v1/act", data=js["__form__"], files=js["__files__"])
    elif js is not None:
        r = client.post("/v1/act", json=js)
    else:
        r = client.post("/v1/act", content=raw, headers=headers)
    assert r.status_code == status, r.text
    assert r.json()["error"] == kind
    assert r.json()["detail"]


def test_chunked_oversized_body_is_refused_while_streaming(client: httpx.Client) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(80):
            yield b" " * 65536

    r = client.post("/v1/act", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "body_too_large"


def test_k2_history_travels_in_the_token(tmp_path: Path, ckpts: dict[str, Path]) -> None:
    codec = StateTokenCodec(STATE_KEY.encode())
    hm = scene(3)
    h = Heightmap(hm, 0.005, ORIGIN)
    with serve(ckpts["k2"]) as u, serve(ckpts["k2"]) as replica, serve(ckpts["a"]) as k1:
        c = httpx.Client(base_url=u, timeout=30)
        first = c.post("/v1/act", json=body(hm, top_k=32)).json()
        picks = [x for x in first["top_k"] if x["action"] == "pick"]
        assert picks, "32 of 100 actions hold at least one pick"
        p = picks[0]
        hand = codec.read(p["state_token"], _contract(c))
        a = index_to_action(_lattice(ckpts["k2"]), p["index"])
        np.testing.assert_allclose(hand.held, action_patch(h, a, 26))
        assert hand.held_below == pytest.approx(
            pick_height(h, a.x, a.y, a.theta) - support_height(h, a.x, a.y, a.theta)
        )
        # Holding with the token of that pick: any replica with the key answers,
        # and place heights clear the held object.
        for base in (u, replica):
            r = httpx.post(f"{base}/v1/act", json=body(hm, True, p["state_token"], 32), timeout=30)
            assert r.status_code == 200, r.text
            for x in r.json()["top_k"]:
                if x["action"] == "place":
                    want = place_height(h, x["x"], x["y"], x["theta"], hand.held_below)
                    assert x["z"] == pytest.approx(want)
        # Holding without a token, with a token for another contract, or a tampered one.
        r = c.post("/v1/act", json=body(hm, True))
        assert (r.status_code, r.json()["error"]) == (422, "state_token_required")
        r = httpx.post(f"{k1}/v1/act", json=body(hm, True, p["state_token"]), timeout=30)
        assert (r.status_code, r.json()["error"]) == (409, "state_token_mismatch")
        tok = p["state_token"]
        tampered = tok[:20] + ("A" if tok[20] != "A" else "B") + tok[21:]
        r = c.post("/v1/act", json=body(hm, True, tampered))
        assert (r.status_code, r.json()["error"]) == (400, "bad_state_token")
    with serve(ckpts["k2"], state_key="another-key-of-32-bytes-xxxxxxxx") as other:
        r = httpx.post(f"{other}/v1/act", json=body(hm, True, p["state_token"]), timeout=30)
        assert (r.status_code, r.json()["error"]) == (400, "bad_state_token")


def _contract(c: httpx.Client) -> str:
    from server.state_token import contract_id

    info = c.get("/v1/policy").json()
    return contract_id(info["k"], info["crop_size"], info["heightmap"])


def _lattice(path: Path):  # type: ignore[no-untyped-def]
    return load_model(path)[0].lattice


def test_openapi_example_is_live_and_works(client: httpx.Client) -> None:
    spec = client.get("/openapi.json").json()
    op = spec["paths"]["/v1/act"]["post"]
    ex = op["requestBody"]["content"]["application/json"]["example"]
    assert ex["heightmap"]["shape"] == [100, 100]
    assert set(op["requestBody"]["content"]) == {
        "application/json",
        "multipart/form-data",
        "application/octet-stream",
    }
    r = client.post("/v1/act", json=ex)
    assert r.status_code == 200, r.text
    assert (
        r.json()["index"]
        == op["responses"]["200"]["content"]["application/json"]["example"]["index"]
    )


def test_management_needs_the_bearer_token(client: httpx.Client, ckpts: dict[str, Path]) -> None:
    raw = ckpts["b"].read_bytes()
    for headers in ({}, {"Authorization": "Bearer wrong"}, {"Authorization": f"Basic {TOKEN}"}):
        r = client.put("/v1/policy", content=raw, headers=headers)
        assert r.status_code == 401 and r.json()["error"] == "unauthorized"
        assert client.post("/v1/policy/rollback", headers=headers).status_code == 401


def test_act_can_be_closed(ckpts: dict[str, Path]) -> None:
    with serve(ckpts["a"], act_open=False, act_token="robot-token") as u:
        r = httpx.post(f"{u}/v1/act", json=body(scene()), timeout=30)
        assert r.status_code == 401
        r = httpx.post(
            f"{u}/v1/act", json=body(scene()), headers={"Authorization": "Bearer robot-token"}
        )
        assert r.status_code == 200


def _bad_checkpoints(tmp: Path, good: Path) -> dict[str, bytes]:
    from safetensors.torch import save_file

    from shared.learning.checkpoint import META_KEY, read_checkpoint

    raw = good.read_bytes()
    tensors, meta = read_checkpoint(good)
    wrong = json.loads(meta.to_json())
    wrong["network"]["channels"] = [8, 16]
    save_file(tensors, tmp / "arch.safetensors", metadata={META_KEY: json.dumps(wrong)})
    nan = {k: torch.full_like(v, float("nan")) for k, v in tensors.items()}
    save_file(nan, tmp / "nan.safetensors", metadata={META_KEY: meta.to_json()})
    buf = io.BytesIO()
    torch.save(load_model(good)[0].state_dict(), buf)
    return {
        "corrupt": bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8)),
        "truncated": raw[: len(raw) // 2],
        "wrong architecture": (tmp / "arch.safetensors").read_bytes(),
        "pickled torch.save": buf.getvalue(),
        "NaN weights": (tmp / "nan.safetensors").read_bytes(),
        "no metadata": _no_meta(tensors, tmp),
    }


def _no_meta(tensors: dict[str, torch.Tensor], tmp: Path) -> bytes:
    from safetensors.torch import save_file

    save_file(tensors, tmp / "nometa.safetensors")
    return (tmp / "nometa.safetensors").read_bytes()


def test_bad_checkpoints_are_refused_and_the_old_policy_keeps_serving(
    client: httpx.Client, ckpts: dict[str, Path], tmp_path: Path
) -> None:
    before = client.get("/v1/policy").json()["version"]
    for name, raw in _bad_checkpoints(tmp_path, ckpts["a"]).items():
        r = client.put("/v1/policy", content=raw, headers=AUTH)
        assert 400 <= r.status_code < 500, (name, r.text)
        assert r.json()["error"] in ("bad_checkpoint", "probe_failed"), (name, r.json())
        assert client.get("/v1/policy").json()["version"] == before, name
        assert client.post("/v1/act", json=body(scene())).status_code == 200
    r = client.put("/v1/policy", content=b"", headers=AUTH)
    assert (r.status_code, r.json()["error"]) == (400, "empty_body")
    metrics = client.get("/metrics").text
    assert 'deictic_policy_swaps_total{outcome="rejected"}' in metrics


def test_swap_under_load_rollback_and_publish(
    client: httpx.Client, url: str, ckpts: dict[str, Path]
) -> None:
    v0 = client.get("/v1/policy").json()["version"]
    stop = threading.Event()
    seen: dict[str, int] = {}
    failures: list[str] = []
    payload = body(scene(4))

    def hammer() -> None:
        with httpx.Client(base_url=url, timeout=30) as c:
            while not stop.is_set():
                try:
                    r = c.post("/v1/act", json=payload)
                except httpx.HTTPError as e:
                    failures.append(repr(e))
                    continue
                if r.status_code != 200:
                    failures.append(r.text)
                else:
                    v = r.json()["policy_version"]
                    seen[v] = seen.get(v, 0) + 1

    threads = [threading.Thread(target=hammer) for _ in range(4)]
    for t in threads:
        t.start()
    try:
        time.sleep(0.3)
        versions = [v0]
        for name in ("b", "c"):
            info = publish_checkpoint(url, ckpts[name], TOKEN)
            assert info["history"][-1] == info["version"] != versions[-1]
            versions.append(info["version"])
            time.sleep(0.3)
        back = client.post("/v1/policy/rollback", headers=AUTH)
        assert back.status_code == 200 and back.json()["version"] == versions[1]
        time.sleep(0.3)
    finally:
        stop.set()
        for t in threads:
            t.join()
    assert failures == []
    assert set(versions) <= set(seen), seen  # every version answered during the run
    assert client.get("/v1/policy").json()["version"] == versions[1]
    # keep_versions=3: after two more publishes the oldest drop out; rollback runs dry.
    publish_checkpoint(url, ckpts["c"], TOKEN)
    hist = client.get("/v1/policy").json()["history"]
    assert len(hist) == 3
    assert client.post("/v1/policy/rollback", headers=AUTH).status_code == 200
    assert client.post("/v1/policy/rollback", headers=AUTH).status_code == 200
    r = client.post("/v1/policy/rollback", headers=AUTH)
    assert (r.status_code, r.json()["error"]) == (409, "no_previous_version")
    with pytest.raises(PublishError) as e:
        publish_checkpoint(url, ckpts["small"], TOKEN)
    assert (e.value.status, e.value.kind) == (409, "contract_change")
    with pytest.raises(PublishError) as e:
        publish_checkpoint(url, ckpts["a"], "not-the-token")
    assert e.value.status == 401
    text = client.get("/metrics").text
    assert 'deictic_policy_swaps_total{outcome="swapped"}' in text
    assert 'deictic_policy_swaps_total{outcome="rolled_back"}' in text
    assert 'deictic_requests_total{method="POST",route="/v1/act",status="200"}' in text
    assert "deictic_request_seconds_bucket" in text and "deictic_errors_total" in text
    serial = client.get("/v1/policy").json()["serial"]
    assert f"deictic_policy_serial {float(serial)}" in text


def test_contract_change_fallback_and_multipart_upload(ckpts: dict[str, Path]) -> None:
    with serve(ckpts["a"]) as u, httpx.Client(base_url=u, timeout=30) as c:
        r = c.put(
            "/v1/policy",
            files={"checkpoint": ("crop.safetensors", ckpts["crop"].read_bytes())},
            headers=AUTH,
        )
        assert r.status_code == 200, r.text
        assert r.json()["evaluation"] == "crop-and-batch"
        assert "fallback" in r.json()["evaluation_note"]
        assert c.post("/v1/act", json=body(scene())).status_code == 200
        r = c.put(
            "/v1/policy?allow_contract_change=true",
            content=ckpts["small"].read_bytes(),
            headers=AUTH,
        )
        assert r.status_code == 200 and r.json()["heightmap"]["shape"] == [80, 80]
        ex = c.get("/openapi.json").json()["paths"]["/v1/act"]["post"]["requestBody"]["content"][
            "application/json"
        ]["example"]
        assert ex["heightmap"]["shape"] == [80, 80]
        assert c.post("/v1/act", json=ex).status_code == 200
        assert c.post("/v1/act", json=body(scene())).json()["error"] == "contract_mismatch"


def test_server_without_a_policy_is_live_not_ready(ckpts: dict[str, Path]) -> None:
    with serve(None) as u, httpx.Client(base_url=u, timeout=30) as c:
        assert c.get("/livez").status_code == 200
        assert c.get("/readyz").status_code == 503
        r = c.post("/v1/act", json=body(scene()))
        assert (r.status_code, r.json()["error"]) == (503, "not_ready")
        publish_checkpoint(u, ckpts["a"], TOKEN)
        assert c.get("/readyz").status_code == 200
        assert c.post("/v1/act", json=body(scene())).status_code == 200


def test_bad_base64_of_right_length_is_400(client: httpx.Client) -> None:
    good = body(scene())
    data = good["heightmap"]["data"]
    bad = base64.b64encode(b"x").decode() + data  # padding in the middle
    r = client.post("/v1/act", json={**good, "heightmap": {**good["heightmap"], "data": bad}})
    assert (r.status_code, r.json()["error"]) == (400, "bad_base64")
