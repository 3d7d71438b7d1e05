"""Body size limit as ASGI middleware: refused before any parsing, streamed or not."""

from __future__ import annotations

import json
from collections.abc import Callable

from starlette.types import ASGIApp, Message, Receive, Scope, Send


class _TooLarge(Exception):
    pass


class BodyLimit:
    """413 for bodies above ``limit_for(scope)`` bytes: by Content-Length, then by counting."""

    def __init__(
        self,
        app: ASGIApp,
        limit_for: Callable[[Scope], int],
        on_reject: Callable[[str], None] = lambda kind: None,
    ) -> None:
        self.app = app
        self.limit_for = limit_for
        self.on_reject = on_reject

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        limit = self.limit_for(scope)
        length = dict(scope["headers"]).get(b"content-length")
        if length is not None:
            try:
                declared = int(length)
            except ValueError:
                self.on_reject("bad_request")
                await _reject(send, 400, "bad_request", "Content-Length is not a number")
                return
            if declared > limit:
                self.on_reject("body_too_large")
                await _reject(send, 413, "body_too_large", _too_large(declared, limit))
                return
        seen = 0
        started = False

        async def counted() -> Message:
            nonlocal seen
            msg = await receive()
            if msg["type"] == "http.request":
                seen += len(msg.get("body", b""))
                if seen > limit:
                    raise _TooLarge
            return msg

        async def tracked(msg: Message) -> None:
            nonlocal started
            if msg["type"] == "http.response.start":
                started = True
            await send(msg)

        try:
            await self.app(scope, counted, tracked)
        except _TooLarge:
            if started:
                raise
            self.on_reject("body_too_large")
            await _reject(send, 413, "body_too_large", _too_large(seen, limit))


def _too_large(n: int, limit: int) -> str:
    return f"request body of {n}+ bytes exceeds the limit of {limit} bytes"


async def _reject(send: Send, status: int, kind: str, detail: str) -> None:
    body = json.dumps({"error": kind, "detail": detail}).encode()
    await send(
        {
            "type": "http.response.start",
            "status": status,
            "headers": [
                (b"content-type", b"application/json"),
                (b"content-length", str(len(body)).encode()),
                (b"connection", b"close"),
            ],
        }
    )
    await send({"type": "http.response.body", "body": body})
