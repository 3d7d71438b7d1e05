"""``deictic serve`` as a real process: env settings, token file, JSON logs, bad usage."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from server_harness import make_checkpoint

from shared.net import free_port, wait_ready

DEICTIC = Path(sys.executable).with_name("deictic")
pytestmark = pytest.mark.slow  # real server processes, ~10 s each


def test_serve_process_answers_and_logs_json(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "p.safetensors")
    (tmp_path / "token").write_text("file-token\n")
    port = free_port()
    env = {**os.environ, "DEICTIC_TORCH_THREADS": "1", "DEICTIC_STATE_KEY": "k" * 32}
    proc = subprocess.Popen(
        [
            str(DEICTIC),
            "serve",
            "--checkpoint",
            str(ckpt),
            "--port",
            str(port),
            "--token-file",
            str(tmp_path / "token"),
        ],
        env=env,
        stderr=subprocess.PIPE,
        text=True,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, 60)
        auth = {"Authorization": "Bearer file-token"}
        assert httpx.post(f"{url}/v1/policy/rollback", headers=auth).status_code == 409
        assert httpx.post(f"{url}/v1/policy/rollback").status_code == 401
        ex = httpx.get(f"{url}/openapi.json").json()["paths"]["/v1/act"]["post"]["requestBody"]
        r = httpx.post(f"{url}/v1/act", json=ex["content"]["application/json"]["example"])
        assert r.status_code == 200
    finally:
        proc.terminate()
        _, err = proc.communicate(timeout=20)
    lines = [json.loads(line) for line in err.splitlines() if line.startswith("{")]
    msgs = {rec["msg"] for rec in lines}
    assert {"policy validated", "policy serving", "request"} <= msgs, msgs
    req = next(rec for rec in lines if rec["msg"] == "request" and rec["path"] == "/v1/act")
    assert req["status"] == 200 and req["ms"] > 0


def test_serve_bad_usage_exits_2_in_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "bad.safetensors"
    bad.write_bytes(b"not a checkpoint at all")
    for args, env in (
        (["--checkpoint", str(bad)], {}),
        (["--checkpoint", str(tmp_path / "missing")], {}),
        ([], {"DEICTIC_PORT": "not-a-port"}),
    ):
        run = subprocess.run(
            [str(DEICTIC), "serve", *args],
            env={**os.environ, **env},
            capture_output=True,
            text=True,
            timeout=60,
            check=False,
        )
        assert run.returncode == 2, run.stderr
        assert len(run.stderr.strip().splitlines()) == 1, run.stderr
        assert "error" in run.stderr
