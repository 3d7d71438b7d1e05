"""The compose stack for real: router, learner, three workers and the policy server.

Runs only in CI (``CI=true``) or when asked (``DEICTIC_LIVE_COMPOSE=1 make test``),
since it changes the machine; ``DEICTIC_LIVE_COMPOSE=0`` turns it off even in CI. It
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

import os
import signal
from collections.abc import Iterator

import httpx
import pytest
from compose_harness import (
    EngineUnavailable,
    Poller,
    Stack,
    Timings,
    compose_file,
    compose_stack,
    docker_engine,
    run,
    short_learner,
    wait_for,
    workers_heard,
)
from conftest import live_only

pytestmark = [
    pytest.mark.slow,
    live_only(
        "DEICTIC_LIVE_COMPOSE",
        "compose",
        "installs docker.io and docker-compose with apt-get, starts dockerd",
    ),
    pytest.mark.timeout(900),
]
WORKERS = 3


@pytest.fixture(scope="module")
def engine(tmp_path_factory: pytest.TempPathFactory) -> Iterator[tuple[list[str], Timings]]:
    """A docker engine and compose CLI (installed and started when missing), or skip."""
    try:
        with docker_engine(tmp_path_factory.mktemp("dockerd")) as got:
            yield got
    except EngineUnavailable as why:
        pytest.skip(str(why))


@pytest.fixture(scope="module")
def stack(
    engine: tuple[list[str], Timings], tmp_path_factory: pytest.TempPathFactory
) -> Iterator[Stack]:
    cli, timings = engine
    learner = {"learner": {"command": short_learner(compose_file())}}
    with compose_stack(cli, timings, tmp_path_factory.mktemp("compose"), WORKERS, learner) as s:
        yield s


@pytest.fixture(scope="module")
def poller(stack: Stack) -> Iterator[Poller]:
    p = Poller(stack)
    yield p
    p.stop()


def test_the_learner_accepts_episodes_from_three_workers(stack: Stack, poller: Poller) -> None:
    hosts, c, accepted, csv = workers_heard(stack)
    assert len(hosts) == WORKERS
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
