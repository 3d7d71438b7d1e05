"""Several hosts: a learner and two workers in their own network namespaces, over TCP.

The learner host (10.77.0.1) is joined to each worker host by its own veth pair.
Cutting worker A's link (``ip link set down``) must not stop worker B from
delivering; bringing it back up, worker A's Zenoh session reconnects by itself
and delivers again. Needs root and iproute2; namespaces are removed afterwards.

It changes the host's network configuration while it runs (namespaces under
/run/netns, veth pairs made in the host's namespace), and a killed run leaves them
behind, so it runs only in CI (``CI=true``) or when asked (``DEICTIC_LIVE_NETNS=1``).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import live_only

DEICTIC = str(Path(sys.executable).parent / "deictic")
PORT = 7447
RUN = "netns"

pytestmark = [
    pytest.mark.slow,
    live_only(
        "DEICTIC_LIVE_NETNS",
        "network-namespace",
        "as root; adds network namespaces and veth pairs, removed afterwards",
    ),
    pytest.mark.skipif(
        os.geteuid() != 0 or shutil.which("ip") is None,
        reason="network namespaces need root and iproute2 (ip)",
    ),
]


def ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True, timeout=10)


@pytest.fixture
def hosts() -> Iterator[dict[str, str]]:
    """Namespaces: learner host L, worker hosts A and B (name -> namespace)."""
    tag = uuid.uuid4().hex[:6]
    ns = {h: f"dx{tag}{h}" for h in ("l", "a", "b")}
    try:
        for n in ns.values():
            ip("netns", "add", n)
            ip("-n", n, "link", "set", "lo", "up")
        for i, w in enumerate(("a", "b"), start=1):
            left, right = f"vl{tag}{w}", f"vw{tag}{w}"
            ip("link", "add", left, "type", "veth", "peer", "name", right)
            ip("link", "set", left, "netns", ns["l"])
            ip("link", "set", right, "netns", ns[w])
            ip("-n", ns["l"], "addr", "add", f"10.77.{i}.1/24", "dev", left)
            ip("-n", ns[w], "addr", "add", f"10.77.{i}.2/24", "dev", right)
            ip("-n", ns["l"], "link", "set", left, "up")
            ip("-n", ns[w], "link", "set", right, "up")
        yield ns
    except subprocess.CalledProcessError as e:
        pytest.skip(f"cannot build network namespaces here: {e.stderr.decode().strip()}")
    finally:
        for n in ns.values():
            subprocess.run(["ip", "netns", "del", n], capture_output=True, timeout=10)


@pytest.mark.timeout(150)
def test_cut_link_other_worker_delivers_then_cut_one_reconnects(
    hosts: dict[str, str], tmp_path: Path
) -> None:
    out = tmp_path / "run"
    env = {**os.environ, "PYTHONUNBUFFERED": "1"}
    learner = [
        "ip", "netns", "exec", hosts["l"], DEICTIC, "learner",
        "--listen", f"tcp/0.0.0.0:{PORT}", "--run", RUN, "--task", "grid-disk-3",
        "--episodes", "1000000", "--eval-every", "0", "--no-progress", "--no-tensorboard",
        "--out", str(out),
    ]  # fmt: skip
    procs = [
        subprocess.Popen(learner, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT, env=env)
    ]
    watcher = tmp_path / "watch.log"
    try:
        for i, w in enumerate(("a", "b"), start=1):
            cmd = [
                "ip", "netns", "exec", hosts[w], DEICTIC, "worker",
                "--connect", f"tcp/10.77.{i}.1:{PORT}", "--run", RUN, "--id", f"w{w}",
            ]  # fmt: skip
            procs.append(subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT))
        # The watcher lives on the learner host and counts episodes per worker.
        watch = [
            "ip", "netns", "exec", hosts["l"], sys.executable, "-c", WATCH,
            f"tcp/127.0.0.1:{PORT}", str(watcher),
        ]  # fmt: skip
        procs.append(subprocess.Popen(watch, stderr=subprocess.STDOUT, stdout=subprocess.DEVNULL))

        def counts() -> dict[str, int]:
            if not watcher.is_file():
                return {}
            lines = watcher.read_text().splitlines()
            return {w: sum(1 for x in lines if x == w) for w in ("wa", "wb")}

        def wait_more(worker: str, than: int, timeout: float) -> bool:
            deadline = time.monotonic() + timeout
            while time.monotonic() < deadline:
                if counts().get(worker, 0) > than:
                    return True
                time.sleep(0.1)
            return False

        assert wait_more("wa", 2, 60) and wait_more("wb", 2, 30), counts()
        ip("-n", hosts["l"], "link", "set", next(_links(hosts, "a")), "down")
        time.sleep(1.0)
        cut = counts()
        assert wait_more("wb", cut["wb"] + 5, 20), "worker B stopped delivering"
        assert counts()["wa"] <= cut["wa"] + 1  # at most one already in flight
        ip("-n", hosts["l"], "link", "set", next(_links(hosts, "a")), "up")
        assert wait_more("wa", counts()["wa"] + 2, 40), "worker A did not reconnect"
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)


def _links(hosts: dict[str, str], worker: str) -> Iterator[str]:
    tag = hosts["l"][2:-1]
    yield f"vl{tag}{worker}"


WATCH = """
import sys
from shared.transport import Keys, TransportConfig, open_session
from shared.wire import decode_transitions
out = open(sys.argv[2], "a", buffering=1)
s = open_session(TransportConfig(connect=(sys.argv[1],)))
def seen(sample):
    out.write(decode_transitions(sample.payload.to_bytes()).meta.worker_id + "\\n")
sub = s.declare_subscriber(Keys("netns").all_transitions, seen)
import time
while True:
    time.sleep(1)
"""
