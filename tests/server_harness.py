"""Helpers for the policy-server tests: tiny random checkpoints, a real uvicorn thread
and ``deictic serve`` as its own process.

``benchmarks/server_latency.py`` serves checkpoints from :func:`make_checkpoint` too.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

import torch
import uvicorn
from fastapi import FastAPI

from server.app import create_app
from server.settings import ServerSettings
from shared.heightmap import HeightmapContract, centred_origin
from shared.lattice import Lattice
from shared.learning.checkpoint import CheckpointMeta, save_checkpoint
from shared.learning.configs import ConvConfig
from shared.learning.networks import covering_size
from shared.learning.spec import ModelSpec
from shared.net import free_port, wait_ready

DEICTIC = str(Path(sys.executable).with_name("deictic"))
TOKEN = "test-management-token"
STATE_KEY = "test-state-key-0123456789abcdef"
PS = 0.005


def make_checkpoint(
    path: Path,
    *,
    k: int = 1,
    side: int = 100,
    positions: int = 5,
    orientations: int = 2,
    valid: bool = True,
    seed: int = 0,
    algo: str = "deictic",
    stage: int = 1,
    cell_search: bool = False,
    pixel_size: float = PS,
) -> Path:
    """A random-weight checkpoint on a block-align-like rotated lattice (stage 1 by default).

    ``positions`` x ``positions`` spread over the image less 4 cm a side, on whole pixels.
    """
    torch.manual_seed(seed)
    shape = (side, side)
    image = HeightmapContract(shape, pixel_size, centred_origin(shape, pixel_size))
    span = side * pixel_size - 0.08
    step = max(1, round(span / max(positions - 1, 1) / pixel_size)) * pixel_size
    lattice = Lattice.rotated_grid(positions, positions, step, orientations)
    cfg = ConvConfig(valid=valid)
    crop = covering_size(24, cfg)  # valid convolutions see 26 px whole, 24 px not
    spec = ModelSpec(algo, lattice, image, crop, k, cfg, cell_search=cell_search)
    model = spec.build()
    meta = CheckpointMeta(
        spec=spec,
        task="block-align",
        step=0,
        episodes=0,
        task_options={"stage": stage, "rotated_lattice": True, "crop_size": crop},
    )
    save_checkpoint(path, model, meta)
    return path


@contextmanager
def serve(checkpoint: Path | None, **overrides: object) -> Iterator[str]:
    """A real uvicorn server on a free loopback port in a thread; yields its base URL."""
    with serve_app(lambda port: create_app(settings(checkpoint, port, **overrides))) as url:
        yield url


def settings(checkpoint: Path | None, port: int = 0, **overrides: object) -> ServerSettings:
    """The test servers' settings: tokens, one torch thread, ``overrides``."""
    options: dict[str, object] = {
        "management_token": TOKEN,
        "state_key": STATE_KEY,
        "torch_threads": 1,
        **overrides,
    }
    return ServerSettings(checkpoint=checkpoint, port=port, **options)  # type: ignore[arg-type]


@contextmanager
def serve_process(
    checkpoint: Path,
    *args: str,
    env: dict[str, str] | None = None,
    stop: signal.Signals = signal.SIGTERM,
) -> Iterator[tuple[str, subprocess.Popen[bytes]]]:
    """``deictic serve --checkpoint C --threads 1`` and ``args`` as its own process on a
    free loopback port (``env`` added to this one's), output discarded; its base URL
    and process once ready. ``stop`` is sent at the end."""
    port = free_port()
    cmd = [DEICTIC, "serve", "--checkpoint", str(checkpoint), "--port", str(port)]
    proc = subprocess.Popen(
        [*cmd, "--threads", "1", *args],
        env={**os.environ, **(env or {})},
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    url = f"http://127.0.0.1:{port}"
    try:
        wait_ready(url, proc, 60)
        yield url, proc
    finally:
        proc.send_signal(stop)
        proc.wait(timeout=20)


@contextmanager
def serve_app(make: Callable[[int], FastAPI]) -> Iterator[str]:
    """Serve ``make(port)`` with uvicorn on a free loopback port in a thread; its base URL."""
    port = free_port()
    config = uvicorn.Config(
        make(port), host="127.0.0.1", port=port, log_level="warning", access_log=False
    )
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 60
    while not server.started:
        if not thread.is_alive() or time.monotonic() > deadline:
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=10)
