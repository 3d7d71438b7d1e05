"""The FastAPI policy server: heightmap in, best pick/place pose out; hot-swapped checkpoints.

``create_app`` only assembles: the lifespan that builds the serving state
(``server.serving``) and starts the supervised monitor thread
(``server.supervision``), the error handlers and their one status table
(``server.errors``), the middleware (``server.middleware``), one router per
resource (``server.routes``) and the live OpenAPI schema (``server.openapi``).
Routes get what they need through the dependencies of ``server.deps``.
``app_from_env`` is the same app for ``uvicorn --factory`` (settings from
``DEICTIC_*`` variables), so a server can be run on any uvicorn loop and
HTTP parser (the benchmark compares them).
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from typing import Any

import anyio
from fastapi import FastAPI

from server.errors import install_error_handlers
from server.middleware import BodyLimit, RequestMetrics
from server.observability import Metrics
from server.openapi import install_openapi
from server.routes import act, health, outcome, versions
from server.serving import ServerState, build_state
from server.settings import ServerSettings
from server.supervision import monitor

DESCRIPTION = (
    "Deictic image mapping policies (Platt, Kohler, Gualtieri 2019) as a service. "
    "Frames (docs/server.md): x, y, z metres in the workspace frame, theta radians "
    "CCW about z; heightmap row 0 is the far edge (+y), columns run along +x."
)


def create_app(settings: ServerSettings, state: ServerState | None = None) -> FastAPI:
    """The ASGI app; the state (policy load included) is built in lifespan unless given."""
    metrics = state.metrics if state is not None else Metrics()

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = (
            state
            if state is not None
            else await anyio.to_thread.run_sync(build_state, settings, metrics)
        )
        app.state.server = s
        app.state.decoding = anyio.CapacityLimiter(settings.decode_concurrency)
        loop = asyncio.get_running_loop()
        # The default policy's directory is the store directory's top: probing it probes the store.
        root = s.store_of().files
        watch = monitor(loop, s.health, s.metrics, root, settings.monitor_interval_s)
        s.health.spawn("monitor", watch)
        try:
            yield
        finally:
            await anyio.to_thread.run_sync(s.health.shutdown)
            s.close()

    app = FastAPI(
        title="deictic policy server", version="1", description=DESCRIPTION, lifespan=lifespan
    )
    routers = (health.router, act.router, outcome.router, versions.router)
    install_error_handlers(app, metrics, routers)
    app.add_middleware(
        BodyLimit,
        limit=settings.max_body_bytes,
        limits={("PUT", "/v1/policy"): settings.max_checkpoint_bytes},
        metrics=metrics,
        drain_bytes=settings.drain_body_bytes,
    )
    app.add_middleware(RequestMetrics, metrics=metrics)
    for router in routers:
        app.include_router(router)
    install_openapi(app)
    return app


def app_from_env() -> FastAPI:
    """``create_app`` of the settings in the ``DEICTIC_*`` variables (``uvicorn --factory``)."""
    settings: dict[str, Any] = {}  # every setting from the environment
    return create_app(ServerSettings(**settings))
