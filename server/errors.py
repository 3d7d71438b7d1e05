"""Error answers: every failure is ``{"error": kind, "detail": ...}``, its status from one table.

Domain code raises :class:`shared.api.ApiError` subclasses (a refused
checkpoint, a heightmap off the contract, a bad state token, an unreadable
payload) and routes raise ``ApiError`` itself; none of them names a status.
:data:`STATUS` gives each kind its status, here and in the body-limit middleware.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Sequence
from typing import Any

from fastapi import APIRouter, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from server.observability import Metrics
from shared.api import ApiError, ErrorBody

log = logging.getLogger("deictic.server")

STATUS: dict[str, int] = {
    # The generic kinds: also the names of the framework's own errors (404, 405, ...).
    "bad_request": 400,
    "unauthorized": 401,
    "forbidden": 403,
    "not_found": 404,
    "method_not_allowed": 405,
    "conflict": 409,
    "body_too_large": 413,
    "unsupported_media_type": 415,
    "validation": 422,
    "not_ready": 503,
    "store_unavailable": 503,
    # Unreadable input.
    "empty_body": 400,
    "bad_base64": 400,
    "bad_npy": 400,
    "bad_png": 400,
    "unknown_format": 400,
    "bad_state_token": 400,
    "state_token_expired": 400,
    "management_disabled": 403,
    "unknown_policy": 404,
    # Conflicts with what is serving.
    "state_token_mismatch": 409,
    "contract_change": 409,
    "no_previous_version": 409,
}
"""Status of each error kind; a kind not listed is 422 (it does not validate or does not fit:
bad_shape, bad_dtype, non_finite, contract_mismatch, state_token_required, bad_checkpoint,
bad_contract, probe_failed)."""
FRAMEWORK_KINDS = {
    STATUS[k]: k
    for k in (
        "bad_request",
        "unauthorized",
        "forbidden",
        "not_found",
        "method_not_allowed",
        "conflict",
        "body_too_large",
        "unsupported_media_type",
        "validation",
        "not_ready",
    )
}
"""The kind of an HTTP error raised by Starlette/FastAPI themselves, by status."""
DOCS = {
    400: "unreadable input",
    401: "missing or wrong bearer token",
    403: "management disabled (no token configured)",
    404: "no policy of that name is served (the detail lists the served names)",
    413: "body too large",
    422: "input does not validate or does not fit the policy's contract",
    503: "no policy loaded",
}
"""The OpenAPI description of each common error status."""


def status_of(kind: str) -> int:
    """The HTTP status of an error kind."""
    return STATUS.get(kind, 422)


def error_docs(
    *common: int, special: dict[int, str] | None = None
) -> dict[int | str, dict[str, Any]]:
    """OpenAPI ``responses`` of a route: the ``common`` statuses and its ``special`` ones."""
    described = {s: DOCS[s] for s in common} | (special or {})
    return {s: {"model": ErrorBody, "description": d} for s, d in sorted(described.items())}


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


def install_error_handlers(app: FastAPI, metrics: Metrics, routers: Sequence[APIRouter]) -> None:
    """Route every exception to one JSON shape and count it by kind.

    ``routers`` are those the app includes, for the Allow header of a 405.
    """

    def answer(
        status: int, kind: str, detail: Any, headers: dict[str, str] | None = None
    ) -> JSONResponse:
        metrics.errors.labels(kind=kind).inc()
        return JSONResponse({"error": kind, "detail": detail}, status_code=status, headers=headers)

    @app.exception_handler(ApiError)
    async def _api(request: Request, exc: ApiError) -> JSONResponse:
        status = status_of(exc.kind)
        if status >= 500:
            log.warning("refused", extra={"kind": exc.kind, "detail": str(exc.detail)})
        # RFC 9110: a 401 names the scheme it wants.
        headers = {"WWW-Authenticate": "Bearer"} if status == 401 else None
        return answer(status, exc.kind, exc.detail, headers)

    @app.exception_handler(RequestValidationError)
    async def _validation(request: Request, exc: RequestValidationError) -> JSONResponse:
        return answer(422, "validation", validation_detail(exc))

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        kind = FRAMEWORK_KINDS.get(exc.status_code, "http_error")
        headers = dict(getattr(exc, "headers", None) or {})
        if exc.status_code == 405:
            # Starlette names only the first route's methods; list every route of the path.
            routes = [*app.routes, *(r for router in routers for r in router.routes)]
            methods = {
                m
                for r in routes
                if getattr(r, "path", None) == request.url.path
                for m in (getattr(r, "methods", None) or ())
            }
            headers["Allow"] = ", ".join(sorted(methods))
        return answer(exc.status_code, kind, exc.detail, headers or None)

    @app.exception_handler(Exception)
    async def _internal(request: Request, exc: Exception) -> JSONResponse:
        log.error("unhandled error", exc_info=exc, extra={"path": request.url.path})
        return answer(500, "internal", "internal server error")
