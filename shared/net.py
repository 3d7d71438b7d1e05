"""Small networking helpers the services, tests and benchmarks share."""

from __future__ import annotations

import socket
import subprocess
import time
from collections.abc import Callable
from typing import Any, TypeVar

T = TypeVar("T")


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port on ``host`` that nothing listens on right now (the OS picks it)."""
    with socket.socket() as s:
        s.bind((host, 0))
        return int(s.getsockname()[1])


def wait_for(what: str, cond: Callable[[], T], timeout: float = 30.0, every: float = 0.05) -> T:
    """Call ``cond`` every ``every`` seconds until it returns something true, and return
    that; TimeoutError naming ``what`` once ``timeout`` seconds have passed."""
    deadline = time.monotonic() + timeout
    while True:
        value = cond()
        if value:
            return value
        if time.monotonic() > deadline:
            raise TimeoutError(f"timed out after {timeout:.0f} s waiting for {what}")
        time.sleep(every)


def wait_ready(url: str, proc: subprocess.Popen[Any], timeout: float = 60.0) -> None:
    """Poll ``url``/readyz until a server process answers 200; RuntimeError if it exits
    or ``timeout`` seconds pass first."""
    import httpx

    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(f"{url}/readyz", timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        if proc.poll() is not None:
            raise RuntimeError(f"the server at {url} exited with code {proc.returncode}")
        if time.monotonic() > deadline:
            raise RuntimeError(f"the server at {url} was not ready within {timeout:.0f} s")
        time.sleep(0.2)
