"""The compose stack on a real Docker engine: what the live test and the compose
benchmark share (tests/test_compose_live.py, benchmarks/compose_learning.py).

:func:`docker_engine` installs Debian's ``docker.io`` and ``docker-compose`` when they
are missing and starts a ``dockerd`` when none answers (stopping only that one), or
raises :class:`EngineUnavailable` with the reason. :func:`compose_stack` builds the
image from the local wheelhouse on ``python:3.11-slim`` or, where no registry
answers, on ``scripts/base-image.sh``'s base, makes the secrets as docs/deploy.md
says, and brings the stack up with our router (``compose/router-local.yml``), the
given services' overrides and N workers; it takes it down again with ``down -v``.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from shared import net
from shared.net import free_port

ROOT = Path(__file__).resolve().parents[1]
TAG = "live"
IMAGE = f"deictic:{TAG}"
LOCAL_BASE = "deictic-base:bookworm"
OUT = "/checkpoints/block-align"
"""The compose learner's --out."""
PROBE = """
import sys, threading
from pathlib import Path
from workers.transport import Security, TransportConfig, open_session
from workers.wire import decode_control
sec = Security(user="worker", password_file=Path("/run/secrets/zenoh_worker_password"),
               tls_ca=Path("/run/secrets/zenoh_ca"))
s = open_session(TransportConfig(connect=("tls/router:7447",), security=sec))
got, done = [], threading.Event()
def on(sample):
    m = decode_control(sample.payload.to_bytes())
    if not m.stop:
        got.append(m); done.set()
sub = s.declare_subscriber("deictic/compose/control", on)
done.wait(20)
print(got[0].model_dump_json() if got else "{}")
s.close()
"""
"""Prints the learner's next control message as JSON ({} when none comes in 20 s)."""


def run(cmd: list[str], timeout: float = 120, check: bool = True, **kw: Any) -> str:
    p = subprocess.run(
        ["nice", *cmd], capture_output=True, text=True, timeout=timeout, check=False, **kw
    )
    if check and p.returncode != 0:
        raise AssertionError(f"{' '.join(cmd)} -> {p.returncode}\n{p.stdout}\n{p.stderr}")
    return p.stdout


def ok(cmd: list[str], timeout: float = 30) -> bool:
    try:
        return subprocess.run(cmd, capture_output=True, timeout=timeout).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        return False


def wait_for(what: str, cond: Callable[[], Any], timeout: float, every: float = 2.0) -> Any:
    """``shared.net.wait_for``, polling a compose stack every 2 s by default."""
    return net.wait_for(what, cond, timeout, every)


@dataclass
class Timings:
    """Seconds each stage took, printed at the end (pytest -s shows them)."""

    marks: dict[str, float] = field(default_factory=dict)
    t: float = field(default_factory=time.monotonic)

    def mark(self, name: str) -> None:
        now = time.monotonic()
        self.marks[name] = round(now - self.t, 1)
        self.t = now


def compose_cli() -> list[str] | None:
    if ok(["docker", "compose", "version"]):
        return ["docker", "compose"]
    if shutil.which("docker-compose"):
        return ["docker-compose"]
    return None


class EngineUnavailable(RuntimeError):
    """No Docker engine or compose CLI can be had here; the message says why."""


@contextmanager
def docker_engine(log_dir: Path) -> Iterator[tuple[list[str], Timings]]:
    """A docker engine and compose CLI, installed and started when missing."""
    timings = Timings()
    if compose_cli() is None or shutil.which("docker") is None:
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            raise EngineUnavailable("no docker/compose, and no root apt-get to install them")
        apt = ["env", "DEBIAN_FRONTEND=noninteractive", "nice", "apt-get"]
        if not ok([*apt, "update", "-q"], 300) or not ok(
            [*apt, "install", "-y", "-q", "docker.io", "docker-compose"], 600
        ):
            raise EngineUnavailable("apt-get could not install docker.io and docker-compose")
    cli = compose_cli()
    if cli is None:
        raise EngineUnavailable("no compose CLI after installing docker-compose")
    timings.mark("engine install")
    daemon = None
    if not ok(["docker", "info"]):
        if os.geteuid() != 0 or shutil.which("dockerd") is None:
            raise EngineUnavailable("no docker engine answers, and none can be started (root)")
        log = (log_dir / "dockerd.log").open("w")
        daemon = subprocess.Popen(
            ["nice", "dockerd", "--storage-driver=vfs", "--iptables=false", "--bridge=none"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while not ok(["docker", "info"]):
            if daemon.poll() is not None or time.monotonic() > deadline:
                daemon.kill()
                raise EngineUnavailable(f"dockerd did not start (see {log.name})")
            time.sleep(1)
    timings.mark("engine start")
    try:
        yield cli, timings
    finally:
        if daemon is not None:
            daemon.send_signal(signal.SIGTERM)
            try:
                daemon.wait(60)
            except subprocess.TimeoutExpired:
                daemon.kill()


def base_image() -> str:
    """python:3.11-slim where a registry gives it, else the local debootstrap base."""
    if ok(["docker", "image", "inspect", "python:3.11-slim"]):
        return "python:3.11-slim"
    if ok(["docker", "pull", "python:3.11-slim"], 120):
        return "python:3.11-slim"
    if not ok(["docker", "image", "inspect", LOCAL_BASE]):
        run(["sh", "scripts/base-image.sh", LOCAL_BASE], timeout=900, cwd=ROOT)
    return LOCAL_BASE


@dataclass
@dataclass
class Stack:
    """One compose project of the test and the ways to look into it."""

    cli: list[str]
    files: list[Path]
    project: str
    env: dict[str, str]
    port: int
    timings: Timings
    up_at: float = 0.0
    """time.monotonic() when ``compose up`` began."""

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> str:
        files = [a for f in self.files for a in ("-f", str(f))]
        cmd = [*self.cli, "-p", self.project, *files, *args]
        return run(cmd, timeout=timeout, check=check, cwd=ROOT, env=self.env)

    def containers(self, service: str) -> list[str]:
        return self.compose("ps", "-q", service).split()

    def inspect(self, container: str) -> dict[str, Any]:
        data: list[dict[str, Any]] = json.loads(run(["docker", "inspect", container]))
        return data[0]

    def healthy(self, service: str) -> bool:
        ids = self.containers(service)
        return bool(ids) and all(
            self.inspect(c)["State"].get("Health", {}).get("Status") == "healthy" for c in ids
        )

    def control(self) -> dict[str, Any]:
        """The learner's latest control message, read inside a worker container."""
        for c in self.containers("worker"):
            if self.inspect(c)["State"]["Running"]:
                out = run(["docker", "exec", c, "python", "-c", PROBE], timeout=60, check=False)
                lines = out.strip().splitlines()
                data: dict[str, Any] = json.loads(lines[-1]) if lines else {}
                return data
        return {}

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"


def secrets(d: Path) -> dict[str, Path]:
    """The compose secrets, made as docs/deploy.md says, readable by the image's user."""
    run(["sh", str(ROOT / "scripts" / "zenoh-secrets.sh")], cwd=d)
    token = d / "deploy" / "management.token"
    token.write_text(os.urandom(32).hex() + "\n")
    z = d / "deploy" / "zenoh"
    files = {
        "management_token": token,
        "zenoh_users": z / "users.txt",
        "zenoh_ca": z / "ca.pem",
        "zenoh_router_cert": z / "router.pem",
        "zenoh_router_key": z / "router.key",
        "zenoh_learner_password": z / "learner.password",
        "zenoh_worker_password": z / "worker.password",
    }
    for p in (d / "deploy", z, *files.values()):
        os.chown(p, 10001, 10001)
    return files


def build_image(timings: Timings) -> None:
    """The image, from the local wheelhouse (made first when missing)."""
    if not any((ROOT / "compose" / "wheelhouse").glob("torch-*.whl")):
        run(["sh", "scripts/wheelhouse.sh"], timeout=900, cwd=ROOT)
    base = base_image()
    timings.mark(f"base image ({base})")
    run(
        [
            "docker", "build", "--network", "host", "-t", IMAGE,
            "--build-arg", f"BASE_IMAGE={base}", "--build-arg", "TORCH_INDEX_URL=",
            "--build-arg", "PIP_NO_INDEX=1", str(ROOT),
        ],
        timeout=900,
        env={**os.environ, "DOCKER_BUILDKIT": "0"},
    )  # fmt: skip
    timings.mark("image build")


def compose_file() -> dict[str, Any]:
    """docker-compose.yml as data."""
    data: dict[str, Any] = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return data


@contextmanager
def compose_stack(
    cli: list[str],
    timings: Timings,
    d: Path,
    workers: int,
    services: dict[str, Any] | None = None,
) -> Iterator[Stack]:
    """The stack up with ``workers`` workers and ``services`` overrides (compose's
    own merge of a further file), the policy server healthy; down -v after."""
    build_image(timings)
    files = secrets(d)
    live = {
        # Compose v1 reads a file whose services are empty as format 1 and refuses to
        # merge it: an empty override of the learner changes nothing and keeps it v3.
        "services": services or {"learner": {}},
        "secrets": {name: {"file": str(p)} for name, p in files.items()},
    }
    (d / "live.yml").write_text(yaml.safe_dump(live))
    port = free_port()
    env = {**os.environ, "DEICTIC_TAG": TAG, "DEICTIC_POLICY_PORT": str(port)}
    # Removing a container copies nothing but deletes a whole file system under vfs:
    # six at once take longer than compose's default 60 s API read timeout.
    env |= {"COMPOSE_HTTP_TIMEOUT": "600", "DOCKER_CLIENT_TIMEOUT": "600"}
    s = Stack(
        cli,
        [ROOT / "docker-compose.yml", ROOT / "compose" / "router-local.yml", d / "live.yml"],
        f"deictic-live-{os.getpid()}",
        env,
        port,
        timings,
    )
    try:
        s.up_at = time.monotonic()
        s.compose("up", "-d", "--no-build", "--scale", f"worker={workers}", timeout=600)
        wait_for("a healthy policy server", lambda: s.healthy("policy"), 420, 3)
        timings.mark("stack up (policy healthy)")
        yield s
    finally:
        if s.compose("ps", "-q", check=False).strip():
            print(s.compose("logs", "--tail", "30", check=False))
        s.compose("down", "-v", "--remove-orphans", timeout=300, check=False)
        print("timings (s):", json.dumps(timings.marks))
