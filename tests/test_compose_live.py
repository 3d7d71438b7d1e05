"""The compose stack for real: router, learner, three workers and the policy server.

Runs in every ``make test`` (CI's command) unless ``DEICTIC_LIVE_COMPOSE=0``; it
takes minutes, and root for what it installs and starts. It installs
Debian's ``docker.io`` and ``docker-compose`` when they are missing, starts a
``dockerd`` when none answers (and stops only that one), builds the image from the
local wheelhouse (``scripts/wheelhouse.sh``) on ``python:3.11-slim`` or, where no
registry answers, on ``scripts/base-image.sh``'s base, and runs the stack with our
router (``compose/router-local.yml``) and a short block-align stage-1 run of the
learner. Where no engine can be had, every test is skipped with the reason.

The learner's state is read from its control messages (updates, weights version,
the workers it has heard from), taken by a probe run inside a worker container
with that worker's own credentials.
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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import yaml

from shared.api import act_request
from shared.net import free_port

ROOT = Path(__file__).resolve().parents[1]
LIVE = os.environ.get("DEICTIC_LIVE_COMPOSE", "1") != "0"
pytestmark = [
    pytest.mark.skipif(not LIVE, reason="live compose test: DEICTIC_LIVE_COMPOSE=0 turns it off"),
    pytest.mark.timeout(900),
]
TAG = "live"
IMAGE = f"deictic:{TAG}"
LOCAL_BASE = "deictic-base:bookworm"
WORKERS = 3
OUT = "/checkpoints/block-align"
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
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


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


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[list[str], Timings]]:
    """A docker engine and compose CLI, installed and started when missing."""
    timings = Timings()
    if compose_cli() is None or shutil.which("docker") is None:
        if os.geteuid() != 0 or shutil.which("apt-get") is None:
            pytest.skip("no docker/compose, and no root apt-get to install them")
        apt = ["env", "DEBIAN_FRONTEND=noninteractive", "nice", "apt-get"]
        if not ok([*apt, "update", "-q"], 300) or not ok(
            [*apt, "install", "-y", "-q", "docker.io", "docker-compose"], 600
        ):
            pytest.skip("apt-get could not install docker.io and docker-compose")
    cli = compose_cli()
    if cli is None:
        pytest.skip("no compose CLI after installing docker-compose")
    timings.mark("engine install")
    daemon = None
    if not ok(["docker", "info"]):
        if os.geteuid() != 0 or shutil.which("dockerd") is None:
            pytest.skip("no docker engine answers, and none can be started here (needs root)")
        log = (tmp_path_factory.mktemp("dockerd") / "dockerd.log").open("w")
        daemon = subprocess.Popen(
            ["nice", "dockerd", "--storage-driver=vfs", "--iptables=false", "--bridge=none"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        deadline = time.monotonic() + 60
        while not ok(["docker", "info"]):
            if daemon.poll() is not None or time.monotonic() > deadline:
                daemon.kill()
                pytest.skip(f"dockerd did not start (see {log.name})")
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
class Stack:
    """One compose project of the test and the ways to look into it."""

    cli: list[str]
    files: list[Path]
    project: str
    env: dict[str, str]
    port: int
    timings: Timings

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


def short_learner(base: dict[str, Any]) -> list[str]:
    """compose's learner command, on block-align's first stage with frequent checkpoints."""
    cmd = list(base["services"]["learner"]["command"])
    cmd[cmd.index("--checkpoint-every") + 1] = "30"
    assert cmd[cmd.index("--out") + 1] == OUT
    extra = ["--no-curriculum", "--stage", "1", "--episodes", "100000"]
    # No evaluations; the one a stopped learner runs before its last checkpoint is short.
    extra += ["--eval-every", "0", "--eval-episodes", "1"]
    return [*cmd, *extra, "--publish-every", "10", "--no-tensorboard"]


@pytest.fixture(scope="module")
def stack(
    engine: tuple[list[str], Timings], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    cli, timings = engine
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
    d = tmp_path_factory.mktemp("compose")
    files = secrets(d)
    main = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    live = {
        "services": {"learner": {"command": short_learner(main)}},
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
        s.compose("up", "-d", "--no-build", "--scale", f"worker={WORKERS}", timeout=600)
        wait_for("a healthy policy server", lambda: s.healthy("policy"), 420, 3)
        timings.mark("stack up (policy healthy)")
        yield s
    finally:
        if s.compose("ps", "-q", check=False).strip():
            print(s.compose("logs", "--tail", "30", check=False))
        s.compose("down", "-v", "--remove-orphans", timeout=300, check=False)
        print("timings (s):", json.dumps(timings.marks))


class Poller:
    """POST /v1/act every 0.2 s in a thread; counts failures and the versions seen."""

    def __init__(self, stack: Stack) -> None:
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


@pytest.fixture(scope="module")
def poller(stack: Stack) -> Iterator[Poller]:
    p = Poller(stack)
    yield p
    p.stop()


def test_the_learner_accepts_episodes_from_three_workers(stack: Stack, poller: Poller) -> None:
    hosts = {stack.inspect(c)["Config"]["Hostname"] for c in stack.containers("worker")}
    assert len(hosts) == WORKERS

    def heard() -> dict[str, Any] | None:
        c = stack.control()
        ids = {w.rsplit("-", 1)[0] for w in c.get("acks", {})}
        return c if hosts <= ids and c.get("updates", 0) > 0 else None

    c = wait_for("episodes from all three workers", heard, 300, 3)
    csv = run(["docker", "exec", stack.containers("learner")[0], "cat", f"{OUT}/learner.csv"])
    rows = [ln.split(",") for ln in csv.strip().splitlines()]
    accepted = int(rows[-1][rows[0].index("accepted")])
    assert accepted > 0, csv[-500:]
    stack.timings.mark(f"3 workers heard (updates {c['updates']}, accepted {accepted})")


def test_a_killed_worker_is_restarted_and_updates_go_on(stack: Stack, poller: Poller) -> None:
    victim = stack.containers("worker")[0]
    state = stack.inspect(victim)
    host, restarts = state["Config"]["Hostname"], state["RestartCount"]
    before = stack.control()
    os.kill(state["State"]["Pid"], signal.SIGKILL)
    wait_for(
        "compose to restart the killed worker",
        lambda: (
            stack.inspect(victim)["RestartCount"] > restarts
            and stack.inspect(victim)["State"]["Running"]
        ),
        120,
    )

    def rejoined() -> bool:
        c = stack.control()
        acks = {w.rsplit("-", 1)[0]: v for w, v in c.get("acks", {}).items()}
        old = {w.rsplit("-", 1)[0]: v for w, v in before["acks"].items()}
        newer = host in acks and acks[host][0] != old[host][0]  # a new incarnation
        return newer and c["updates"] > before["updates"]

    wait_for("the restarted worker's episodes and more updates", rejoined, 300, 3)
    stack.timings.mark("worker SIGKILL, restart, rejoin")


def test_a_restarted_learner_resumes_from_its_checkpoint(stack: Stack, poller: Poller) -> None:
    before = stack.control()["updates"]
    stack.compose("restart", "learner", timeout=180)
    after = wait_for("the restarted learner's control", lambda: stack.control(), 240, 3)
    logs = stack.compose("logs", "learner", check=False)
    assert after["updates"] >= before, (before, after, logs[-2000:])
    wait_for(
        "updates past the restart",
        lambda: stack.control().get("updates", 0) > after["updates"],
        300,
        3,
    )
    stack.timings.mark(f"learner restart (updates {before} -> {after['updates']}, going on)")


def test_the_act_poller_saw_the_version_change_with_no_failures(
    stack: Stack, poller: Poller
) -> None:
    wait_for("a second policy version at /v1/act", lambda: len(set(poller.versions)) >= 2, 300)
    poller.stop()
    assert poller.failures == [], poller.failures[:5]
    stack.timings.mark(f"act poller ({len(poller.versions)} requests, all 200)")


def test_a_restarted_policy_server_serves_the_newest_pushed_version(stack: Stack) -> None:
    # The learner pushes every few seconds: stop it (its last checkpoint is pushed too),
    # so that "the newest pushed version" holds still.
    stack.compose("stop", "learner", timeout=180)
    before = httpx.get(stack.url("/v1/policy"), timeout=10).json()
    stack.compose("restart", "policy", timeout=180)
    wait_for("a healthy policy server again", lambda: stack.healthy("policy"), 240, 3)
    after = httpx.get(stack.url("/v1/policy"), timeout=10).json()
    assert after["version"] == before["version"] == after["history"][-1]
    # From the store, with its history: a start from the checkpoint alone has one version.
    assert after["history"] == before["history"] and len(after["history"]) > 1
    stack.timings.mark("policy restart")


def test_down_leaves_no_container_network_or_volume(stack: Stack) -> None:
    stack.compose("down", "-v", "--remove-orphans", timeout=300)
    label = f"label=com.docker.compose.project={stack.project}"
    for kind in ("container", "network", "volume"):
        listed = run(
            [
                "docker",
                kind,
                "ls",
                "-q",
                "--filter",
                label,
                *(["-a"] if kind == "container" else []),
            ]
        )
        assert listed.strip() == "", f"{kind}s left: {listed}"
    stack.timings.mark("down -v")
