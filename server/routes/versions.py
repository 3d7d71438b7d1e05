"""Policy management: ``GET``/``PUT /v1/policy``, ``POST /v1/policy/rollback`` and
``GET /v1/policies``.

Each acts on the policy named by ``?policy=NAME`` (default: the default policy);
a ``PUT`` with a new name adds a policy. Uploads and rollbacks need the
management token; both go through the serving state's one install path
(``server.serving``).
"""

from __future__ import annotations

from typing import Annotated

import anyio
from fastapi import APIRouter, Query, Request
from starlette.datastructures import UploadFile

from server.deps import Manager, Media, PolicyName, Serving, Settings, State
from server.errors import error_docs
from server.openapi import CHECKPOINT_BODY
from shared.api import ApiError, PolicyInfo, PolicyList

router = APIRouter()


@router.get(
    "/v1/policy",
    summary="a policy's serving version, its metadata and its versions' live records",
    responses=error_docs(404, 422, 503),
)
async def get_policy(state: State, name: PolicyName, policy: Serving) -> PolicyInfo:
    return state.store_of(name).info(policy)


@router.get("/v1/policies", summary="every serving policy by name, and the default one")
async def list_policies(state: State) -> PolicyList:
    return state.listing()


async def checkpoint_bytes(request: Request, media: Media, settings: Settings) -> bytes:
    """The uploaded file: the raw body, or the multipart part ``checkpoint``."""
    if media == "multipart/form-data":
        form = await request.form(
            max_files=1, max_fields=1, max_part_size=settings.max_checkpoint_bytes
        )
        part = form.get("checkpoint")
        if not isinstance(part, UploadFile):
            raise ApiError("validation", "the checkpoint file part is missing")
        raw = await part.read()
    elif media in ("application/octet-stream", ""):
        raw = await request.body()
    else:
        raise ApiError("unsupported_media_type", f"send octet-stream or multipart, not {media}")
    if not raw:
        raise ApiError("empty_body", "the checkpoint is empty")
    return raw


@router.put(
    "/v1/policy",
    summary="upload a checkpoint; validated, then swapped in atomically (a new name adds one)",
    responses=error_docs(
        400,
        401,
        403,
        413,
        special={
            409: "heightmap contract would change",
            415: "neither octet-stream nor multipart",
            422: "the checkpoint was refused",
            503: "the store directory cannot be written (nothing changed)",
        },
    ),
    openapi_extra=CHECKPOINT_BODY,
    dependencies=[Manager],
)
async def put_policy(
    request: Request,
    media: Media,
    settings: Settings,
    state: State,
    name: PolicyName,
    allow_contract_change: Annotated[
        bool, Query(description="accept a new heightmap contract (clients must follow)")
    ] = False,
) -> PolicyInfo:
    raw = await checkpoint_bytes(request, media, settings)
    return await anyio.to_thread.run_sync(state.upload, raw, allow_contract_change, name)


@router.post(
    "/v1/policy/rollback",
    summary="serve the policy's previous kept version again",
    responses=error_docs(
        401,
        403,
        404,
        422,
        special={
            409: "nothing to roll back to",
            503: "the store directory cannot be written (nothing changed)",
        },
    ),
    dependencies=[Manager],
)
async def rollback(state: State, name: PolicyName) -> PolicyInfo:
    # In a worker thread: the swap lock may be held by an upload being validated.
    return await anyio.to_thread.run_sync(state.rollback, name)
