"""Operations: ``/livez`` (the process is up), ``/readyz`` (the default policy serves and no
part of the server has failed), ``/metrics``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from server.deps import State
from server.errors import error_docs
from shared.api import ApiError

router = APIRouter()


@router.get("/livez", summary="the process is up")
async def livez() -> dict[str, str]:
    return {"status": "alive"}


@router.get(
    "/readyz",
    summary="the default policy is loaded and no part of the server has failed",
    responses=error_docs(special={503: "no policy loaded, or a part failed (named in detail)"}),
)
async def readyz(state: State) -> dict[str, Any]:
    faults = state.health.faults()
    if faults:
        raise ApiError("not_ready", "; ".join(f"{part}: {why}" for part, why in faults.items()))
    return {"ready": True, "version": state.serving().version}


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics_route(state: State) -> Response:
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
