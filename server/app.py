"""The FastAPI policy server: heightmap in, best pick/place pose out; hot-swapped checkpoints.

Routes are thin: parsing and validation here, the policy computation in
``server.policy``, versions in ``server.store``. The serving policy is read
once per request, so a swap never changes a request halfway.
"""

from __future__ import annotations

import hmac
import logging
import secrets
import threading
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from typing import Annotated, Any

import anyio
import torch
from fastapi import Depends, FastAPI, Query, Request
from fastapi.responses import Response
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from pydantic import ValidationError
from starlette.datastructures import UploadFile
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from server.errors import ApiError, install_error_handlers, validation_detail
from server.limits import BodyLimit
from server.observability import Metrics
from server.openapi import example_heightmap, install_openapi
from server.policy import ActInputError, Choice, LoadedPolicy, PolicyRejected, load_policy
from server.settings import ServerSettings
from server.state_token import HandState, StateTokenCodec, StateTokenError
from server.store import NoPreviousVersion, PolicyStore
from shared.api import (
    ActionChoice,
    ActRequest,
    ActResponse,
    ActUploadFields,
    ErrorBody,
    HeightmapContract,
    HeightmapDecodeError,
    PolicyInfo,
    act_request,
    decode_heightmap,
    decode_npy,
    decode_png_mm,
)
from shared.learning.device import resolve_device

log = logging.getLogger("deictic.server")

DECODE_STATUS = {"bad_base64": 400, "bad_npy": 400, "bad_png": 400}
"""Heightmap decode errors that are unreadable bytes (400); the rest are 422."""
TOKEN_STATUS = {"state_token_mismatch": 409}
"""State-token errors other than 400."""
ERROR_RESPONSES: dict[int | str, dict[str, Any]] = {
    s: {"model": ErrorBody, "description": d}
    for s, d in (
        (400, "unreadable input"),
        (413, "body too large"),
        (422, "input does not validate or does not fit the policy's contract"),
        (503, "no policy loaded"),
    )
}
AUTH_RESPONSES: dict[int | str, dict[str, Any]] = {
    401: {"model": ErrorBody, "description": "missing or wrong bearer token"},
    403: {"model": ErrorBody, "description": "management disabled (no token configured)"},
}


@dataclass
class ServerState:
    """What the routes share: settings, versions, metrics, token codec, secrets."""

    settings: ServerSettings
    store: PolicyStore
    metrics: Metrics
    codec: StateTokenCodec
    device: torch.device
    gate: threading.Semaphore
    management_token: str | None
    act_token: str | None
    swap_lock: threading.Lock = field(default_factory=threading.Lock)

    def install(self, policy: LoadedPolicy) -> None:
        """Swap ``policy`` in and point the gauges at it."""
        self.store.swap(policy)
        self.metrics.swaps.labels(outcome="swapped").inc()
        self.metrics.serving(policy.version, policy.serial, policy.evaluation)
        log.info(
            "policy serving",
            extra={
                "version": policy.version,
                "serial": policy.serial,
                "evaluation": policy.evaluation,
            },
        )

    def load(self, raw: bytes) -> LoadedPolicy:
        """Validate checkpoint bytes into a policy (not yet serving)."""
        return load_policy(raw, self.store.next_serial(), self.device, self.gate)


def build_state(settings: ServerSettings, metrics: Metrics | None = None) -> ServerState:
    """Settings to a ready state: secrets read, the start checkpoint validated and serving.

    Raises ValueError (bad settings or token file) or PolicyRejected (bad checkpoint).
    """
    device = resolve_device(settings.device)
    if device.type == "cpu":
        torch.set_num_threads(settings.torch_threads)
    if settings.state_key is not None:
        key = settings.state_key.get_secret_value().encode()
    else:
        key = secrets.token_bytes(32)
    state = ServerState(
        settings=settings,
        store=PolicyStore(settings.keep_versions),
        metrics=metrics if metrics is not None else Metrics(),
        codec=StateTokenCodec(key, settings.state_token_ttl_s),
        device=device,
        gate=threading.Semaphore(settings.inference_concurrency),
        management_token=settings.management_secret(),
        act_token=settings.act_token.get_secret_value() if settings.act_token else None,
    )
    if settings.checkpoint is not None:
        try:
            raw = settings.checkpoint.read_bytes()
        except OSError as e:
            raise ValueError(f"cannot read checkpoint {settings.checkpoint}: {e}") from e
        state.install(state.load(raw))
    if settings.state_key is None:
        log.warning("no state_key set: state tokens only verify on this process")
    return state


def _state(request: Request) -> ServerState:
    s: ServerState = request.app.state.server
    return s


State = Annotated[ServerState, Depends(_state)]


def _bearer(request: Request) -> str | None:
    h = request.headers.get("authorization", "")
    scheme, _, token = h.partition(" ")
    return token.strip() if scheme.lower() == "bearer" and token.strip() else None


def _matches(given: str | None, expected: str | None) -> bool:
    if given is None or expected is None:
        return False
    return hmac.compare_digest(given.encode(), expected.encode())


def require_manager(request: Request, state: State) -> None:
    """Management calls need the management bearer token (constant-time compare)."""
    if state.management_token is None:
        raise ApiError(403, "management_disabled", "no management token is configured")
    if not _matches(_bearer(request), state.management_token):
        raise ApiError(
            401, "unauthorized", "a valid bearer token is required", {"WWW-Authenticate": "Bearer"}
        )


def require_actor(request: Request, state: State) -> None:
    """/v1/act is open unless ``act_open`` is off; then the act or management token."""
    if state.settings.act_open:
        return
    given = _bearer(request)
    if not (_matches(given, state.act_token) or _matches(given, state.management_token)):
        raise ApiError(
            401, "unauthorized", "a valid bearer token is required", {"WWW-Authenticate": "Bearer"}
        )


def serving(state: State) -> LoadedPolicy:
    """The serving policy, read once for the whole request."""
    policy = state.store.current()
    if policy is None:
        raise ApiError(503, "not_ready", "no policy is loaded yet")
    return policy


Serving = Annotated[LoadedPolicy, Depends(serving)]


def policy_info(policy: LoadedPolicy, history: list[str]) -> PolicyInfo:
    m = policy.meta
    return PolicyInfo(
        version=policy.version,
        serial=policy.serial,
        evaluation=policy.evaluation,
        evaluation_note=policy.evaluation_note,
        algo=m.algo,
        task=m.task,
        task_options=dict(m.task_options),
        k=m.k,
        crop_size=m.crop_size,
        n_actions=policy.lattice.size,
        n_positions=policy.lattice.n_positions,
        n_orientations=policy.lattice.n_orientations,
        effectors=list(policy.lattice.effectors),
        heightmap=HeightmapContract(
            shape=policy.shape, pixel_size=policy.pixel_size, origin=policy.origin
        ),
        step=m.step,
        episodes=m.episodes,
        code_version=m.code_version,
        loaded_at=policy.loaded_at,
        history=history,
    )


@dataclass(frozen=True)
class ActInput:
    """A parsed /v1/act request, whichever its encoding."""

    image: Any
    pixel_size: float
    origin: tuple[float, float]
    holding: bool
    state_token: str | None
    top_k: int


def compute_act(state: ServerState, policy: LoadedPolicy, inp: ActInput) -> ActResponse:
    """Check the input against the policy's contract, score, pose and mint tokens."""
    h, w = inp.image.shape
    try:
        policy.check_grid((int(h), int(w)), inp.pixel_size, inp.origin)
        hand: HandState | None = None
        if inp.state_token is not None:
            hand = state.codec.read(inp.state_token, policy.contract)
        choices = policy.act(inp.image, inp.holding, hand, inp.top_k)
    except ActInputError as e:
        raise ApiError(422 if e.kind != "state_token_mismatch" else 409, e.kind, e.detail) from None
    except StateTokenError as e:
        raise ApiError(TOKEN_STATUS.get(e.kind, 400), e.kind, e.detail) from None

    def out(c: Choice) -> ActionChoice:
        return ActionChoice(
            action="pick" if c.effector == "pick" else "place",
            x=c.x,
            y=c.y,
            z=c.z,
            theta=c.theta,
            q=c.q,
            index=c.index,
            state_token=state.codec.mint(policy.contract, c.hand),
        )

    ranked = [out(c) for c in choices]
    best = ranked[0]
    return ActResponse(
        action=best.action,
        x=best.x,
        y=best.y,
        z=best.z,
        theta=best.theta,
        q=best.q,
        index=best.index,
        policy_version=policy.version,
        state_token=best.state_token,
        top_k=ranked,
    )


def _decode_error(e: HeightmapDecodeError) -> ApiError:
    return ApiError(DECODE_STATUS.get(e.kind, 422), e.kind, e.detail)


def parse_json_act(body: bytes) -> ActInput:
    try:
        req = ActRequest.model_validate_json(body)
    except ValidationError as e:
        raise ApiError(422, "validation", validation_detail(e)) from None
    try:
        image = decode_heightmap(req.heightmap)
    except HeightmapDecodeError as e:
        raise _decode_error(e) from None
    return ActInput(image, req.pixel_size, req.origin, req.holding, req.state_token, req.top_k)


async def parse_multipart_act(request: Request) -> ActInput:
    form = await request.form(max_files=1, max_fields=8)
    fields: dict[str, Any] = {}
    upload: UploadFile | None = None
    for key, value in form.multi_items():
        if key in fields or (key == "heightmap" and upload is not None):
            raise ApiError(422, "validation", f"form field {key!r} given twice")
        if key == "heightmap":
            if not isinstance(value, UploadFile):
                raise ApiError(422, "validation", "heightmap must be a file part")
            upload = value
        elif isinstance(value, UploadFile):
            raise ApiError(422, "validation", f"form field {key!r} must not be a file")
        else:
            fields[key] = value
    if upload is None:
        raise ApiError(422, "validation", "the heightmap file part is missing")
    try:
        meta = ActUploadFields.model_validate(fields)
    except ValidationError as e:
        raise ApiError(422, "validation", validation_detail(e)) from None
    raw = await upload.read()
    try:
        if raw.startswith(b"\x93NUMPY"):
            image = decode_npy(raw)
        elif raw.startswith(b"\x89PNG"):
            image = decode_png_mm(raw)
        else:
            raise ApiError(400, "unknown_format", "heightmap file is neither .npy nor PNG")
    except HeightmapDecodeError as e:
        raise _decode_error(e) from None
    return ActInput(
        image,
        meta.pixel_size,
        (meta.origin_x, meta.origin_y),
        meta.holding,
        meta.state_token,
        meta.top_k,
    )


def _media(request: Request) -> str:
    return request.headers.get("content-type", "").split(";")[0].strip().lower()


ACT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/ActRequest"}},
            "multipart/form-data": {"schema": {"$ref": "#/components/schemas/ActUpload"}},
        },
    }
}
CHECKPOINT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["checkpoint"],
                    "properties": {"checkpoint": {"type": "string", "format": "binary"}},
                }
            },
        },
    }
}


class RequestMetrics:
    """Counts every answer by route template and times it (outermost middleware)."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        t0 = time.perf_counter()
        status = 500

        async def tracked(msg: Message) -> None:
            nonlocal status
            if msg["type"] == "http.response.start":
                status = int(msg["status"])
            await send(msg)

        try:
            await self.app(scope, receive, tracked)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            dt = time.perf_counter() - t0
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


def create_app(settings: ServerSettings, state: ServerState | None = None) -> FastAPI:
    """The ASGI app; the state (policy load included) is built in lifespan unless given."""
    holder: dict[str, ServerState] = {}

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        s = (
            state
            if state is not None
            else await anyio.to_thread.run_sync(build_state, settings, metrics)
        )
        holder["state"] = s
        app.state.server = s
        yield

    app = FastAPI(
        title="deictic policy server",
        version="1",
        description=(
            "Deictic image mapping policies (Platt, Kohler, Gualtieri 2019) as a service. "
            "Frames (docs/server.md): x, y, z metres in the workspace frame, theta radians "
            "CCW about z; heightmap row 0 is the far edge (+y), columns run along +x."
        ),
        lifespan=lifespan,
    )
    metrics = state.metrics if state is not None else Metrics()
    install_error_handlers(app, metrics)

    def limit_for(scope: Scope) -> int:
        if scope["path"] == "/v1/policy" and scope["method"] == "PUT":
            return settings.max_checkpoint_bytes
        return settings.max_body_bytes

    app.add_middleware(
        BodyLimit,
        limit_for=limit_for,
        on_reject=lambda kind: metrics.errors.labels(kind=kind).inc(),
    )
    app.add_middleware(RequestMetrics, metrics=metrics)

    @app.get("/livez", summary="the process is up")
    async def livez() -> dict[str, str]:
        return {"status": "alive"}

    @app.get(
        "/readyz",
        summary="a policy is loaded",
        responses={503: {"model": ErrorBody, "description": "no policy loaded"}},
    )
    async def readyz(state: State) -> dict[str, Any]:
        policy = state.store.current()
        if policy is None:
            raise ApiError(503, "not_ready", "no policy is loaded yet")
        return {"ready": True, "version": policy.version}

    @app.get("/metrics", summary="Prometheus metrics", response_class=Response)
    async def metrics_route(state: State) -> Response:
        return Response(generate_latest(state.metrics.registry), media_type=CONTENT_TYPE_LATEST)

    @app.post(
        "/v1/act",
        summary="best pick/place pose for a heightmap",
        response_model=ActResponse,
        responses={
            **ERROR_RESPONSES,
            401: AUTH_RESPONSES[401],
            409: {"model": ErrorBody, "description": "state_token from another contract"},
            415: {"model": ErrorBody, "description": "neither JSON nor multipart"},
        },
        openapi_extra=ACT_BODY,
        dependencies=[Depends(require_actor)],
    )
    async def act(request: Request, state: State, policy: Serving) -> ActResponse:
        media = _media(request)
        if media == "multipart/form-data":
            inp = await parse_multipart_act(request)
        elif media in ("application/json", ""):
            body = await request.body()
            if not body:
                raise ApiError(400, "empty_body", "the request body is empty")
            inp = await anyio.to_thread.run_sync(parse_json_act, body)
        else:
            raise ApiError(415, "unsupported_media_type", f"send JSON or multipart, not {media}")
        return await anyio.to_thread.run_sync(compute_act, state, policy, inp)

    @app.get(
        "/v1/policy",
        summary="the serving version and its metadata",
        response_model=PolicyInfo,
        responses={503: ERROR_RESPONSES[503]},
    )
    async def get_policy(state: State, policy: Serving) -> PolicyInfo:
        return policy_info(policy, state.store.history())

    @app.put(
        "/v1/policy",
        summary="upload a checkpoint; validated, then swapped in atomically",
        response_model=PolicyInfo,
        responses={
            **AUTH_RESPONSES,
            400: ERROR_RESPONSES[400],
            409: {"model": ErrorBody, "description": "heightmap contract would change"},
            413: ERROR_RESPONSES[413],
            415: {"model": ErrorBody, "description": "neither octet-stream nor multipart"},
            422: {"model": ErrorBody, "description": "the checkpoint was refused"},
        },
        openapi_extra=CHECKPOINT_BODY,
        dependencies=[Depends(require_manager)],
    )
    async def put_policy(
        request: Request,
        state: State,
        allow_contract_change: Annotated[
            bool, Query(description="accept a new heightmap contract (clients must follow)")
        ] = False,
    ) -> PolicyInfo:
        media = _media(request)
        if media == "multipart/form-data":
            form = await request.form(
                max_files=1, max_fields=1, max_part_size=settings.max_checkpoint_bytes
            )
            part = form.get("checkpoint")
            if not isinstance(part, UploadFile):
                raise ApiError(422, "validation", "the checkpoint file part is missing")
            raw = await part.read()
        elif media in ("application/octet-stream", ""):
            raw = await request.body()
        else:
            raise ApiError(
                415, "unsupported_media_type", f"send octet-stream or multipart, not {media}"
            )
        if not raw:
            raise ApiError(400, "empty_body", "the checkpoint is empty")

        def validate_and_swap() -> PolicyInfo:
            with state.swap_lock:
                try:
                    new = state.load(raw)
                except PolicyRejected as e:
                    state.metrics.swaps.labels(outcome="rejected").inc()
                    log.warning("checkpoint refused", extra={"kind": e.kind, "detail": e.detail})
                    raise ApiError(422, e.kind, e.detail) from None
                old = state.store.current()
                if (
                    old is not None
                    and not allow_contract_change
                    and (
                        old.shape != new.shape
                        or old.pixel_size != new.pixel_size
                        or old.origin != new.origin
                    )
                ):
                    state.metrics.swaps.labels(outcome="rejected").inc()
                    raise ApiError(
                        409,
                        "contract_change",
                        f"new heightmap contract {new.shape} @ {new.pixel_size} m, origin "
                        f"{new.origin} differs from the serving {old.shape} @ {old.pixel_size} m, "
                        f"origin {old.origin}; pass allow_contract_change=true",
                    )
                state.install(new)
                return policy_info(new, state.store.history())

        return await anyio.to_thread.run_sync(validate_and_swap)

    @app.post(
        "/v1/policy/rollback",
        summary="serve the previous kept version again",
        response_model=PolicyInfo,
        responses={
            **AUTH_RESPONSES,
            409: {"model": ErrorBody, "description": "nothing to roll back to"},
        },
        dependencies=[Depends(require_manager)],
    )
    async def rollback(state: State) -> PolicyInfo:
        with state.swap_lock:
            try:
                policy = state.store.rollback()
            except NoPreviousVersion as e:
                raise ApiError(409, "no_previous_version", str(e)) from None
            state.metrics.swaps.labels(outcome="rolled_back").inc()
            state.metrics.serving(policy.version, policy.serial, policy.evaluation)
            log.info("policy rolled back", extra={"version": policy.version})
            return policy_info(policy, state.store.history())

    def live_example() -> tuple[str, tuple[dict[str, Any], dict[str, Any]]] | None:
        s = holder.get("state")
        policy = s.store.current() if s is not None else None
        if s is None or policy is None:
            return None
        hm = example_heightmap(policy.shape, policy.pixel_size, policy.origin)
        req = act_request(hm, policy.pixel_size, policy.origin, holding=False, top_k=2)
        inp = ActInput(hm, req.pixel_size, req.origin, req.holding, None, req.top_k)
        resp = compute_act(s, policy, inp)
        return policy.version, (req.model_dump(mode="json"), resp.model_dump(mode="json"))

    install_openapi(app, live_example)
    return app
