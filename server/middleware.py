"""The ASGI middleware: request metrics and log lines (outermost), then the body-size limit.

Both wrap the whole app as plain ASGI, so they see every answer, the error
handlers' and the router's 404/405 included, and the limit refuses a body
before any parsing, streamed or not.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping

import anyio
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.errors import status_of
from server.observability import Metrics

log = logging.getLogger("deictic.server")


class _HttpMiddleware:
    """Passes everything but HTTP requests through untouched."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] == "http":
            await self.http(scope, receive, send)
        else:
            await self.app(scope, receive, send)

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        raise NotImplementedError


class RequestMetrics(_HttpMiddleware):
    """Counts every answer by route template and times it (until its last byte is sent);
    logs /v1/act and every 4xx/5xx."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        super().__init__(app)
        self.metrics = metrics

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        t0 = time.perf_counter()
        status = 500
        sent: float | None = None

        async def tracked(msg: Message) -> None:
            nonlocal status, sent
            if msg["type"] == "http.response.start":
                status = int(msg["status"])
            await send(msg)
            if msg["type"] == "http.response.body" and not msg.get("more_body", False):
                sent = time.perf_counter()

        try:
            await self.app(scope, receive, tracked)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            # Until the answer went: work left to a background task (the canary's) is not
            # the request's.
            dt = (sent if sent is not None else time.perf_counter()) - t0
            self.metrics.requests.labels(
                route=route, method=scope["method"], status=str(status)
            ).inc()
            self.metrics.latency.labels(route=route).observe(dt)
            if route == "/v1/act" or status >= 400:
                log.info(
                    "request",
                    extra={
                        "method": scope["method"],
                        "path": scope["path"],
                        "status": status,
                        "ms": round(dt * 1000, 2),
                    },
                )


class _TooLarge(Exception):
    def __init__(self, ended: bool) -> None:
        super().__init__()
        self.ended = ended
        """The message that crossed the limit was the body's last."""


class BodyLimit(_HttpMiddleware):
    """413 for bodies above the limit: by Content-Length, then by counting the stream.

    ``limit`` bytes for every route but those ``(method, path)`` in ``limits``.
    Before it answers, the rest of a refused body (up to ``drain_bytes``, for
    at most ``drain_s``) is read and dropped: closing a socket with unread bytes
    sends a reset, and a client still sending would lose the 413 with it.
    """

    def __init__(
        self,
        app: ASGIApp,
        limit: int,
        limits: Mapping[tuple[str, str], int],
        metrics: Metrics,
        drain_bytes: int = 0,
        drain_s: float = 10.0,
    ) -> None:
        super().__init__(app)
        self.limit = limit
        self.limits = dict(limits)
        self.metrics = metrics
        self.drain_bytes = drain_bytes
        self.drain_s = drain_s

    async def http(self, scope: Scope, receive: Receive, send: Send) -> None:
        limit = self.limits.get((scope["method"], scope["path"]), self.limit)
        headers = dict(scope["headers"])
        length = headers.get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                await self._reject(send, "bad_request", "Content-Length is not a number")
                return
            if declared > limit:
                # A client that waits for "100 Continue" has sent nothing yet: nothing to drain.
                waiting = headers.get(b"expect", b"").lower() == b"100-continue"
                if declared <= self.drain_bytes and not waiting:
                    await self._drain(receive, 0)
                await self._reject(send, "body_too_large", _too_large(declared, limit))
                return
        seen = 0
        started = False

        async def counted() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _TooLarge(not msg.get("more_body", False))
            return msg

        async def tracked(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, counted, tracked)
        except _TooLarge as e:
            if started:
                raise
            if not e.ended:
                await self._drain(receive, seen)
            await self._reject(send, "body_too_large", _too_large(seen, limit))

    async def _drain(self, receive: Receive, seen: int) -> None:
        """Read and drop the body's rest, while ``seen`` stays within ``drain_bytes``."""
        with anyio.move_on_after(self.drain_s):
            while seen <= self.drain_bytes:
                msg = await receive()
                if msg["type"] != "http.request" or not msg.get("more_body", False):
                    return
                seen += len(msg.get("body", b""))

    async def _reject(self, send: Send, kind: str, detail: str) -> None:
        """The error answer, written here: the app (and its error handlers) never ran."""
        self.metrics.errors.labels(kind=kind).inc()
        body = json.dumps({"error": kind, "detail": detail}).encode()
        await send(
            {
                "type": "http.response.start",
                "status": status_of(kind),
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


def _too_large(n: int, limit: int) -> str:
    return f"request body of {n}+ bytes exceeds the limit of {limit} bytes"
