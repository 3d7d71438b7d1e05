"""Schemathesis over the live OpenAPI schema: no 5xx for any generated input."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

import httpx
import pytest
from server_harness import TOKEN, make_checkpoint, serve

ST = Path(sys.executable).with_name("schemathesis")
pytestmark = pytest.mark.slow  # real server processes, ~10 s each


def test_schemathesis_finds_no_server_error(tmp_path: Path) -> None:
    ckpt = make_checkpoint(tmp_path / "p.safetensors")
    with serve(ckpt) as url:
        # Every check but "schema-valid data is accepted": a schema cannot say which
        # bytes are a valid checkpoint or PNG, so valid-looking garbage is rightly 4xx.
        run = subprocess.run(
            [
                str(ST),
                "run",
                f"{url}/openapi.json",
                "--checks",
                "all",
                "--exclude-checks",
                "positive_data_acceptance",
                "--max-examples",
                "60",
                "--seed",
                "0",
                "--header",
                f"Authorization: Bearer {TOKEN}",
                "--report-dir",
                str(tmp_path / "report"),
            ],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
        tail = run.stdout[-3000:]
        assert run.returncode == 0, tail
        assert re.search(r"\d+ generated, \d+ passed", tail), tail
        metrics = httpx.get(f"{url}/metrics").text
    statuses = set(re.findall(r'status="(\d+)"', metrics))
    assert statuses and not any(s.startswith("5") for s in statuses), statuses
    assert any(s.startswith("4") for s in statuses)  # it did send bad input
