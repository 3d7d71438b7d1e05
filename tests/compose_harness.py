"""The compose stack on a real Docker engine: what the live tests and the compose
benchmark share (tests/test_compose_live.py, tests/test_swarm_live.py,
benchmarks/compose_learning.py).

:func:`docker_engine` installs Debian's ``docker.io`` and ``docker-compose`` when they
are missing and starts a ``dockerd`` when none answers (stopping only that one), or
raises :class:`EngineUnavailable` with the reason. :func:`compose_stack` builds the
image from the local wheelhouse on ``python:3.11-slim`` or, where no registry
answers, on ``scripts/base-image.sh``'s base, makes the secrets as docs/deploy.md
says, and brings the stack up with our router (``compose/router-local.yml``), the
given services' overrides and N workers; it takes it down again with ``down -v``.
:func:`swarm_mode` makes the engine a single-node swarm with every role's label, and
:func:`swarm_stack` deploys the same files as a swarm stack (``docker stack
deploy``), scales its workers with ``docker service scale`` and removes it with
``docker stack rm``. Both stacks answer the checks the same way (:class:`Services`),
and :class:`Poller` asks either one's policy server for actions all along.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import yaml

from shared import net
from shared.api import act_request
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
from shared.transport import Security, TransportConfig, open_session
from shared.wire import decode_control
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
ROLES = ("router", "learner", "policy")
"""The node labels ``deictic.<role>=true`` that docker-compose.yml's placement asks for."""
STACK_LABEL = "com.docker.stack.namespace"
"""The label swarm puts on a stack's services, tasks' containers, networks, secrets and
volumes."""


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


class Services:
    """The checks' view of a running stack, compose's or swarm's: a service's
    containers, their state, the learner's control messages and the policy server's
    address on this host."""

    port: int
    """The policy server's port on this host."""
    timings: Timings

    def containers(self, service: str) -> list[str]:
        """The ids of ``service``'s running containers."""
        raise NotImplementedError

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
                try:
                    data: dict[str, Any] = json.loads(lines[-1]) if lines else {}
                except ValueError:  # the container went between the listing and the exec
                    continue
                return data
        return {}

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"


@dataclass
class Stack(Services):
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


BUILD_STAGE_LABEL = "org.deictic.stage=build"
"""The label the Dockerfile puts on its build stage's images (none of which a service
runs), so that a test can remove them after the build."""


def image_id(ref: str) -> str | None:
    """``ref``'s image id, or None where the engine has no such image."""
    out = run(["docker", "image", "inspect", "--format", "{{.Id}}", ref], check=False)
    return out.strip() or None


def reclaim_disk() -> None:
    """Remove what earlier live runs left on this engine: their stopped or dead
    containers (named ``deictic-live-*``). Under vfs each one holds a full copy of the
    image's file system, and a CI host keeps its engine from run to run."""
    stale = run(
        ["docker", "ps", "-aq", "--filter", "name=deictic-live-", "--filter", "status=exited",
         "--filter", "status=dead", "--filter", "status=created"],
        check=False,
    ).split()  # fmt: skip
    if stale:
        run(["docker", "rm", "-f", *stale], timeout=600, check=False)


def need_disk(containers: int) -> None:
    """Fail with the figures unless the engine's disk holds ``containers`` more copies
    of the image and one spare (vfs copies the whole file system per container)."""
    root = run(["docker", "info", "--format", "{{.DockerRootDir}}"]).strip() or "/"
    size = int(run(["docker", "image", "inspect", "--format", "{{.Size}}", IMAGE]).strip())
    free = shutil.disk_usage(root).free
    if free < size * (containers + 1):
        raise AssertionError(
            f"{root} has {free / 2**30:.1f} GiB free; {containers} containers of {IMAGE} "
            f"({size / 2**30:.2f} GiB each under vfs) and a spare need "
            f"{size * (containers + 1) / 2**30:.1f} GiB"
        )


def build_image(timings: Timings) -> None:
    """The image, from the local wheelhouse (made first when missing, and again when
    the project's requirements changed after it). The image it replaces and the build
    stage's images are removed after, and earlier runs' stopped containers before: a
    CI host's engine outlives the run, and under vfs every image layer is a full copy."""
    reclaim_disk()
    wheels = ROOT / "compose" / "wheelhouse"
    made = wheels.stat().st_mtime if wheels.is_dir() else 0.0
    changed = any((ROOT / f).stat().st_mtime > made for f in ("pyproject.toml", "constraints.txt"))
    if changed or not any(wheels.glob("torch-*.whl")):
        run(["sh", "scripts/wheelhouse.sh"], timeout=900, cwd=ROOT)
        wheels.touch()  # pip skips the wheels it has, and so may leave the folder as it was
    base = base_image()
    timings.mark(f"base image ({base})")
    before = image_id(IMAGE)
    run(
        [
            "docker", "build", "--network", "host", "-t", IMAGE,
            "--build-arg", f"BASE_IMAGE={base}", "--build-arg", "TORCH_INDEX_URL=",
            "--build-arg", "PIP_NO_INDEX=1", str(ROOT),
        ],
        timeout=900,
        env={**os.environ, "DOCKER_BUILDKIT": "0"},
    )  # fmt: skip
    if before is not None and before != image_id(IMAGE):
        run(["docker", "rmi", before], timeout=600, check=False)  # and its untagged parents
    run(
        ["docker", "image", "prune", "-f", "--filter", f"label={BUILD_STAGE_LABEL}"],
        timeout=600,
        check=False,
    )
    timings.mark("image build")


def compose_file() -> dict[str, Any]:
    """docker-compose.yml as data."""
    data: dict[str, Any] = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return data


def short_learner(base: dict[str, Any]) -> list[str]:
    """compose's learner command, on block-align's first stage with frequent checkpoints."""
    cmd = list(base["services"]["learner"]["command"])
    cmd[cmd.index("--checkpoint-every") + 1] = "30"
    assert cmd[cmd.index("--out") + 1] == OUT
    extra = ["--no-curriculum", "--stage", "1", "--episodes", "100000"]
    # No evaluations; the one a stopped learner runs before its last checkpoint is short.
    extra += ["--eval-every", "0", "--eval-episodes", "1"]
    return [*cmd, *extra, "--publish-every", "10", "--no-tensorboard"]


def live_files(d: Path, services: dict[str, Any] | None) -> list[Path]:
    """The stack's files: docker-compose.yml, our router, and ``d``/live.yml with the
    ``services`` overrides and the secrets made in ``d``."""
    live = {
        # Compose v1 reads a file whose services are empty as format 1 and refuses to
        # merge it: an empty override of the learner changes nothing and keeps it v3.
        "services": services or {"learner": {}},
        "secrets": {name: {"file": str(p)} for name, p in secrets(d).items()},
    }
    (d / "live.yml").write_text(yaml.safe_dump(live))
    return [ROOT / "docker-compose.yml", ROOT / "compose" / "router-local.yml", d / "live.yml"]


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
    files = live_files(d, services)
    port = free_port()
    env = {**os.environ, "DEICTIC_TAG": TAG, "DEICTIC_POLICY_PORT": str(port)}
    # Removing a container copies nothing but deletes a whole file system under vfs:
    # six at once take longer than compose's default 60 s API read timeout.
    env |= {"COMPOSE_HTTP_TIMEOUT": "600", "DOCKER_CLIENT_TIMEOUT": "600"}
    s = Stack(cli, files, f"deictic-live-{os.getpid()}", env, port, timings)
    try:
        need_disk(3 + workers)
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


def workers_heard(stack: Services) -> tuple[set[str], dict[str, Any], int, str]:
    """Wait until the learner has acked every running worker and updated: the workers'
    hostnames, the learner's control then, the episodes it accepted and its learner.csv."""
    hosts = {stack.inspect(c)["Config"]["Hostname"] for c in stack.containers("worker")}

    def heard() -> dict[str, Any] | None:
        c = stack.control()
        ids = {w.rsplit("-", 1)[0] for w in c.get("acks", {})}
        return c if hosts <= ids and c.get("updates", 0) > 0 else None

    c = wait_for("episodes from all three workers", heard, 300, 3)
    csv = run(["docker", "exec", stack.containers("learner")[0], "cat", f"{OUT}/learner.csv"])
    rows = [ln.split(",") for ln in csv.strip().splitlines()]
    return hosts, c, int(rows[-1][rows[0].index("accepted")]), csv


class Poller:
    """POST /v1/act every 0.2 s in a thread; counts failures and the versions seen."""

    def __init__(self, stack: Services) -> None:
        info = httpx.get(stack.url("/v1/policy"), timeout=10).json()
        hm = info["heightmap"]
        body = act_request(
            np.zeros(hm["shape"], np.float32), hm["pixel_size"], tuple(hm["origin"]), False
        ).model_dump(mode="json")
        self.versions: list[str] = []
        self.failures: list[str] = []
        self._stop = threading.Event()

        def loop() -> None:
            with httpx.Client(timeout=10) as client:
                while not self._stop.is_set():
                    try:
                        r = client.post(stack.url("/v1/act"), json=body)
                        if r.status_code == 200:
                            self.versions.append(r.json()["policy_version"])
                        else:
                            self.failures.append(f"{r.status_code} {r.text[:200]}")
                    except httpx.HTTPError as err:
                        self.failures.append(repr(err))
                    self._stop.wait(0.2)

        self._thread = threading.Thread(target=loop, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(30)


def swarm_state() -> str:
    """This engine's swarm state: ``inactive``, ``active``, ..."""
    return run(["docker", "info", "--format", "{{.Swarm.LocalNodeState}}"]).strip()


@contextmanager
def swarm_mode(timings: Timings) -> Iterator[str]:
    """This engine as a single-node swarm whose node carries every role's label
    (``deictic.<role>=true``), yielding the node's id. A swarm it made it leaves after
    (and the gateway bridge that joining made); one already there it only labels and
    unlabels. :class:`EngineUnavailable` where the docker CLI has no ``docker stack
    config`` (Debian bookworm's 20.10): CLIs that old refuse a file with no ``version:``."""
    if not ok(["docker", "stack", "config", "--help"]):
        # Debian bookworm's 20.10 CLI, e.g.: it refuses a compose file without `version:`.
        raise EngineUnavailable("this docker CLI is too old for docker-compose.yml as a stack")
    made = swarm_state() != "active"
    if made:
        run(["docker", "swarm", "init", "--advertise-addr", "127.0.0.1"])
    node = run(["docker", "info", "--format", "{{.Swarm.NodeID}}"]).strip()
    labels = [f"deictic.{role}" for role in ROLES]
    try:
        add = [a for label in labels for a in ("--label-add", f"{label}=true")]
        run(["docker", "node", "update", *add, node])
        timings.mark("swarm init, node labelled" if made else "node labelled")
        yield node
    finally:
        if made:
            run(["docker", "swarm", "leave", "--force"], timeout=300, check=False)
            run(["docker", "network", "rm", "docker_gwbridge"], check=False)
        else:
            rm = [a for label in labels for a in ("--label-rm", label)]
            run(["docker", "node", "update", *rm, node], check=False)


@dataclass
class SwarmStack(Services):
    """One swarm stack of the test and the ways to look into it."""

    files: list[Path]
    name: str
    env: dict[str, str]
    port: int
    timings: Timings

    def docker(self, *args: str, timeout: float = 300, check: bool = True) -> str:
        return run(["docker", *args], timeout=timeout, check=check, cwd=ROOT, env=self.env)

    def service(self, service: str) -> str:
        """The swarm service's name: the stack's name, then the compose service's."""
        return f"{self.name}_{service}"

    def containers(self, service: str) -> list[str]:
        label = f"label=com.docker.swarm.service.name={self.service(service)}"
        return self.docker("ps", "-q", "--filter", label).split()

    def tasks(self, service: str) -> list[dict[str, Any]]:
        """Every task of ``service`` swarm still keeps (running, and the history of
        each slot), as ``docker inspect`` gives them."""
        ids = self.docker("service", "ps", "-q", "--no-trunc", self.service(service)).split()
        data: list[dict[str, Any]] = json.loads(self.docker("inspect", *ids)) if ids else []
        return data

    def scale(self, service: str, replicas: int) -> None:
        self.docker("service", "scale", "--detach", f"{self.service(service)}={replicas}")

    def left(self) -> dict[str, list[str]]:
        """What of the stack the engine still holds, by kind (empty lists once gone)."""
        label = f"label={STACK_LABEL}={self.name}"
        kinds = {
            "service": ["service", "ls"],
            "container": ["ps", "-a"],
            "network": ["network", "ls"],
            "secret": ["secret", "ls"],
            "config": ["config", "ls"],
            "volume": ["volume", "ls"],
        }
        return {
            kind: self.docker(*cmd, "-q", "--filter", label, check=False).split()
            for kind, cmd in kinds.items()
        }

    def remove(self, timeout: float = 420) -> dict[str, list[str]]:
        """``docker stack rm``, then wait until its containers and networks are gone
        (vfs deletes each container's whole file system); what is left, volumes
        included: ``docker stack rm`` keeps those."""
        self.docker("stack", "rm", self.name, check=False)

        def gone() -> bool:
            left = self.left()
            return not any(left[k] for k in ("service", "container", "network"))

        wait_for(f"stack {self.name} removed", gone, timeout, 3)
        return self.left()

    def url(self, path: str) -> str:
        return f"http://127.0.0.1:{self.port}{path}"


@contextmanager
def swarm_stack(
    timings: Timings,
    d: Path,
    workers: int,
    services: dict[str, Any] | None = None,
) -> Iterator[SwarmStack]:
    """The compose files deployed as a swarm stack with ``services`` overrides (the
    stack's own merge of a further file), workers scaled to ``workers`` with ``docker
    service scale``, and the policy server healthy; ``docker stack rm`` after, and the
    volumes it keeps removed. The engine must be a swarm manager (:func:`swarm_mode`)."""
    build_image(timings)
    files = live_files(d, services)
    port = free_port()
    env = {**os.environ, "DEICTIC_TAG": TAG, "DEICTIC_POLICY_PORT": str(port)}
    s = SwarmStack(files, f"deictic-live-{os.getpid()}", env, port, timings)
    compose_files = [a for f in files for a in ("-c", str(f))]
    try:
        need_disk(3 + workers + 1)  # and a rescheduled task's
        # No registry to ask for the image's digest: each node runs its local image.
        s.docker("stack", "deploy", "--resolve-image", "never", *compose_files, s.name)
        s.scale("worker", workers)
        wait_for("a healthy policy server", lambda: s.healthy("policy"), 420, 3)
        wait_for("the policy server on this host's port", lambda: ok_http(s.url("/readyz")), 60)
        timings.mark("stack deployed (policy healthy)")
        yield s
    finally:
        if s.left()["service"]:
            for service in ("router", "learner", "worker", "policy"):
                print(s.docker("service", "ps", "--no-trunc", s.service(service), check=False))
                print(s.docker("service", "logs", "--tail", "30", s.service(service), check=False))
        volumes = s.remove()["volume"]
        if volumes:
            s.docker("volume", "rm", *volumes, check=False)
        print("timings (s):", json.dumps(timings.marks))


def ok_http(url: str) -> bool:
    """Whether ``url`` answers 200."""
    try:
        return httpx.get(url, timeout=3).status_code == 200
    except httpx.HTTPError:
        return False
