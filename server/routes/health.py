"""Operations: ``/livez`` (the process is up), ``/readyz`` (a policy serves), ``/metrics``."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest

from server.deps import Serving, State
from server.errors import error_docs

router = APIRouter()


@router.get("/livez", summary="the process is up")
async def livez() -> dict[str, str]:
    return {"status": "alive"}


@router.get("/readyz", summary="a policy is loaded", responses=error_docs(503))
async def readyz(policy: Serving) -> dict[str, Any]:
    return {"ready": True, "version": policy.version}


@router.get("/metrics", summary="Prometheus metrics", response_class=Response)
async def metrics_route(state: State) -> Response:
    return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)
