"""``deictic serve``: its argument parser and handler (the handler imports the server).

Arguments left out fall back to DEICTIC_* environment variables, then to the
defaults of :class:`server.settings.ServerSettings`.
"""

from __future__ import annotations

import argparse
import gc
from pathlib import Path
from typing import Any

from cli.options import add_refine


def add_serve_parser(sub: Any) -> argparse.ArgumentParser:
    """Add ``serve`` to the ``deictic`` subparsers."""
    s: argparse.ArgumentParser = sub.add_parser(
        "serve", help="run the HTTP policy server (uvicorn); settings also from DEICTIC_* env"
    )
    s.add_argument(
        "--checkpoint", type=Path, help="the default policy's checkpoint (DEICTIC_CHECKPOINT)"
    )
    s.add_argument(
        "--task",
        help="serve the policy shipped for this task (shared/shipped_policies) when no"
        " --checkpoint",
    )
    s.add_argument(
        "--policy",
        action="append",
        metavar="NAME=PATH",
        help="also serve checkpoint PATH as policy NAME (repeatable; DEICTIC_POLICIES as JSON)",
    )
    s.add_argument(
        "--default-policy",
        metavar="NAME",
        help="name of the --checkpoint policy, which requests naming none get (default: default)",
    )
    s.add_argument("--host", help="interface (default 127.0.0.1)")
    s.add_argument("--port", type=int, help="TCP port (default 8000)")
    s.add_argument("--token-file", type=Path, help="file holding the management bearer token")
    s.add_argument("--threads", type=int, help="torch CPU threads for inference (default 2)")
    s.add_argument(
        "--max-batch",
        type=int,
        help="most concurrent /v1/act requests scored in one forward pass (default 2; 1: none)",
    )
    add_refine(s, default=None)
    s.add_argument(
        "--store-dir",
        type=Path,
        help="keep pushed versions here across restarts (DEICTIC_STORE_DIR; default: memory only)",
    )
    return s


def run_serve(a: argparse.Namespace) -> int:
    """Validate settings and the checkpoint, then serve until interrupted."""
    import uvicorn
    from pydantic import ValidationError

    from cli.options import UsageError, shipped_checkpoint
    from server.app import create_app
    from server.observability import configure_json_logging
    from server.scoring import PolicyRejected
    from server.serving import build_state
    from server.settings import ServerSettings

    if a.task is not None and a.checkpoint is None:
        a.checkpoint = shipped_checkpoint(a.task)
    policies: dict[str, Path] = {}
    for item in a.policy or ():
        name, sep, path = item.partition("=")
        if not (sep and name and path):
            raise UsageError(f"--policy wants NAME=PATH, not {item!r}")
        if name in policies:
            raise UsageError(f"--policy {name} given twice")
        policies[name] = Path(path)
    given = {
        "checkpoint": a.checkpoint,
        "policies": policies or None,
        "default_policy": a.default_policy,
        "host": a.host,
        "port": a.port,
        "token_file": a.token_file,
        "torch_threads": a.threads,
        "max_batch": a.max_batch,
        "refine": a.refine,
        "store_dir": a.store_dir,
    }
    for p in (a.checkpoint, a.token_file, *policies.values()):
        if p is not None and not Path(p).is_file():
            raise UsageError(f"no such file: {p}")
    try:
        settings = ServerSettings(**{k: v for k, v in given.items() if v is not None})
    except ValidationError as e:
        first = e.errors()[0]
        where = ".".join(str(x) for x in first["loc"])
        raise UsageError(f"bad setting {where}: {first['msg']}") from None
    configure_json_logging(settings.log_level)
    try:
        state = build_state(settings)
    except PolicyRejected as e:
        raise UsageError(f"{settings.checkpoint}: {e.detail}") from None
    except (ValueError, OSError) as e:
        raise UsageError(str(e)) from None
    # What start-up made (torch, the policy) lives as long as the process: freeze it out
    # of the collector's full passes, each of which would stop every thread for ~100 ms.
    gc.collect()
    gc.freeze()
    uvicorn.run(
        create_app(settings, state),
        host=settings.host,
        port=settings.port,
        log_config=None,
        access_log=False,
    )
    return 0
