"""Zenoh sessions and key expressions of the actor-learner.

One :class:`TransportConfig` describes a session: its mode (``router`` for the
embedded learner or a stand-alone router, ``client`` for workers and for a
learner behind ``zenohd``, ``peer``), where it listens and where it connects.
Multicast scouting is always off: sessions find each other only through the
endpoints given, so tests on a shared machine never cross-talk. Connect
endpoints are retried for ever with a capped back-off, which is what lets a
session survive a restarted router or learner by itself.

Keys (``<run>`` names one training run)::

    deictic/<run>/transitions/<worker-id>   worker -> learner, one message per episode
    deictic/<run>/weights                   learner -> workers, every K updates; also a queryable
    deictic/<run>/control                   learner -> workers: task, stage, epsilon, stop
"""

from __future__ import annotations

import json
import re
from dataclasses import dataclass
from typing import Literal

import zenoh

Mode = Literal["router", "peer", "client"]
MODES: tuple[Mode, ...] = ("router", "peer", "client")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream)/\S+$")
_RUN = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class TransportConfig:
    """One Zenoh session of the actor-learner."""

    mode: Mode = "client"
    """'router', 'peer' or 'client'."""
    listen: tuple[str, ...] = ()
    """Endpoints to listen on, e.g. ``tcp/0.0.0.0:7447``."""
    connect: tuple[str, ...] = ()
    """Endpoints to connect to (retried for ever), e.g. ``tcp/learner:7447``."""
    retry_init_ms: int = 100
    """First reconnect delay."""
    retry_max_ms: int = 1000
    """Longest reconnect delay: a lost router is found again within about this long."""

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {self.mode!r}")
        for e in (*self.listen, *self.connect):
            if not _ENDPOINT.match(e):
                raise ValueError(f"not a Zenoh endpoint: {e!r} (expected e.g. tcp/HOST:7447)")
        if self.mode == "client" and not self.connect:
            raise ValueError("a client session needs at least one connect endpoint")
        if not self.listen and not self.connect:
            raise ValueError("a session needs a listen or a connect endpoint")


def zenoh_config(cfg: TransportConfig) -> zenoh.Config:
    """The Zenoh configuration of ``cfg``: scouting off, endpoints retried for ever."""
    retry = {
        "period_init_ms": cfg.retry_init_ms,
        "period_max_ms": cfg.retry_max_ms,
        "period_increase_factor": 2,
    }
    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        conf.insert_json5("listen/retry", json.dumps(retry))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        # -1: keep trying at start-up too, so a worker may start before its learner.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/retry", json.dumps(retry))
    return conf


def open_session(cfg: TransportConfig) -> zenoh.Session:
    """Open a Zenoh session for ``cfg``."""
    return zenoh.open(zenoh_config(cfg))


@dataclass(frozen=True)
class Keys:
    """The key expressions of one run."""

    run: str

    def __post_init__(self) -> None:
        if not _RUN.match(self.run):
            raise ValueError(f"run name must match {_RUN.pattern}, got {self.run!r}")

    @property
    def prefix(self) -> str:
        return f"deictic/{self.run}"

    def transitions(self, worker_id: str) -> str:
        if not _RUN.match(worker_id):
            raise ValueError(f"worker id must match {_RUN.pattern}, got {worker_id!r}")
        return f"{self.prefix}/transitions/{worker_id}"

    @property
    def all_transitions(self) -> str:
        return f"{self.prefix}/transitions/*"

    @property
    def weights(self) -> str:
        return f"{self.prefix}/weights"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"
