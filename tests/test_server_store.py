"""Persistent policy versions and supervision: SIGKILL and restart, corrupt store files,
a store that cannot be written, a thread that dies (real servers on loopback ports)."""

from __future__ import annotations

import hashlib
import json
import signal
import threading
import time
from collections.abc import Callable
from contextlib import AbstractContextManager
from pathlib import Path
from subprocess import Popen
from typing import Any

import httpx
import pytest
from server_harness import TOKEN, make_checkpoint, serve, serve_app, serve_process, settings

from server.app import create_app
from server.serving import build_state
from shared.api_client import publish_checkpoint

AUTH = {"Authorization": f"Bearer {TOKEN}"}


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("ckpt")
    return {
        name: make_checkpoint(d / f"{name}.safetensors", side=32, positions=3, seed=seed)
        for seed, name in enumerate("abcd")
    }


def store_server(ckpt: Path, store: Path) -> AbstractContextManager[tuple[str, Popen[bytes]]]:
    """``deictic serve --store-dir`` as its own process; killed with SIGKILL at the end."""
    env = {"DEICTIC_MANAGEMENT_TOKEN": TOKEN}
    return serve_process(ckpt, "--store-dir", str(store), env=env, stop=signal.SIGKILL)


def _policy(url: str) -> dict[str, Any]:
    return httpx.get(f"{url}/v1/policy", timeout=30).json()


@pytest.mark.slow
def test_sigkilled_server_restarts_on_the_last_pushed_version(
    ckpts: dict[str, Path], tmp_path: Path
) -> None:
    store = tmp_path / "store"
    with store_server(ckpts["a"], store) as (url, _):
        a = _policy(url)["version"]
        b = publish_checkpoint(url, ckpts["b"], TOKEN)["version"]
        c = publish_checkpoint(url, ckpts["c"], TOKEN)["version"]
    # Killed with SIGKILL right after the last push answered: no shutdown ran.
    with store_server(ckpts["a"], store) as (url, _):
        info = _policy(url)
        assert (info["version"], info["history"]) == (c, [a, b, c])
        r = httpx.post(f"{url}/v1/policy/rollback", headers=AUTH, timeout=30)
        assert r.status_code == 200 and r.json()["version"] == b
    with store_server(ckpts["d"], store) as (url, _):  # the start checkpoint only seeds
        assert _policy(url)["history"] == [a, b]
        assert httpx.get(f"{url}/readyz").json() == {"ready": True, "version": b}


def test_corrupt_store_files_are_skipped_with_a_log_line(
    ckpts: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    store = tmp_path / "store"
    with serve(ckpts["a"], store_dir=store) as url:
        a = _policy(url)["version"]
        b = publish_checkpoint(url, ckpts["b"], TOKEN)["version"]
        publish_checkpoint(url, ckpts["c"], TOKEN)
    shas = json.loads((store / "versions.json").read_text())["versions"]
    newest = store / f"{shas[-1]}.safetensors"
    raw = bytearray(newest.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    newest.write_bytes(bytes(raw))
    with (
        caplog.at_level("ERROR", logger="deictic.server"),
        serve(ckpts["d"], store_dir=store) as url,
    ):
        info = _policy(url)
        assert (info["version"], info["history"]) == (b, [a, b])
    assert "store: skipping corrupt version (digest mismatch)" in caplog.messages
    assert (store / f"{shas[-1]}.corrupt").exists() and not newest.exists()
    # A file whose digest matches but that does not validate is skipped too.
    junk = b"not a checkpoint"
    sha = hashlib.sha256(junk).hexdigest()
    (store / f"{sha}.safetensors").write_bytes(junk)
    doc = json.loads((store / "versions.json").read_text())
    (store / "versions.json").write_text(json.dumps({**doc, "versions": [*doc["versions"], sha]}))
    caplog.clear()
    with caplog.at_level("ERROR", logger="deictic.server"), serve(None, store_dir=store) as url:
        assert _policy(url)["history"] == [a, b]
    assert "store: skipping invalid version" in caplog.messages


def test_the_store_is_bounded_and_owned_by_one_server(
    ckpts: dict[str, Path], tmp_path: Path
) -> None:
    store = tmp_path / "store"
    with serve(ckpts["a"], store_dir=store, keep_versions=2) as url:
        for name in "bcd":
            publish_checkpoint(url, ckpts[name], TOKEN)
        assert len(_policy(url)["history"]) == 2
        assert len(list(store.glob("*.safetensors"))) == 2
        with pytest.raises(ValueError, match="in use by another server"):
            build_state(settings(None, store_dir=store))


def _eventually(check: Callable[[], bool], within: float = 10.0) -> bool:
    deadline = time.monotonic() + within
    while time.monotonic() < deadline:
        if check():
            return True
        time.sleep(0.1)
    return False


def test_a_store_that_cannot_be_written_refuses_pushes_and_readyz_says_why(
    ckpts: dict[str, Path], tmp_path: Path
) -> None:
    store, aside = tmp_path / "store", tmp_path / "aside"
    with serve(ckpts["a"], store_dir=store, monitor_interval_s=0.1) as url:
        c = httpx.Client(base_url=url, timeout=30)
        before = c.get("/v1/policy").json()["version"]
        store.rename(aside)
        store.write_bytes(b"")  # the directory's path is now a file: every write fails
        r = c.put("/v1/policy", content=ckpts["b"].read_bytes(), headers=AUTH)
        assert (r.status_code, r.json()["error"]) == (503, "store_unavailable"), r.text
        assert c.get("/v1/policy").json()["version"] == before
        ready = c.get("/readyz")
        assert ready.status_code == 503 and ready.json()["detail"].startswith("store: ")
        store.unlink()
        aside.rename(store)
        assert _eventually(lambda: c.get("/readyz").status_code == 200)
        assert c.put("/v1/policy", content=ckpts["b"].read_bytes(), headers=AUTH).status_code == 200


def test_a_thread_that_dies_makes_readyz_say_so(ckpts: dict[str, Path]) -> None:
    state = build_state(settings(ckpts["a"]))

    def boom(stop: threading.Event) -> None:
        raise RuntimeError("worker lost its queue")

    with serve_app(lambda port: create_app(settings(ckpts["a"], port), state)) as url:
        assert httpx.get(f"{url}/readyz").status_code == 200
        state.health.spawn("worker", boom)
        assert _eventually(lambda: httpx.get(f"{url}/readyz").status_code == 503)
        r = httpx.get(f"{url}/readyz")
        assert r.json() == {
            "error": "not_ready",
            "detail": "worker: thread died: RuntimeError('worker lost its queue')",
        }
        assert httpx.get(f"{url}/livez").status_code == 200
