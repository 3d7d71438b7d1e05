"""Error answers: every failure is ``{"error": kind, "detail": ...}`` with a fitting status."""

from __future__ import annotations

import json
import logging
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.observability import Metrics

log = logging.getLogger("deictic.server")

STATUS_KINDS = {
    400: "bad_request",
    401: "unauthorized",
    403: "forbidden",
    404: "not_found",
    405: "method_not_allowed",
    409: "conflict",
    413: "body_too_large",
    415: "unsupported_media_type",
    422: "validation",
    503: "not_ready",
}


class ApiError(Exception):
    """A refusal with a status code, an error kind and a detail for the client."""

    def __init__(
        self, status: int, kind: str, detail: Any, headers: dict[str, str] | None = None
    ) -> None:
        super().__init__(f"{kind}: {detail}")
        self.status = status
        self.kind = kind
        self.detail = detail
        self.headers = headers


def validation_detail(err: ValidationError | RequestValidationError) -> list[dict[str, Any]]:
    """pydantic errors as plain JSON (no input echo: bodies can be large)."""
    if isinstance(err, ValidationError):
        raw: list[dict[str, Any]] = json.loads(err.json(include_url=False, include_input=False))
        return raw
    return [
        {k: v for k, v in e.items() if k in ("type", "loc", "msg")}
        for e in err.errors()
        if isinstance(e, dict)
    ]


def install_error_handlers(app: FastAPI, metrics: Metrics) -> None:
    """Route every exception to one JSON shape and count it by kind."""

    def answer(
        status: int, kind: str, detail: Any, headers: dict[str, str] | None = None
    ) -> JSONResponse:
        metrics.errors.labels(kind=kind).inc()
        return JSONResponse({"error": kind, "detail": detail}, status_code=status, headers=headers)

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        if exc.status >= 500:
            log.warning("refused", extra={"kind": exc.kind, "detail": str(exc.detail)})
        return answer(exc.status, exc.kind, exc.detail, exc.headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return answer(422, "validation", validation_detail(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = STATUS_KINDS.get(exc.status_code, "http_error")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # Starlette names only the first route's methods; list every route of the path.
            methods = {
                m
                for r in app.routes
                if getattr(r, "path", None) == request.url.path
                for m in (getattr(r, "methods", None) or ())
            }
            headers["Allow"] = ", ".join(sorted(methods))
        return answer(exc.status_code, kind, exc.detail, headers or None)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error", exc_info=exc, extra={"path": request.url.path})
        return answer(500, "internal", "internal server error")
