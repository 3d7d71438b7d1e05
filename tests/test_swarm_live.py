"""docker-compose.yml as a swarm stack for real, on a single-node swarm: router,
learner, policy server and workers scaled to three with ``docker service scale``.

Runs only in CI (``CI=true``) or when asked (``DEICTIC_LIVE_SWARM=1 make test``), since
it changes the machine; ``DEICTIC_LIVE_SWARM=0`` turns it off even in CI. It takes
minutes, and root. Like tests/test_compose_live.py, whose engine, image, secrets,
learner and probes it shares (tests/compose_harness.py), it installs Debian's
``docker.io`` when missing and starts a ``dockerd`` when none answers; it then makes
that engine a single-node swarm (``docker swarm init``) with every role's node label,
deploys the same files compose runs (``docker stack deploy -c docker-compose.yml -c
compose/router-local.yml -c <the test's learner and secrets>``), and leaves the swarm
after, failed or not. Where no engine can be had, every test is skipped with the
reason.

The policy server is reached on this host's port (its ``mode: host`` publication), the
learner's state through its control messages, read by a probe inside a worker.
"""

from __future__ import annotations

import json
import os
import signal
from collections.abc import Iterator
from typing import Any

import pytest
from compose_harness import (
    ROLES,
    EngineUnavailable,
    Poller,
    SwarmStack,
    compose_file,
    docker_engine,
    short_learner,
    swarm_mode,
    swarm_stack,
    wait_for,
    workers_heard,
)
from conftest import live_only

pytestmark = [
    pytest.mark.slow,
    live_only(
        "DEICTIC_LIVE_SWARM",
        "swarm",
        "installs docker.io and docker-compose with apt-get, starts dockerd, "
        "makes it a single-node swarm",
    ),
    pytest.mark.timeout(1200),
]
WORKERS = 3


@pytest.fixture(scope="module")
def stack(tmp_path_factory: pytest.TempPathFactory) -> Iterator[SwarmStack]:
    """The stack on a single-node swarm with three workers, or skip where no engine."""
    learner = {"learner": {"command": short_learner(compose_file())}}
    d = tmp_path_factory.mktemp("swarm")
    try:
        with (
            docker_engine(d) as (_, timings),
            swarm_mode(timings),
            swarm_stack(timings, d, WORKERS, learner) as s,
        ):
            yield s
    except EngineUnavailable as why:
        pytest.skip(str(why))


@pytest.fixture(scope="module")
def poller(stack: SwarmStack) -> Iterator[Poller]:
    p = Poller(stack)
    yield p
    p.stop()


def spec(stack: SwarmStack, service: str) -> dict[str, Any]:
    data: list[dict[str, Any]] = json.loads(
        stack.docker("service", "inspect", stack.service(service))
    )
    return data[0]["Spec"]


def test_services_are_placed_by_their_constraints_with_swarm_secrets(
    stack: SwarmStack, poller: Poller
) -> None:
    for role in ROLES:
        s = spec(stack, role)
        constraints = s["TaskTemplate"]["Placement"]["Constraints"]
        assert constraints == [f"node.labels.deictic.{role} == true"], constraints
        assert s["Mode"]["Replicated"]["Replicas"] == 1
    for service in ("router", "policy"):
        # Service DNS names the task (no virtual IP): the Zenoh sessions and the
        # learner's pushes reach it without IPVS.
        assert spec(stack, service)["EndpointSpec"]["Mode"] == "dnsrr"
    worker = spec(stack, "worker")
    assert worker["Mode"]["Replicated"]["Replicas"] == WORKERS  # docker service scale
    assert worker["TaskTemplate"]["RestartPolicy"]["Condition"] == "any"
    names = set(compose_file()["secrets"])
    made = stack.docker("secret", "ls", "--format", "{{.Name}}").split()
    assert {f"{stack.name}_{n}" for n in names} <= set(made), made
    mounted = {
        r["File"]["Name"]: r["SecretName"]
        for r in spec(stack, "learner")["TaskTemplate"]["ContainerSpec"]["Secrets"]
    }
    assert mounted["management_token"] == f"{stack.name}_management_token"
    stack.timings.mark("placement and secrets")


def test_the_learner_accepts_episodes_from_three_workers(stack: SwarmStack, poller: Poller) -> None:
    wait_for("three running worker tasks", lambda: len(stack.containers("worker")) == WORKERS, 300)
    hosts, c, accepted, csv = workers_heard(stack)
    assert len(hosts) == WORKERS
    assert accepted > 0, csv[-500:]
    stack.timings.mark(f"3 workers heard (updates {c['updates']}, accepted {accepted})")


def test_a_killed_workers_task_is_rescheduled_and_rejoins(
    stack: SwarmStack, poller: Poller
) -> None:
    victim = stack.containers("worker")[0]
    state = stack.inspect(victim)
    task = state["Config"]["Labels"]["com.docker.swarm.task.id"]
    before = stack.control()
    os.kill(state["State"]["Pid"], signal.SIGKILL)

    def replaced() -> set[str] | None:
        running = set(stack.containers("worker"))
        return running if len(running) == WORKERS and victim not in running else None

    running = wait_for("swarm to replace the killed worker's task", replaced, 180)
    tasks = {t["ID"]: t for t in stack.tasks("worker")}
    assert tasks[task]["Status"]["State"] == "failed", tasks[task]["Status"]
    slot = tasks[task]["Slot"]
    # The same slot, a new task: swarm rescheduled it rather than restarting the container.
    now = [t for t in tasks.values() if t["Slot"] == slot and t["Status"]["State"] == "running"]
    assert len(now) == 1 and now[0]["ID"] != task, [t["Status"] for t in now]
    hosts = {stack.inspect(c)["Config"]["Hostname"] for c in running}
    new = hosts - {w.rsplit("-", 1)[0] for w in before["acks"]}
    assert len(new) == 1, (hosts, before["acks"])

    def rejoined() -> bool:
        c = stack.control()
        ids = {w.rsplit("-", 1)[0] for w in c.get("acks", {})}
        return new <= ids and c["updates"] > before["updates"]

    wait_for("the new task's episodes and more updates", rejoined, 300, 3)
    stack.timings.mark("worker SIGKILL, task rescheduled, rejoined")


def test_the_act_poller_saw_the_version_change_with_no_failures(
    stack: SwarmStack, poller: Poller
) -> None:
    wait_for("a second policy version at /v1/act", lambda: len(set(poller.versions)) >= 2, 300)
    poller.stop()
    assert poller.failures == [], poller.failures[:5]
    stack.timings.mark(f"act poller ({len(poller.versions)} requests, all 200)")


def test_stack_rm_leaves_no_service_container_network_or_secret(stack: SwarmStack) -> None:
    left = stack.remove()
    for kind in ("service", "container", "network", "secret", "config"):
        assert left[kind] == [], f"{kind}s left: {left[kind]}"
    # docker stack rm keeps the named volumes (the learner's run, the pushed versions):
    # they go only when asked.
    assert len(left["volume"]) == 2, left["volume"]
    stack.docker("volume", "rm", *left["volume"])
    assert stack.left()["volume"] == []
    stack.timings.mark("stack rm")
