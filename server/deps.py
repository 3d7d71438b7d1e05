"""The routes' dependencies, as ``Annotated`` types: the state, the settings, the policy a
request names (``?policy=NAME``, on every route that acts on one) and its serving version,
and the bearer-token checks (constant-time compares).

Every one is ``async def``: none blocks, and FastAPI runs a plain ``def`` dependency in
a worker thread, a thread hop per dependency per request.

The state is built in the app's lifespan and read from ``app.state``; nothing
here is global.
"""

from __future__ import annotations

import hmac
from typing import Annotated

from anyio import CapacityLimiter
from fastapi import Depends, Query, Request

from server.scoring import ServedModel
from server.serving import ServerState
from server.settings import ServerSettings
from shared.api import POLICY_NAME, ApiError


async def get_state(request: Request) -> ServerState:
    """The state the lifespan built."""
    state: ServerState = request.app.state.server
    return state


State = Annotated[ServerState, Depends(get_state)]


async def decode_limiter(request: Request) -> CapacityLimiter:
    """How many request bodies may be decoded at once (``decode_concurrency``)."""
    limiter: CapacityLimiter = request.app.state.decoding
    return limiter


Decoding = Annotated[CapacityLimiter, Depends(decode_limiter)]
"""The worker-thread limiter of heightmap decoding, made in the lifespan (it needs a loop)."""


async def get_settings(state: State) -> ServerSettings:
    """The frozen settings the app was built with."""
    return state.settings


Settings = Annotated[ServerSettings, Depends(get_settings)]


async def policy_name(
    policy: Annotated[
        str | None,
        Query(pattern=POLICY_NAME, description="which served policy (default: the default one)"),
    ] = None,
) -> str | None:
    """The ``?policy=NAME`` of the request (None: the default policy)."""
    return policy


PolicyName = Annotated[str | None, Depends(policy_name)]


async def serving_policy(state: State, name: PolicyName) -> ServedModel:
    """The named policy's serving version, read once for the whole request (a swap never
    changes it halfway); 404 ``unknown_policy`` for a name not served."""
    return state.serving(name)


Serving = Annotated[ServedModel, Depends(serving_policy)]


def _bearer(request: Request) -> str | None:
    h = request.headers.get("authorization", "")
    scheme, _, token = h.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def _matches(given: str | None, expected: str | None) -> bool:
    if given is None or expected is None:
        return False
    return hmac.compare_digest(given.encode(), expected.encode())


def _unauthorized() -> ApiError:
    return ApiError("unauthorized", "a valid bearer token is required")


async def require_manager(request: Request, state: State) -> None:
    """Management calls need the management bearer token."""
    if state.management_token is None:
        raise ApiError("management_disabled", "no management token is configured")
    if not _matches(_bearer(request), state.management_token):
        raise _unauthorized()


async def require_actor(request: Request, state: State) -> None:
    """/v1/act is open unless ``act_open`` is off; then the act or management token."""
    if state.settings.act_open:
        return
    given = _bearer(request)
    if not (_matches(given, state.act_token) or _matches(given, state.management_token)):
        raise _unauthorized()


Manager = Depends(require_manager)
"""Route dependency of the management calls."""
Actor = Depends(require_actor)
"""Route dependency of /v1/act."""


async def media_type(request: Request) -> str:
    """The request's media type, lower case, without parameters ('' when not given)."""
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


Media = Annotated[str, Depends(media_type)]
