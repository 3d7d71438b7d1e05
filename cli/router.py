"""``deictic router``: a stand-alone Zenoh router with the project's transport settings.

For hosts and tests that cannot pull the official ``eclipse/zenoh`` image
(``compose/router-local.yml`` swaps it in, docs/deploy.md). It is a Zenoh session
in router mode (:class:`shared.transport.TransportConfig`): scouting off,
endpoints retried for ever, and the same security flags as ``deictic learner``:
``--zenoh-config`` reads zenohd's JSON5 (compose/zenoh-router.json5: TLS,
usrpwd, access control) and the flags go on top; ``--users-file`` alone builds
the access control of :func:`shared.transport.access_control`. It routes until
SIGTERM or SIGINT.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading
from types import FrameType
from typing import Any

from cli.distributed import DEFAULT_LISTEN, add_security, security_from, usage_errors, warn_if_open


def add_router_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``router`` to the ``deictic`` subparsers."""
    r: argparse.ArgumentParser = sub.add_parser(
        "router", help="a Zenoh router for learners and workers (instead of zenohd)"
    )
    r.add_argument(
        "--listen",
        action="append",
        help=f"endpoint to listen on (repeatable; default {DEFAULT_LISTEN})",
    )
    r.add_argument(
        "--connect", action="append", default=[], help="another router to join (repeatable)"
    )
    add_security(r, router=True)
    return r


@usage_errors
def cmd_router(a: argparse.Namespace) -> int:
    """Open the router session and keep it until told to stop."""
    from shared.transport import TransportConfig, open_session

    transport = TransportConfig(
        mode="router",
        listen=tuple(a.listen or [DEFAULT_LISTEN]),
        connect=tuple(a.connect),
        security=security_from(a),
        shared_memory=a.shared_memory,
    )
    warn_if_open(transport)
    stop = threading.Event()

    def handle(signum: int, frame: FrameType | None) -> None:
        stop.set()

    previous = {s: signal.signal(s, handle) for s in (signal.SIGTERM, signal.SIGINT)}
    session = open_session(transport)
    try:
        print(f"deictic router: listening on {', '.join(transport.listen)}", file=sys.stderr)
        while not stop.wait(1.0):
            pass
    finally:
        session.close()
        for s, h in previous.items():
            signal.signal(s, h)
    print("deictic router: stopped", file=sys.stderr)
    return 0
