"""docker-compose.yml and the Dockerfile cannot drift from the code.

No docker engine runs here, so each service's command is checked against the
real CLI twice: parsed in full by ``deictic``'s own parser (every option and
value must exist and be valid) and run as a process with ``--help``.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from cli.main import build_parser

ROOT = Path(__file__).resolve().parents[1]
DEICTIC = str(Path(sys.executable).parent / "deictic")


def compose() -> dict[str, Any]:
    data = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    assert isinstance(data, dict)
    return data


def project_services() -> dict[str, list[str]]:
    """The services built from this project's Dockerfile, with their commands."""
    return {n: s["command"] for n, s in compose()["services"].items() if s.get("build") == "."}


def test_compose_has_router_learner_workers_server_and_volume() -> None:
    c = compose()
    services = c["services"]
    assert set(services) >= {"router", "learner", "worker", "policy"}
    router = services["router"]
    assert router["image"].startswith("eclipse/zenoh:")
    assert "healthcheck" in router and "--no-multicast-scouting" in router["command"]
    worker = services["worker"]
    # Scalable with --scale worker=N: no fixed name or host port.
    assert "container_name" not in worker and "ports" not in worker
    for name in ("learner", "worker"):
        assert services[name]["depends_on"]["router"]["condition"] == "service_healthy"
        assert "tls/router:7447" in services[name]["command"]  # TLS, with a password
        assert "--password-file" in services[name]["command"]
    assert "checkpoints" in c["volumes"]
    learner_out = services["learner"]["command"]
    out = learner_out[learner_out.index("--out") + 1]
    served = services["policy"]["command"]
    assert served[served.index("--checkpoint") + 1].startswith(out + "/")
    assert served[served.index("--host") + 1] == "0.0.0.0"


def test_dockerfile_is_one_slim_image_with_the_pins() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11-slim" in text
    assert "-c constraints.txt" in text
    for path in ("shared", "workers", "server"):
        assert f"COPY {path} ./{path}" in text


@pytest.mark.parametrize("service", sorted(project_services()))
def test_service_command_parses_with_the_real_cli(service: str) -> None:
    command = project_services()[service]
    assert command[0] == "deictic"
    build_parser().parse_args(command[1:])  # exits 2 on any unknown option or bad value
    p = subprocess.run(
        [DEICTIC, *command[1:2], "--help"], capture_output=True, text=True, timeout=60
    )
    assert p.returncode == 0, p.stderr
    for option in (a for a in command[2:] if a.startswith("--")):
        assert option in p.stdout, f"{service}: {option} missing from deictic {command[1]}"
