"""docker-compose.yml, its overrides and the Dockerfile cannot drift from the code.

No docker engine is needed: each service's command is checked against the
real CLI twice, parsed in full by ``deictic``'s own parser (every option and
value must exist and be valid) and run as a process with ``--help``; the
router that ``compose/router-local.yml`` swaps in runs for real with the
compose router's config. tests/test_compose_live.py runs the stack itself.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest
import yaml

from cli.main import build_parser
from shared.net import free_port

ROOT = Path(__file__).resolve().parents[1]
DEICTIC = str(Path(sys.executable).parent / "deictic")
OVERRIDES = ("compose/router-local.yml", "compose/flywheel.yml")


def compose(name: str = "docker-compose.yml") -> dict[str, Any]:
    data = yaml.safe_load((ROOT / name).read_text())
    assert isinstance(data, dict)
    return data


def built(service: dict[str, Any]) -> bool:
    """Built from this project's Dockerfile."""
    build = service.get("build")
    return isinstance(build, dict) and build.get("context") == "."


def project_services() -> dict[str, list[str]]:
    """The services built from this project's Dockerfile, with their commands."""
    services = {n: s["command"] for n, s in compose()["services"].items() if built(s)}
    for name in OVERRIDES:
        for n, s in compose(name)["services"].items():
            if built(s):
                services[f"{n} ({name})"] = s["command"]
    return services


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
        # A list (swarm's loader refuses the map form); they retry the router until it answers.
        assert services[name]["depends_on"] == ["router"]
        assert services[name]["deploy"]["restart_policy"]["condition"] in ("any", "on-failure")
        assert "tls/router:7447" in services[name]["command"]  # TLS, with a password
        assert "--password-file" in services[name]["command"]
    assert "checkpoints" in c["volumes"]
    learner_out = services["learner"]["command"]
    out = learner_out[learner_out.index("--out") + 1]
    served = services["policy"]["command"]
    assert served[served.index("--checkpoint") + 1].startswith(out + "/")
    assert served[served.index("--host") + 1] == "0.0.0.0"


def test_dockerfile_is_one_image_with_the_pins_a_user_and_build_arguments() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "ARG BASE_IMAGE=python:3.11-slim" in text
    for arg in ("TORCH_INDEX_URL", "WHEELHOUSE", "PIP_NO_INDEX", "DEICTIC_UID"):
        assert f"ARG {arg}" in text
    assert "-c constraints.txt" in text
    assert "\nUSER deictic\n" in text  # not root
    packages = ["shared", "workers", "server", "robot_client", "cli"]
    # One COPY of the build context: .dockerignore lets through every package
    # pyproject.toml installs, and nothing else but the wheelhouse.
    assert "COPY . /src" in text
    lines = (ROOT / ".dockerignore").read_text().splitlines()
    ignore = [ln for ln in lines if ln and not ln.startswith("#")]
    assert ignore[0] == "*" and {f"!{p}/" for p in packages} <= set(ignore)
    assert "!compose/wheelhouse/" in ignore and "COPY deploy" not in text  # secrets stay out


def test_every_built_service_shares_the_build_and_the_learner_and_server_have_healthchecks() -> (
    None
):
    services = compose()["services"]
    builds = [s["build"] for s in services.values() if built(s)]
    assert len(builds) == 3 and all(b == builds[0] for b in builds)
    assert set(builds[0]["args"]) >= {"BASE_IMAGE", "TORCH_INDEX_URL", "WHEELHOUSE"}
    for name in ("learner", "policy"):
        probe = services[name]["healthcheck"]["test"]
        assert probe[:3] == ["CMD", "python", "-c"]
        compile(probe[3], name, "exec")
    learner_out = services["learner"]["command"]
    out = learner_out[learner_out.index("--out") + 1]
    assert f"'{out}/learner.csv'" in services["learner"]["healthcheck"]["test"][3]
    assert "/readyz" in services["policy"]["healthcheck"]["test"][3]


def test_the_local_router_override_keeps_the_official_routers_config_and_secrets() -> None:
    base, ours = compose()["services"]["router"], compose(OVERRIDES[0])["services"]["router"]
    assert base["image"].startswith("eclipse/zenoh:")  # the default stays official
    assert ours["build"] == compose()["services"]["learner"]["build"]
    command = ours["command"]
    config = base["volumes"][0].split(":")[1]
    assert command[command.index("--zenoh-config") + 1] == config
    assert command[command.index("--listen") + 1] == "tls/0.0.0.0:7447"
    assert "volumes" not in ours and "secrets" not in ours  # merged from the base file
    assert "healthcheck" in ours


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs openssl")
@pytest.mark.slow
def test_deictic_router_routes_with_the_compose_router_config(tmp_path: Path) -> None:
    """The compose secrets and zenohd config, with paths moved here: the learner's
    weights reach a worker, a worker's episode the learner; SIGTERM stops it cleanly."""
    from test_zenoh_security import Inbox, client

    script = ROOT / "scripts" / "zenoh-secrets.sh"
    subprocess.run(["sh", str(script), "localhost"], cwd=tmp_path, check=True, capture_output=True)
    secrets = tmp_path / "deploy" / "zenoh"
    names = {
        "zenoh_users": "users.txt",
        "zenoh_ca": "ca.pem",
        "zenoh_router_cert": "router.pem",
        "zenoh_router_key": "router.key",
    }
    text = (ROOT / "compose" / "zenoh-router.json5").read_text()
    for secret, name in names.items():
        text = text.replace(f"/run/secrets/{secret}", str(secrets / name))
    (tmp_path / "router.json5").write_text(text)
    endpoint = f"tls/localhost:{free_port()}"
    router = subprocess.Popen(
        [DEICTIC, "router", "--listen", endpoint, "--zenoh-config", str(tmp_path / "router.json5")],
        stderr=subprocess.PIPE,
        text=True,
    )
    sessions: list[Any] = []  # closed before the router stops, or they retry for ever
    try:
        ca = secrets / "ca.pem"
        password = {
            u: (secrets / f"{u}.password").read_text().strip() for u in ("learner", "worker")
        }
        deadline = time.monotonic() + 20
        while True:
            try:
                learner = client(endpoint, ca, "learner", password["learner"], tmp_path)
                sessions.append(learner)
                break
            except Exception:
                if time.monotonic() > deadline or router.poll() is not None:
                    raise
                time.sleep(0.2)
        worker = client(endpoint, ca, "worker", password["worker"], tmp_path)
        sessions.append(worker)
        weights, episodes = (
            Inbox(worker, "deictic/t/weights"),
            Inbox(learner, "deictic/t/transitions/*"),
        )
        time.sleep(0.5)  # declarations reach the router
        learner.put("deictic/t/weights", b"w1")
        worker.put("deictic/t/transitions/w", b"e1")
        assert weights.has(b"w1") and episodes.has(b"e1")
        other = client(endpoint, ca, "worker", password["worker"], tmp_path)
        sessions.append(other)
        heard = Inbox(other, "deictic/t/weights")
        time.sleep(0.5)
        worker.put("deictic/t/weights", b"forged")  # access control: only the learner
        assert not heard.has(b"forged", timeout=1.0)
    finally:
        for session in sessions:
            session.close()
        router.terminate()
        _, err = router.communicate(timeout=20)
    assert router.returncode == 0, err
    assert f"listening on {endpoint}" in err and "stopped" in err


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
