"""Zenoh sessions and key expressions of the actor-learner.

One :class:`TransportConfig` describes a session: its mode (``router`` for the
embedded learner or a stand-alone router, ``client`` for workers and for a
learner behind ``zenohd``, ``peer``), where it listens and where it connects.
Multicast scouting is always off: sessions find each other only through the
endpoints given, so tests on a shared machine never cross-talk. Connect
endpoints are retried for ever with a capped back-off, which is what lets a
session survive a restarted router or learner by itself.

Security (:class:`Security`, off by default, for sessions on loopback): Zenoh's
own user/password authentication (``transport/auth/usrpwd``), TLS on ``tls/``
endpoints with a root CA (mutual when both sides hold a certificate), and, on
a router given a users file, access control with default deny
(:func:`access_control`): users named as learners may publish weights and
control and serve the weights query; users named as cells (robot cells) may
publish their cell episodes and read control, nothing else; every other user,
a worker, may publish only transitions and only read weights and control. A session that fails to
authenticate is never admitted; its ``open`` retries like any connect.

Keys (``<run>`` names one training run)::

    deictic/<run>/transitions/<worker-id>   worker -> learner, one message per episode
    deictic/<run>/weights                   learner -> workers, every K updates; also a queryable
    deictic/<run>/control                   learner -> workers: task, stage, epsilon, stop
    deictic/<run>/cell/<cell-id>            robot cell -> learner, one message per episode
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    import zenoh

Mode = Literal["router", "peer", "client"]
MODES: tuple[Mode, ...] = ("router", "peer", "client")
_ENDPOINT = re.compile(r"^(tcp|udp|quic|tls|unixsock-stream)/\S+$")
_RUN = re.compile(r"^[A-Za-z0-9_.-]+$")


@dataclass(frozen=True)
class Security:
    """Authentication, encryption and access control of one session (all off by default)."""

    user: str = ""
    """This session's user name for Zenoh's usrpwd authentication ('': none)."""
    password_file: Path | None = None
    """File whose first line is this session's password (needs ``user``)."""
    users_file: Path | None = None
    """Router: ``user:password`` lines it admits (Zenoh's dictionary file); also turns on
    access control, default deny."""
    learners: tuple[str, ...] = ("learner",)
    """Router: the users who may publish weights and control; every other user of
    ``users_file`` (and not a cell) is a worker."""
    cells: tuple[str, ...] = ("cell",)
    """Router: the users who are robot cells: they publish cell episodes only."""
    tls_ca: Path | None = None
    """Root CA that the other side's certificate must chain to (``tls/`` endpoints)."""
    tls_cert: Path | None = None
    """This session's certificate (PEM): a router's server certificate, or a client's
    for mutual TLS."""
    tls_key: Path | None = None
    """The private key of ``tls_cert`` (PEM)."""
    tls_mutual: bool = False
    """Mutual TLS: a router demands, and a client presents, a certificate of ``tls_ca``."""
    zenoh_config: Path | None = None
    """A Zenoh JSON5 config file read first; the settings above go on top of it."""

    def __post_init__(self) -> None:
        if (self.user == "") != (self.password_file is None):
            raise ValueError("--user and --password-file go together")
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("--tls-cert and --tls-key go together")
        if self.tls_mutual and (self.tls_ca is None or self.tls_cert is None):
            raise ValueError("mutual TLS needs --tls-ca, --tls-cert and --tls-key")
        for name in ("password_file", "users_file", "tls_ca", "tls_cert", "tls_key"):
            path = getattr(self, name)
            if path is not None and not Path(path).is_file():
                raise ValueError(f"no such file for {name}: {path}")
        if self.zenoh_config is not None and not Path(self.zenoh_config).is_file():
            raise ValueError(f"no such Zenoh config file: {self.zenoh_config}")

    @property
    def tls(self) -> bool:
        return self.tls_ca is not None or self.tls_cert is not None

    def password(self) -> str:
        assert self.password_file is not None
        lines = Path(self.password_file).read_text().splitlines()
        if not lines or not lines[0].strip():
            raise ValueError(f"empty password file: {self.password_file}")
        return lines[0].strip()

    def users(self) -> list[str]:
        """The user names of ``users_file``."""
        if self.users_file is None:
            return []
        lines = Path(self.users_file).read_text().splitlines()
        return [ln.split(":", 1)[0] for ln in lines if ":" in ln and ln.strip()]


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
    security: Security = field(default_factory=Security)
    """Authentication, TLS and access control (off: loopback-only runs)."""
    shared_memory: bool = False
    """Zenoh's shared-memory transport between processes on one host (applied over a
    ``zenoh_config`` file). Off by default: with it on, a router keeps about 19 MB
    for every client session that ever sent it a large message, and never gives it
    back, so a router whose workers restart grows without bound
    (benchmarks/router_memory.py, docs/notebook/benchmarks.md)."""

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> TransportConfig:
        """The config ``dataclasses.asdict`` gave (through JSON: lists, path strings)."""
        sec = dict(d.get("security") or {})
        for name in ("password_file", "users_file", "tls_ca", "tls_cert", "tls_key"):
            sec[name] = None if sec.get(name) is None else Path(sec[name])
        sec["zenoh_config"] = None if sec.get("zenoh_config") is None else Path(sec["zenoh_config"])
        for name in ("learners", "cells"):
            if name in sec:
                sec[name] = tuple(sec[name])
        fields = {k: v for k, v in d.items() if k != "security"}
        for name in ("listen", "connect"):
            fields[name] = tuple(fields.get(name, ()))
        return cls(**fields, security=Security(**sec))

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
    import zenoh  # here: a config (and the command line's flags) needs no Zenoh

    """The Zenoh configuration of ``cfg``: scouting off, endpoints retried for ever."""
    retry = {
        "period_init_ms": cfg.retry_init_ms,
        "period_max_ms": cfg.retry_max_ms,
        "period_increase_factor": 2,
    }
    sec = cfg.security
    conf = zenoh.Config() if sec.zenoh_config is None else zenoh.Config.from_file(sec.zenoh_config)
    conf.insert_json5("mode", json.dumps(cfg.mode))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("transport/shared_memory/enabled", json.dumps(cfg.shared_memory))
    if cfg.listen:
        conf.insert_json5("listen/endpoints", json.dumps(list(cfg.listen)))
        conf.insert_json5("listen/retry", json.dumps(retry))
    if cfg.connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(cfg.connect)))
        # -1: keep trying at start-up too, so a worker may start before its learner.
        conf.insert_json5("connect/timeout_ms", "-1")
        conf.insert_json5("connect/exit_on_failure", "false")
        conf.insert_json5("connect/retry", json.dumps(retry))
    _secure(conf, cfg)
    return conf


def _secure(conf: zenoh.Config, cfg: TransportConfig) -> None:
    sec = cfg.security
    usrpwd: dict[str, str] = {}
    if sec.user:
        usrpwd |= {"user": sec.user, "password": sec.password()}
    if sec.users_file is not None:
        usrpwd["dictionary_file"] = str(sec.users_file)
    if usrpwd:
        conf.insert_json5("transport/auth/usrpwd", json.dumps(usrpwd))
    if sec.tls:
        tls: dict[str, Any] = {}
        if sec.tls_ca is not None:
            tls["root_ca_certificate"] = str(sec.tls_ca)
        if sec.tls_cert is not None and sec.tls_key is not None:
            pem = {"certificate": str(sec.tls_cert), "private_key": str(sec.tls_key)}
            for side, endpoints in (("listen", cfg.listen), ("connect", cfg.connect)):
                if endpoints:
                    tls |= {f"{side}_{k}": v for k, v in pem.items()}
        tls["enable_mtls"] = sec.tls_mutual
        conf.insert_json5("transport/link/tls", json.dumps(tls))
    if sec.users_file is not None and cfg.mode == "router":
        learners = [u for u in sec.users() if u in sec.learners]
        cells = [u for u in sec.users() if u in sec.cells and u not in sec.learners]
        workers = [u for u in sec.users() if u not in learners and u not in cells]
        acl = access_control(learners, workers, cells)
        conf.insert_json5("access_control", json.dumps(acl))


def access_control(
    learners: list[str], workers: list[str], cells: list[str] | None = None
) -> dict[str, Any]:
    """Zenoh ``access_control`` for a router: default deny; learners publish weights and
    control and answer the weights query; workers publish transitions and read the rest;
    cells publish cell episodes and read control (for their acks), nothing else.

    Ingress is what a user's session may send the router; egress what the router may
    send it (declarations included, since a client only publishes where it was told a
    subscriber is).
    """
    k = {
        "transitions": "deictic/*/transitions/*",
        "weights": "deictic/*/weights",
        "control": "deictic/*/control",
        "cells": "deictic/*/cell/*",
    }
    rules = [
        _rule("learner-send", "ingress", ["put"], [k["weights"], k["control"]]),
        _rule("learner-serve", "ingress", ["declare_queryable", "reply"], [k["weights"]]),
        _rule("learner-listen", "ingress", ["declare_subscriber"], [k["transitions"], k["cells"]]),
        _rule("learner-receive", "egress", ["put"], [k["transitions"], k["cells"]]),
        _rule("learner-asked", "egress", ["query"], [k["weights"]]),
        # A learner that is a client of the router publishes only where it is told a
        # subscriber is: it must see the workers' subscriptions to weights and control.
        _rule("learner-heard", "egress", ["declare_subscriber"], [k["weights"], k["control"]]),
        _rule("worker-send", "ingress", ["put"], [k["transitions"]]),
        _rule("worker-listen", "ingress", ["declare_subscriber"], [k["weights"], k["control"]]),
        _rule("worker-ask", "ingress", ["query"], [k["weights"]]),
        _rule("worker-receive", "egress", ["put"], [k["weights"], k["control"]]),
        _rule("worker-answered", "egress", ["reply", "declare_queryable"], [k["weights"]]),
        _rule("worker-heard", "egress", ["declare_subscriber"], [k["transitions"]]),
        _rule("cell-send", "ingress", ["put"], [k["cells"]]),
        _rule("cell-listen", "ingress", ["declare_subscriber"], [k["control"]]),
        _rule("cell-receive", "egress", ["put"], [k["control"]]),
        _rule("cell-heard", "egress", ["declare_subscriber"], [k["cells"]]),
    ]
    subjects, policies = [], []
    for role, users in (("learner", learners), ("worker", workers), ("cell", cells or [])):
        if users:
            subjects.append({"id": f"{role}s", "usernames": users})
            ids = [r["id"] for r in rules if r["id"].startswith(f"{role}-")]
            policies.append({"id": f"{role}-policy", "rules": ids, "subjects": [f"{role}s"]})
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    }


def _rule(rid: str, flow: str, messages: list[str], keys: list[str]) -> dict[str, Any]:
    return {
        "id": rid,
        "messages": messages,
        "flows": [flow],
        "permission": "allow",
        "key_exprs": keys,
    }


def open_session(cfg: TransportConfig) -> zenoh.Session:
    import zenoh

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

    def cell(self, cell_id: str) -> str:
        """A robot cell's episodes (its own access-control role publishes here only)."""
        if not _RUN.match(cell_id):
            raise ValueError(f"cell id must match {_RUN.pattern}, got {cell_id!r}")
        return f"{self.prefix}/cell/{cell_id}"

    @property
    def all_cells(self) -> str:
        return f"{self.prefix}/cell/*"

    @property
    def weights(self) -> str:
        return f"{self.prefix}/weights"

    @property
    def control(self) -> str:
        return f"{self.prefix}/control"
