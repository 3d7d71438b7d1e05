"""``POST /v1/act``: a heightmap (JSON, multipart or raw) in, the best pick/place poses out.

``?policy=NAME`` picks the policy (default: the default one), for every encoding.

The raw body (``application/octet-stream``, ``shared.api_client.raw_act_request``)
is the hot path: the heightmap's H*W little-endian float32 metres (or uint16
millimetres) as they are, the other fields in ``Deictic-*`` headers. Its headers
and length are checked on the event loop (nothing is allocated before); the
values are viewed, checked finite and scored in one worker-thread hop.

A validity mask may come with the heightmap (JSON ``valid``; multipart file part
``valid``). With one, the heightmap is cleaned (``shared.cleaning.clean_heightmap``:
outliers and flying pixels out, holes filled) before it is scored, as the
simulator's stitched path cleans; without one, 0 reads as table and the map is
scored as sent (docs/contracts.md, "Real-cell inputs").

The request may report how the cell's previous episode ended (JSON ``outcome``;
multipart field ``outcome`` and raw header ``Deictic-Outcome``, each the JSON of a
``shared.api.OutcomeReport``). It is counted before the heightmap is scored, its
result told in the answer's ``Deictic-Outcome-Result`` header; the canary's rollback
that it may make due runs after the answer has gone (``ServerState.settle``).

The body is parsed here, by hand, so that the encodings share one route and
every refusal has its own kind; the computation is ``ServedModel.answer``. The
answer is written with pydantic's own serializer (``model_dump_json``), once.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from typing import Annotated, Any, NamedTuple

import anyio
import numpy as np
from anyio import CapacityLimiter
from fastapi import APIRouter, Depends, Request, Response
from numpy.typing import NDArray
from pydantic import ValidationError
from starlette.background import BackgroundTask
from starlette.datastructures import UploadFile

from server.deps import Actor, Decoding, Media, PolicyName, Serving, State
from server.errors import error_docs, validation_detail
from server.openapi import ACT_BODY
from server.scoring import ActInput, ServedModel
from server.state_token import StateTokenCodec
from shared.api import (
    MAX_SIDE,
    OUTCOME_RESULT_HEADER,
    RAW_ITEM_BYTES,
    RAW_MEDIA,
    RAW_PREFIX,
    ActRequest,
    ActResponse,
    ActUploadFields,
    ApiError,
    HeightmapDecodeError,
    OutcomeReport,
    decode_heightmap,
    decode_mask,
    decode_mask_upload,
    decode_npy,
    decode_png_mm,
    from_mm,
)
from shared.cleaning import clean_heightmap

router = APIRouter()


def parse_json_act(body: bytes, expect: tuple[int, int]) -> ActInput:
    """An :class:`ActRequest` body; ApiError (validation or a decode kind) if bad.

    ``expect`` is the serving contract's shape, checked before the data is decoded.
    """
    try:
        req = ActRequest.model_validate_json(body)
    except ValidationError as e:
        raise ApiError("validation", validation_detail(e)) from None
    image = decode_heightmap(req.heightmap, expect)
    if req.valid is not None:
        image = clean_heightmap(image, decode_mask(req.valid, expect)).data
    return ActInput(
        image, req.pixel_size, req.origin, req.holding, req.state_token, req.top_k, req.outcome
    )


def decode_upload(raw: bytes, expect: tuple[int, int]) -> NDArray[np.float32]:
    """The heightmap of a multipart file part, told by its first bytes (.npy or PNG).

    Each decoder reads its header's size first and refuses one off ``expect``
    (the serving contract's shape), so no upload is decoded beyond the contract.
    """
    if raw.startswith(b"\x93NUMPY"):
        return decode_npy(raw, expect)
    if raw.startswith(b"\x89PNG"):
        return decode_png_mm(raw, expect)
    raise ApiError("unknown_format", "heightmap file is neither .npy nor PNG")


def decode_upload_parts(
    raw: bytes, mask: bytes | None, expect: tuple[int, int]
) -> NDArray[np.float32]:
    """The heightmap file part, cleaned with the ``valid`` part (.npy or PNG mask) if any."""
    image = decode_upload(raw, expect)
    if mask is None:
        return image
    return clean_heightmap(image, decode_mask_upload(mask, expect)).data


async def parse_multipart_act(
    request: Request, expect: tuple[int, int], limiter: CapacityLimiter
) -> ActInput:
    """An :class:`shared.api.ActUpload` form: one ``heightmap`` file (.npy or PNG), an
    optional ``valid`` mask file (.npy or PNG), fields.

    The file is decoded in a worker thread, at most ``limiter``'s count at once.
    """
    form = await request.form(max_files=2, max_fields=8)
    fields: dict[str, Any] = {}
    files: dict[str, UploadFile] = {}
    for key, value in form.multi_items():
        if key in fields or key in files:
            raise ApiError("validation", f"form field {key!r} given twice")
        if key in ("heightmap", "valid"):
            if not isinstance(value, UploadFile):
                raise ApiError("validation", f"{key} must be a file part")
            files[key] = value
        elif isinstance(value, UploadFile):
            raise ApiError("validation", f"form field {key!r} must not be a file")
        else:
            fields[key] = value
    upload = files.get("heightmap")
    if upload is None:
        raise ApiError("validation", "the heightmap file part is missing")
    try:
        meta = ActUploadFields.model_validate(fields)
    except ValidationError as e:
        raise ApiError("validation", validation_detail(e)) from None
    raw = await upload.read()
    mask = await files["valid"].read() if "valid" in files else None
    image = await anyio.to_thread.run_sync(decode_upload_parts, raw, mask, expect, limiter=limiter)
    origin = (meta.origin_x, meta.origin_y)
    return ActInput(
        image, meta.pixel_size, origin, meta.holding, meta.state_token, meta.top_k, meta.outcome
    )


class RawAct(NamedTuple):
    """A raw body whose headers and length have been checked, its values not yet read."""

    body: bytes
    shape: tuple[int, int]
    dtype: str
    """``float32`` (metres) or ``uint16`` (millimetres)."""
    fields: ActUploadFields

    def decode(self) -> ActInput:
        """The heightmap (finite float32 metres) and fields; ApiError ``non_finite``."""
        h, w = self.shape
        if self.dtype == "uint16":
            image = from_mm(np.frombuffer(self.body, dtype="<u2").reshape(h, w))
        else:
            image = np.frombuffer(self.body, dtype="<f4").reshape(h, w).astype(np.float32)
            if not np.isfinite(image).all():
                bad = int((~np.isfinite(image)).sum())
                raise HeightmapDecodeError(
                    "non_finite", f"heightmap holds {bad} NaN or infinite values"
                )
        f = self.fields
        origin = (f.origin_x, f.origin_y)
        return ActInput(image, f.pixel_size, origin, f.holding, f.state_token, f.top_k, f.outcome)


def _raw_shape(text: str | None) -> tuple[int, int]:
    """(H, W) of a ``Deictic-Shape: H,W`` header; ApiError ``bad_shape`` if absent or off."""
    if text is None:
        raise ApiError("bad_shape", "a raw body needs a Deictic-Shape: H,W header")
    parts = text.replace("x", ",").split(",")
    try:
        dims = tuple(int(p) for p in parts)
    except ValueError:
        raise ApiError("bad_shape", f"Deictic-Shape {text[:40]!r} is not H,W") from None
    if len(dims) != 2 or not all(1 <= d <= MAX_SIDE for d in dims):
        raise ApiError("bad_shape", f"heightmap must be 2-D with sides 1..{MAX_SIDE}, got {dims}")
    return dims[0], dims[1]


def parse_raw_act(body: bytes, headers: Mapping[str, str], expect: tuple[int, int]) -> RawAct:
    """A raw body's ``Deictic-*`` headers and length, checked against ``expect`` (the
    contract's shape) before any value is read; ApiError of its kind if off.

    Cheap (headers and ``len``), so it runs on the event loop.
    """
    fields: dict[str, str] = {}
    for key, value in headers.items():
        if key.startswith(RAW_PREFIX):
            fields[key.removeprefix(RAW_PREFIX).replace("-", "_")] = value
    shape = _raw_shape(fields.pop("shape", None))
    dtype = fields.pop("dtype", "float32")
    item = RAW_ITEM_BYTES.get(dtype)
    if item is None:
        raise ApiError("bad_dtype", f"Deictic-Dtype must be float32 or uint16, not {dtype[:40]!r}")
    try:
        meta = ActUploadFields.model_validate(fields)
    except ValidationError as e:
        raise ApiError("validation", validation_detail(e)) from None
    if not body:
        raise ApiError("empty_body", "the request body is empty")
    h, w = shape
    if len(body) != h * w * item:
        raise ApiError(
            "bad_shape",
            f"shape {h}x{w} needs {h * w * item} bytes of {dtype}, the body has {len(body)}",
        )
    if shape != tuple(expect):
        raise ApiError(
            "contract_mismatch",
            f"heightmap shape {h}x{w} differs from the policy's {expect[0]}x{expect[1]}; "
            "heightmaps are never resampled",
        )
    return RawAct(body, shape, dtype, meta)


class ParsedAct(NamedTuple):
    """A request's body, parsed (or, raw, checked and read in the answer's hop), how
    long that took, and the outcome report it carries."""

    inp: ActInput | Callable[[], ActInput]
    parse_ms: float
    outcome: OutcomeReport | None


async def act_input(
    request: Request, media: Media, policy: Serving, decoding: Decoding
) -> ParsedAct:
    """The body of a /v1/act request on the serving policy's grid: JSON, multipart or raw.

    A dependency: it runs once the policy is known (its grid bounds the decode).
    """
    t0 = time.perf_counter()
    expect = policy.heightmap.shape
    inp: ActInput | Callable[[], ActInput]
    if media == RAW_MEDIA:
        raw = parse_raw_act(await request.body(), request.headers, expect)
        inp, outcome = raw.decode, raw.fields.outcome
    elif media == "multipart/form-data":
        inp = await parse_multipart_act(request, expect, decoding)
        outcome = inp.outcome
    elif media in ("application/json", ""):
        body = await request.body()
        if not body:
            raise ApiError("empty_body", "the request body is empty")
        inp = await anyio.to_thread.run_sync(parse_json_act, body, expect, limiter=decoding)
        outcome = inp.outcome
    else:
        raise ApiError(
            "unsupported_media_type", f"send JSON, multipart or {RAW_MEDIA}, not {media}"
        )
    return ParsedAct(inp, (time.perf_counter() - t0) * 1000.0, outcome)


Parsed = Annotated[ParsedAct, Depends(act_input)]


@router.post(
    "/v1/act",
    summary="best pick/place pose for a heightmap",
    responses=error_docs(
        400,
        401,
        404,
        413,
        422,
        503,
        special={
            409: "state_token from another contract",
            415: "neither JSON, multipart nor octet-stream",
        },
    ),
    openapi_extra=ACT_BODY,
    dependencies=[Actor],
    response_model=ActResponse,
)
async def act(state: State, name: PolicyName, policy: Serving, body: Parsed) -> Response:
    headers: dict[str, str] = {}
    settle = None
    if body.outcome is not None:
        headers[OUTCOME_RESULT_HEADER] = state.report(body.outcome, name)
        settle = BackgroundTask(state.settle, name)
    timing: dict[str, float] = {}
    out = await anyio.to_thread.run_sync(decide, policy, body, state.codec, timing)
    headers["Server-Timing"] = server_timing(timing)
    return Response(
        out.model_dump_json(), media_type="application/json", headers=headers, background=settle
    )


def decide(
    policy: ServedModel, body: ParsedAct, codec: StateTokenCodec, timing: dict[str, float]
) -> ActResponse:
    """The answer to a parsed body (a raw one read first, its time counted in ``parse``), in
    the one worker-thread hop of the request's scoring."""
    t0 = time.perf_counter()
    inp = body.inp() if callable(body.inp) else body.inp
    timing["parse"] = body.parse_ms + (time.perf_counter() - t0) * 1000.0
    return policy.answer(inp, codec, timing)


def server_timing(parts: dict[str, float]) -> str:
    """A ``Server-Timing`` header (W3C): each part of the request's handling, in ms.

    ``parse`` (body read, JSON or multipart, base64 and heightmap decode, the cleaning
    step when a mask came with it), ``forward``
    (the Q of every action, waits for the inference gate or a batch included) and
    ``answer`` (contract check, state token, top-k, footprint z, minting); what a
    client measures beyond their sum is HTTP, routing and the response's JSON.
    """
    return ", ".join(f"{name};dur={ms:.2f}" for name, ms in parts.items())
