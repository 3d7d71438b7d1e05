"""The actor-learner commands: ``deictic learner``, ``deictic worker``, ``train --workers``.

``cli.main`` calls the ``add_*`` functions while building its parser (this
module imports nothing heavy at import time) and the ``cmd_*`` handlers for
its subcommands. A ``ValueError`` from the configs they build is bad usage:
:class:`cli.options.UsageError`, exit 2.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from functools import wraps
from pathlib import Path
from typing import TYPE_CHECKING, Any

from cli.options import (
    UsageError,
    add_config_flags,
    non_negative_int,
    positive_float,
    train_config,
)

if TYPE_CHECKING:
    from workers.config import TrainConfig

DEFAULT_LISTEN = "tcp/0.0.0.0:7447"


def usage_errors(cmd: Callable[..., int]) -> Callable[..., int]:
    """A handler whose ValueErrors (bad combinations of settings) are usage errors."""

    @wraps(cmd)
    def run(*args: Any) -> int:
        try:
            return cmd(*args)
        except ValueError as err:
            raise UsageError(str(err)) from err

    return run


def _add_cadence(p: argparse.ArgumentParser) -> None:
    p.add_argument("--run", default="default", help="run name: the <run> of deictic/<run>/...")
    add_learner_cadence(p)
    p.add_argument(
        "--spi",
        type=positive_float,
        help="samples per insert the rate limiter holds (default: the batch size)",
    )


def add_train_distributed_args(p: argparse.ArgumentParser) -> None:
    """``deictic train``'s options for the embedded actor-learner."""
    p.add_argument(
        "--workers",
        type=non_negative_int,
        default=0,
        help="actor processes around an embedded learner and Zenoh router (0: one process)",
    )
    p.add_argument("--port", type=non_negative_int, default=0, help="router port (0: a free one)")
    add_learner_cadence(p)


def add_learner_cadence(p: argparse.ArgumentParser) -> None:
    """The learner's flagged settings (K, M), derived from ``LearnerConfig``'s fields."""
    from workers.config import LearnerConfig

    add_config_flags(p, LearnerConfig)


def add_security(p: argparse.ArgumentParser, router: bool) -> None:
    """Zenoh authentication, TLS and access control (docs/distributed.md, "Security")."""
    g = p.add_argument_group("Zenoh security (see docs/distributed.md)")
    g.add_argument("--user", default="", help="user name for Zenoh user/password auth")
    g.add_argument("--password-file", type=Path, help="file holding that user's password")
    g.add_argument("--tls-ca", type=Path, help="root CA (PEM) for tls/ endpoints")
    g.add_argument("--tls-cert", type=Path, help="this side's certificate (PEM)")
    g.add_argument("--tls-key", type=Path, help="the private key of --tls-cert (PEM)")
    g.add_argument(
        "--tls-mutual", action="store_true", help="mutual TLS: certificates on both sides"
    )
    g.add_argument("--zenoh-config", type=Path, help="Zenoh JSON5 config read first")
    p.add_argument(
        "--shared-memory",
        action="store_true",
        help="Zenoh shared memory between processes on this host (off: a router keeps "
        "memory per client session with it; docs/distributed.md)",
    )
    if router:
        g.add_argument(
            "--users-file",
            type=Path,
            help="as the router: user:password lines to admit; turns on access control",
        )
        g.add_argument(
            "--learner-user",
            action="append",
            help="as the router: a user who may publish weights/control (default: learner)",
        )
        g.add_argument(
            "--cell-user",
            action="append",
            help="as the router: a robot cell's user, who may publish cell episodes and "
            "nothing else (default: cell; docs/flywheel.md)",
        )


def security_from(a: argparse.Namespace) -> Any:
    from shared.transport import Security

    learners = getattr(a, "learner_user", None)
    cells = getattr(a, "cell_user", None)
    return Security(
        user=a.user,
        password_file=a.password_file,
        users_file=getattr(a, "users_file", None),
        learners=tuple(learners) if learners else ("learner",),
        cells=tuple(cells) if cells else ("cell",),
        tls_ca=a.tls_ca,
        tls_cert=a.tls_cert,
        tls_key=a.tls_key,
        tls_mutual=a.tls_mutual,
        zenoh_config=a.zenoh_config,
    )


def warn_if_open(transport: Any) -> None:
    """Say so when a session listens beyond loopback without any security."""
    sec = transport.security
    exposed = [e for e in transport.listen if "127.0.0.1" not in e and "localhost" not in e]
    if exposed and not (sec.users_file or sec.tls or sec.zenoh_config):
        print(
            f"deictic: warning: listening on {', '.join(exposed)} without authentication or "
            "TLS: anyone who reaches it can publish weights and transitions "
            "(see --users-file, --tls-* in docs/distributed.md)",
            file=sys.stderr,
        )


def add_learner_args(p: argparse.ArgumentParser) -> None:
    """``deictic learner``'s own options (the training options come from ``deictic train``)."""
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--listen",
        action="append",
        help=f"be the router, listening here (repeatable; default {DEFAULT_LISTEN})",
    )
    where.add_argument(
        "--connect", action="append", help="be a client of a router (zenohd) here (repeatable)"
    )
    _add_cadence(p)
    p.add_argument("--no-tensorboard", action="store_true", help="skip TensorBoard scalars")
    p.add_argument("--publish-to", help="policy server URL to push each checkpoint to")
    p.add_argument("--publish-token-file", type=Path, help="file holding that server's token")
    from workers.config import FlywheelConfig

    add_config_flags(p, FlywheelConfig)  # --cell-fraction, --push-every-cells, --gate-*
    add_security(p, router=True)


def add_worker_args(p: argparse.ArgumentParser) -> None:
    """``deictic worker``'s options."""
    p.add_argument(
        "--connect",
        action="append",
        required=True,
        help="learner or router endpoint, e.g. tcp/HOST:7447 (repeatable)",
    )
    p.add_argument("--id", help="worker id (default <hostname>-<pid>)")
    from workers.config import ActorConfig

    add_config_flags(p, ActorConfig)  # --run, --seed, --device, --threads, --episodes, ...
    add_security(p, router=False)


def _rate(a: argparse.Namespace, cfg: TrainConfig) -> Any:
    from workers.rate_limit import RateLimitConfig

    if getattr(a, "spi", None) is None:
        return None
    d = cfg.dqn
    return RateLimitConfig(a.spi, max(d.learning_starts, d.batch_size), 200.0 * d.batch_size)


@usage_errors
def cmd_train_workers(a: argparse.Namespace, cfg: TrainConfig) -> int:
    """``deictic train --workers N``: learner, loopback router and N worker processes."""
    from shared.transport import TransportConfig
    from workers.config import LearnerConfig
    from workers.launch import LaunchConfig, launch

    lcfg = LearnerConfig(
        train=cfg,
        transport=TransportConfig(mode="router", listen=("tcp/127.0.0.1:0",)),
        run="embedded",
        publish_every=a.publish_every,
        checkpoint_every=a.checkpoint_every,
        tensorboard=True,
    )
    res = launch(LaunchConfig(lcfg, a.workers, a.port))
    print(json.dumps(res.summary()))
    return 130 if res.interrupted else 0  # as the one-process run


def _publisher(
    url: str | None, token_file: Path | None
) -> tuple[str, Callable[..., Any], str] | None:
    if url is None:
        if token_file is not None:
            raise ValueError("--publish-token-file needs --publish-to")
        return None
    token = ""
    if token_file is not None:
        if not token_file.is_file():
            raise ValueError(f"no such token file: {token_file}")
        token = token_file.read_text().strip()
    from shared.api_client import publish_checkpoint

    return url, publish_checkpoint, token


@usage_errors
def cmd_learner(a: argparse.Namespace) -> int:
    """``deictic learner``: the learner as a service for workers on other hosts."""
    cfg = train_config(a)
    from shared.transport import TransportConfig
    from workers.config import LearnerConfig
    from workers.learner import run_learner

    security = security_from(a)
    if a.connect:
        transport = TransportConfig(
            mode="client",
            connect=tuple(a.connect),
            security=security,
            shared_memory=a.shared_memory,
        )
    else:
        listen = tuple(a.listen or [DEFAULT_LISTEN])
        transport = TransportConfig(
            mode="router", listen=listen, security=security, shared_memory=a.shared_memory
        )
        warn_if_open(transport)
    from shared.settings import own_flags
    from workers.config import FlywheelConfig

    flywheel = FlywheelConfig(**{s.name: getattr(a, s.name) for s in own_flags(FlywheelConfig)})
    if flywheel.gate_episodes and a.publish_to is None:
        raise ValueError("--gate-episodes gates the pushes of --publish-to: give both")
    lcfg = LearnerConfig(
        train=cfg,
        transport=transport,
        run=a.run,
        publish_every=a.publish_every,
        checkpoint_every=a.checkpoint_every,
        rate=_rate(a, cfg),
        tensorboard=not a.no_tensorboard,
        publish=_publisher(a.publish_to, a.publish_token_file),
        flywheel=flywheel,
    )
    res = run_learner(lcfg)
    print(json.dumps(res.summary()))
    return 130 if res.interrupted else 0


@usage_errors
def cmd_worker(a: argparse.Namespace) -> int:
    """``deictic worker``: act for a learner until it says stop."""
    from shared.transport import Keys, TransportConfig
    from workers.actor import run_actor
    from workers.config import ActorConfig

    transport = TransportConfig(
        mode="client",
        connect=tuple(a.connect),
        security=security_from(a),
        shared_memory=a.shared_memory,
    )
    Keys(a.run)
    kwargs: dict[str, Any] = {} if a.id is None else {"worker_id": a.id}
    if a.id is not None:
        Keys(a.run).transitions(a.id)
    from shared.settings import own_flags

    flagged = {
        s.name: getattr(a, str(s.meta.flag).lstrip("-").replace("-", "_"))
        for s in own_flags(ActorConfig)
    }
    cfg = ActorConfig(transport, **flagged, **kwargs)
    episodes = run_actor(cfg)
    print(json.dumps({"worker": cfg.worker_id, "episodes": episodes}))
    return 0
