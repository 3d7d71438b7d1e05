"""The policy server's wire format: request/response models and heightmap codecs.

Shared by the server (``server/``) and its clients (the UR5 client, the learner's
checkpoint push), so it imports neither torch nor the server. Frames and units
follow docs/contracts.md: x, y, z in metres in the workspace frame, theta in
radians counter-clockwise about z; a heightmap is float32 metres above the
table, row 0 the far edge (+y), columns along +x, ``origin`` the workspace
(x, y) of the centre of pixel (0, 0).

A heightmap travels in JSON as base64 of its little-endian float32 bytes, row
major, with its shape; in a multipart upload as a ``.npy`` file or a 16-bit
PNG in millimetres.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from shared.heightmap import Heightmap, HeightmapContract

MAX_TOP_K = 32
"""Most ranked actions one /v1/act call returns."""
MAX_SIDE = 4096
"""Largest heightmap side the wire format accepts (the policy's contract decides)."""
PNG_SCALE = 1000.0
"""16-bit PNG heightmaps hold millimetres: metres = value / PNG_SCALE."""

Effector = Literal["pick", "place"]


class ApiError(ValueError):
    """A refusal of the policy API: answered as ``{"error": kind, "detail": detail}``.

    The base of every error the server turns into an answer; the status each
    kind gets is in the server's one table (``server.errors.STATUS``).
    """

    def __init__(self, kind: str, detail: Any) -> None:
        super().__init__(detail)
        self.kind = kind
        """Machine-readable error kind, e.g. ``contract_mismatch``."""
        self.detail = detail
        """Human-readable detail (a string, or pydantic's error list)."""


class HeightmapDecodeError(ApiError):
    """A heightmap payload that cannot be turned into a finite float32 (H, W) array.

    Kinds: bad_base64, bad_shape, bad_npy, bad_png, bad_dtype, non_finite.
    """


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", allow_inf_nan=False)


class HeightmapPayload(_Strict):
    """A heightmap as JSON: base64 of little-endian float32 bytes, row major, and its shape."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    data: str = Field(description="base64 (standard alphabet, padded) of H*W float32 LE values")
    shape: tuple[int, int] = Field(description="(H, W) in pixels; each side 1..4096")
    dtype: Literal["float32"] = Field(
        "float32", description="element type; only little-endian float32 is accepted"
    )


class ActRequest(_Strict):
    """``POST /v1/act`` (JSON): the scene, the gripper state and the history token."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    heightmap: HeightmapPayload
    pixel_size: float = Field(gt=0, description="metres per pixel; must equal the policy's")
    origin: tuple[float, float] = Field(
        description="workspace (x, y) in metres of the centre of pixel (0, 0); must equal the "
        "policy's"
    )
    holding: bool = Field(
        description="gripper state theta_t: true when the gripper holds an object"
    )
    state_token: str | None = Field(
        None,
        max_length=65536,
        description="the state_token of the previous response, sent back unchanged "
        "(needed while holding with a k = 2 policy; gives place heights their clearance)",
    )
    top_k: int = Field(1, ge=1, le=MAX_TOP_K, description="how many ranked actions to return")


class ActUploadFields(_Strict):
    """``POST /v1/act`` (multipart/form-data): the form fields beside the ``heightmap`` file.

    The file part ``heightmap`` is a ``.npy`` array (float32 metres) or a 16-bit
    greyscale PNG in millimetres; the format is told by its first bytes.
    """

    pixel_size: float = Field(gt=0, description="metres per pixel; must equal the policy's")
    origin_x: float = Field(description="workspace x in metres of the centre of pixel (0, 0)")
    origin_y: float = Field(description="workspace y in metres of the centre of pixel (0, 0)")
    holding: bool = Field(description="gripper state: true when the gripper holds an object")
    state_token: str | None = Field(None, max_length=65536)
    top_k: int = Field(1, ge=1, le=MAX_TOP_K)


class ActUpload(ActUploadFields):
    """The whole multipart form, for the OpenAPI schema."""

    heightmap: bytes = Field(description=".npy (float32 metres) or 16-bit PNG (millimetres)")


class ActionChoice(_Strict):
    """One scored lattice action, posed in the workspace frame."""

    action: Effector
    x: float = Field(description="metres, workspace frame")
    y: float = Field(description="metres, workspace frame")
    z: float = Field(description="TCP height in metres at which to close (pick) or open (place)")
    theta: float = Field(description="jaw closing axis, radians CCW about z, in [0, pi)")
    q: float = Field(description="the policy's Q-value of this action")
    index: int = Field(description="lattice index of the action")
    state_token: str = Field(description="send this back with the next request if you execute it")


class ActResponse(ActionChoice):
    """``POST /v1/act``: the best action, and the ``top_k`` best in order."""

    policy_version: str = Field(description="content digest of the checkpoint that answered")
    top_k: list[ActionChoice] = Field(description="the best actions, best first (top_k of them)")


class PolicyInfo(_Strict):
    """``GET /v1/policy``: what is serving now."""

    version: str = Field(description="content digest (sha256 prefix) of the checkpoint file")
    serial: int = Field(description="load number on this server: 1, 2, ...")
    evaluation: Literal["dense", "crop-and-batch", "flat"] = Field(
        description="how /v1/act scores the lattice: exact dense convolution, or the fallback"
    )
    evaluation_note: str
    algo: str
    task: str
    task_options: dict[str, Any]
    k: int
    crop_size: int
    n_actions: int
    n_positions: int
    n_orientations: int
    effectors: list[str]
    heightmap: HeightmapContract
    step: int
    episodes: int
    code_version: str
    loaded_at: float = Field(description="unix time the version was loaded")
    history: list[str] = Field(description="kept versions, oldest first; the last is serving")


class ErrorBody(BaseModel):
    """Every 4xx/5xx answer: a machine-readable kind and a human-readable detail."""

    error: str
    detail: Any


def encode_heightmap(data: NDArray[np.floating]) -> HeightmapPayload:
    """The JSON payload of a (H, W) heightmap in metres."""
    arr = np.ascontiguousarray(np.asarray(data, dtype="<f4"))
    if arr.ndim != 2:
        raise ValueError(f"heightmap must be 2-D, got shape {arr.shape}")
    h, w = arr.shape
    return HeightmapPayload(
        data=base64.b64encode(arr.tobytes()).decode("ascii"), shape=(h, w), dtype="float32"
    )


def _check_array(arr: NDArray[Any]) -> NDArray[np.float32]:
    if arr.ndim != 2 or not (1 <= arr.shape[0] <= MAX_SIDE and 1 <= arr.shape[1] <= MAX_SIDE):
        raise HeightmapDecodeError(
            "bad_shape", f"heightmap must be 2-D with sides 1..{MAX_SIDE}, got {arr.shape}"
        )
    out = np.array(arr, dtype=np.float32, order="C", copy=True)  # writable, for torch
    if not np.isfinite(out).all():
        bad = int((~np.isfinite(out)).sum())
        raise HeightmapDecodeError("non_finite", f"heightmap holds {bad} NaN or infinite values")
    return out


def decode_heightmap(payload: HeightmapPayload) -> NDArray[np.float32]:
    """The (H, W) float32 array of a JSON payload, or HeightmapDecodeError."""
    try:
        raw = base64.b64decode(payload.data, validate=True)
    except (binascii.Error, ValueError) as e:
        raise HeightmapDecodeError("bad_base64", f"heightmap data is not base64: {e}") from None
    h, w = payload.shape
    if not (1 <= h <= MAX_SIDE and 1 <= w <= MAX_SIDE):
        raise HeightmapDecodeError("bad_shape", f"shape sides must be 1..{MAX_SIDE}, got {(h, w)}")
    if len(raw) != h * w * 4:
        raise HeightmapDecodeError(
            "bad_shape",
            f"shape {h}x{w} needs {h * w * 4} bytes of float32, the data has {len(raw)}",
        )
    return _check_array(np.frombuffer(raw, dtype="<f4").reshape(h, w))


def encode_npy(data: NDArray[np.floating]) -> bytes:
    """``.npy`` bytes of a float32 heightmap (for multipart uploads)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(data, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


def decode_npy(raw: bytes) -> NDArray[np.float32]:
    """A ``.npy`` upload (float32 or float64 metres), never unpickled."""
    try:
        arr = np.load(io.BytesIO(raw), allow_pickle=False)
    except (ValueError, OSError, EOFError) as e:
        raise HeightmapDecodeError("bad_npy", f"not a readable .npy array: {e}") from None
    if not isinstance(arr, np.ndarray):
        raise HeightmapDecodeError("bad_npy", "a .npy file holding one array is expected")
    if arr.dtype not in (np.float32, np.float64):
        raise HeightmapDecodeError(
            "bad_dtype", f".npy heightmap must be float32 (or float64) metres, got {arr.dtype}"
        )
    return _check_array(arr)


def encode_png_mm(data: NDArray[np.floating]) -> bytes:
    """A 16-bit greyscale PNG of a heightmap in millimetres (clipped to 0..65.535 m)."""
    from PIL import Image

    mm = np.clip(np.rint(np.asarray(data, dtype=np.float64) * PNG_SCALE), 0, 65535)
    buf = io.BytesIO()
    Image.fromarray(mm.astype(np.uint16)).save(buf, format="PNG")
    return buf.getvalue()


def decode_png_mm(raw: bytes) -> NDArray[np.float32]:
    """Metres from a 16-bit greyscale PNG in millimetres, or HeightmapDecodeError."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(raw)) as im:
            if im.format != "PNG":
                raise HeightmapDecodeError("bad_png", f"expected a PNG, got {im.format}")
            if im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise HeightmapDecodeError(
                    "bad_dtype", f"PNG heightmap must be 16-bit greyscale, got mode {im.mode}"
                )
            im.load()
            arr = np.array(im)
    except HeightmapDecodeError:
        raise
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError, EOFError) as e:
        raise HeightmapDecodeError("bad_png", f"unreadable PNG: {e}") from None
    return _check_array(arr.astype(np.float32) / np.float32(PNG_SCALE))


def act_request(
    data: NDArray[np.floating],
    pixel_size: float,
    origin: tuple[float, float],
    holding: bool,
    state_token: str | None = None,
    top_k: int = 1,
) -> ActRequest:
    """An :class:`ActRequest` for a numpy heightmap (metres, docs/contracts.md grid)."""
    if not (math.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"pixel_size must be positive and finite, got {pixel_size}")
    return ActRequest(
        heightmap=encode_heightmap(data),
        pixel_size=float(pixel_size),
        origin=(float(origin[0]), float(origin[1])),
        holding=bool(holding),
        state_token=state_token,
        top_k=top_k,
    )


def heightmap_request(
    hm: Heightmap, holding: bool, state_token: str | None = None, top_k: int = 1
) -> ActRequest:
    """An :class:`ActRequest` for a :class:`shared.heightmap.Heightmap`."""
    return act_request(hm.data, hm.pixel_size, hm.origin, holding, state_token, top_k)
