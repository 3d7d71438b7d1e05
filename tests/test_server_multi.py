"""Several named policies on one server (real uvicorn): each answers, swaps, rolls back and
persists on its own; requests that name none get the default one."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import pytest
from server_harness import TOKEN, make_checkpoint, serve, settings

from cli.main import main
from shared.api import PolicyInfo, act_request, encode_npy
from shared.api_client import ApiClient, ApiClientConfig, publish_checkpoint
from shared.heightmap import Heightmap, centred_origin

AUTH = {"Authorization": f"Bearer {TOKEN}"}
PS = 0.005


def body(side: int) -> dict:
    hm = np.zeros((side, side), np.float32)
    hm[side // 3 : side // 3 + 10, side // 2 : side // 2 + 10] = 0.04
    return act_request(hm, PS, centred_origin((side, side), PS), False).model_dump(mode="json")


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("multi")
    return {
        "a": make_checkpoint(d / "a.safetensors", seed=0),
        "s1": make_checkpoint(d / "s1.safetensors", side=80, positions=3, orientations=4, seed=1),
        "s2": make_checkpoint(d / "s2.safetensors", side=80, positions=3, orientations=4, seed=2),
    }


@pytest.fixture(scope="module")
def client(ckpts: dict[str, Path]) -> Iterator[httpx.Client]:
    with (
        serve(ckpts["a"], policies={"stack": ckpts["s1"]}) as url,
        httpx.Client(base_url=url, timeout=30) as c,
    ):
        yield c


def test_each_policy_answers_its_own_requests(client: httpx.Client) -> None:
    listing = client.get("/v1/policies").json()
    assert listing["default"] == "default" and sorted(listing["policies"]) == ["default", "stack"]
    default, stack = listing["policies"]["default"], listing["policies"]["stack"]
    assert (default["n_actions"], stack["n_actions"]) == (100, 3 * 3 * 4 * 2)
    # GET /v1/policy keeps its single-policy body: the default policy's PolicyInfo.
    plain = client.get("/v1/policy").json()
    PolicyInfo.model_validate(plain)
    assert plain == default
    assert client.get("/v1/policy", params={"policy": "stack"}).json() == stack
    r = client.post("/v1/act", json=body(100))
    assert r.status_code == 200 and r.json()["policy_version"] == default["version"], r.text
    r = client.post("/v1/act", json=body(80), params={"policy": "stack"})
    assert r.status_code == 200 and r.json()["policy_version"] == stack["version"], r.text
    form = {"pixel_size": str(PS), "holding": "false"}
    form["origin_x"], form["origin_y"] = (str(v) for v in centred_origin((80, 80), PS))
    npy = encode_npy(np.zeros((80, 80), np.float32))
    r = client.post(
        "/v1/act", data=form, files={"heightmap": ("h.npy", npy)}, params={"policy": "stack"}
    )
    assert r.status_code == 200 and r.json()["policy_version"] == stack["version"], r.text
    # Each request is held to its own policy's contract.
    r = client.post("/v1/act", json=body(100), params={"policy": "stack"})
    assert (r.status_code, r.json()["error"]) == (422, "contract_mismatch")
    with ApiClient(ApiClientConfig(str(client.base_url), policy="stack")) as pc:
        hm = Heightmap(np.zeros((80, 80), np.float32), PS, centred_origin((80, 80), PS))
        assert pc.act(hm, False, None).policy_version == stack["version"]
        assert pc.policy().version == stack["version"]
        assert sorted(pc.policies().policies) == ["default", "stack"]
    metrics = client.get("/metrics").text
    assert f'deictic_named_policy_serial{{policy="stack"}} {float(stack["serial"])}' in metrics


def test_swap_and_rollback_of_one_policy_leave_the_other_untouched(
    client: httpx.Client, ckpts: dict[str, Path]
) -> None:
    before = client.get("/v1/policies").json()["policies"]
    url = str(client.base_url)
    new = publish_checkpoint(url, ckpts["s2"], TOKEN, policy="stack")
    assert new["history"] == [before["stack"]["version"], new["version"]]
    after = client.get("/v1/policies").json()["policies"]
    assert after["default"] == before["default"] and after["stack"] == new
    assert (
        client.post("/v1/act", json=body(100)).json()["policy_version"]
        == (before["default"]["version"])
    )
    # The default policy has its own history: nothing to roll back to.
    r = client.post("/v1/policy/rollback", headers=AUTH)
    assert (r.status_code, r.json()["error"]) == (409, "no_previous_version")
    r = client.post("/v1/policy/rollback", headers=AUTH, params={"policy": "stack"})
    assert r.status_code == 200 and r.json()["version"] == before["stack"]["version"]
    assert client.get("/v1/policies").json()["policies"]["default"] == before["default"]
    # A contract change is judged against the named policy's contract only.
    r = client.put(
        "/v1/policy", content=ckpts["a"].read_bytes(), headers=AUTH, params={"policy": "stack"}
    )
    assert (r.status_code, r.json()["error"]) == (409, "contract_change")


def test_an_unknown_policy_is_404_listing_the_served_names(client: httpx.Client) -> None:
    for method, path in (
        ("POST", "/v1/act"),
        ("GET", "/v1/policy"),
        ("POST", "/v1/policy/rollback"),
    ):
        r = client.request(method, path, json=body(100), headers=AUTH, params={"policy": "nope"})
        assert (r.status_code, r.json()["error"]) == (404, "unknown_policy"), (path, r.text)
        assert "'nope'" in r.json()["detail"] and "default, stack" in r.json()["detail"]
    r = client.post("/v1/act", json=body(100), params={"policy": "../etc"})
    assert (r.status_code, r.json()["error"]) == (422, "validation")


def test_a_put_with_a_new_name_adds_a_policy_that_persists(
    ckpts: dict[str, Path], tmp_path: Path
) -> None:
    store = tmp_path / "store"
    with serve(ckpts["a"], store_dir=store) as url:
        r = httpx.put(f"{url}/v1/policy", content=b"junk", headers=AUTH, params={"policy": "bad"})
        assert (r.status_code, r.json()["error"]) == (422, "bad_checkpoint")
        added = publish_checkpoint(url, ckpts["s1"], TOKEN, policy="stack")
        assert sorted(httpx.get(f"{url}/v1/policies").json()["policies"]) == ["default", "stack"]
        default = httpx.get(f"{url}/v1/policy").json()
    assert json.loads((store / "versions.json").read_text())["versions"]  # the default: on top
    assert len(json.loads((store / "policies/stack/versions.json").read_text())["versions"]) == 1
    with serve(None, store_dir=store) as url:
        listing = httpx.get(f"{url}/v1/policies").json()["policies"]
        assert listing["stack"]["version"] == added["version"]
        assert listing["default"]["version"] == default["version"]


def test_the_default_policy_is_named_once(ckpts: dict[str, Path]) -> None:
    with pytest.raises(ValueError, match="is the default one"):
        settings(ckpts["a"], policies={"default": ckpts["s1"]})
    assert main(["serve", "--policy", "no-equals-sign"]) == 2
