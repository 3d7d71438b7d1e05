"""The policy server's wire format: request/response models and heightmap codecs.

Shared by the server (``server/``) and its clients (the UR5 client, the learner's
checkpoint push), so it imports neither torch nor the server. Frames and units
follow docs/contracts.md: x, y, z in metres in the workspace frame, theta in
radians counter-clockwise about z; a heightmap is float32 metres above the
table, row 0 the far edge (+y), columns along +x, ``origin`` the workspace
(x, y) of the centre of pixel (0, 0).

A heightmap travels in JSON as base64 of its little-endian float32 bytes, row
major, with its shape; in a multipart upload as a ``.npy`` file or a 16-bit
PNG in millimetres. A validity mask may travel with it (``valid``: base64 of
one uint8 per cell in JSON; a ``.npy`` bool/uint8 array or an 8-bit PNG in a
multipart upload; nonzero is observed). With a mask the server cleans the map
(``shared.cleaning``) before scoring it; without one a 0 cell reads as table.

A request may also report how the cell's previous episode ended (an
:class:`OutcomeReport`: the JSON field ``outcome``, a raw body's header
``Deictic-Outcome``), which the server counts toward that version's live
record (:class:`LiveRecord`, in ``GET /v1/policy``) and its canary.
"""

from __future__ import annotations

import base64
import binascii
import io
import math
import re
import zlib
from typing import Any, Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field, Json

from shared.heightmap import Heightmap, HeightmapContract

MAX_TOP_K = 32
"""Most ranked actions one /v1/act call returns."""
MAX_SIDE = 4096
"""Largest heightmap side the wire format accepts (the policy's contract decides)."""
POLICY_NAME = r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$"
"""A policy's name (``?policy=NAME``): also its store subdirectory, so no path separators."""
PNG_SCALE = 1000.0
"""16-bit PNG heightmaps hold millimetres: metres = value / PNG_SCALE."""
VERSION_DIGEST = r"^[0-9a-f]{16}$"
"""A policy version as the server names it (``policy_version``: a sha256 prefix)."""
EPISODE_ID = r"^[A-Za-z0-9][A-Za-z0-9._:/-]{0,127}$"
"""An episode's id in an outcome report: unique over the cell's runs (e.g.
``cell-1/20270105T101500/17``), and safe in a header."""

Effector = Literal["pick", "place"]
LabelSource = Literal["judge", "operator"]
"""Who labelled an episode's success: the cell's automatic check (``judge``: task ground
truth in the twin, the cell's own check on the arm) or a person (``operator``)."""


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

    Kinds: bad_base64, bad_shape, bad_npy, bad_png, bad_dtype, non_finite, and
    contract_mismatch when a decoder is told the contract's shape and the
    payload's header declares another.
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


class MaskPayload(_Strict):
    """A validity mask as JSON: base64 of one uint8 per cell (nonzero: observed), row major."""

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    data: str = Field(description="base64 (standard alphabet, padded) of H*W uint8 values")
    shape: tuple[int, int] = Field(description="(H, W): the heightmap's")


class OutcomeReport(_Strict):
    """How one of the cell's episodes ended: sent with the next ``POST /v1/act`` (JSON field
    ``outcome``, raw header ``Deictic-Outcome``) or to ``POST /v1/outcome``.

    The server counts it toward the version's live record (``GET /v1/policy``), once per
    episode id: the same report sent again is a no-op.
    """

    model_config = ConfigDict(extra="forbid", allow_inf_nan=False, strict=True)

    episode: str = Field(
        pattern=EPISODE_ID,
        description="the episode's id, unique over the cell's runs: 1 to 128 characters of "
        "A-Z a-z 0-9 . _ : / -, starting with a letter or digit",
    )
    policy_version: str = Field(
        pattern=VERSION_DIGEST,
        description="the policy_version of the answers the episode executed (of its last "
        "one, if a swap came mid-episode)",
    )
    success: bool = Field(description="whether the episode reached its goal")
    label_source: LabelSource = Field(
        description="who judged it: judge (the cell's automatic check) or operator (a person)"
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
    valid: MaskPayload | None = Field(
        None,
        description="which cells were observed (nonzero) and which are unknown (0); when "
        "given, the server cleans the heightmap first (outliers and flying pixels out, "
        "holes filled: shared.cleaning). Without it a 0 cell reads as table",
    )
    outcome: OutcomeReport | None = Field(
        None,
        description="how the cell's previous episode ended, if not reported yet (counted "
        "once per episode id toward that version's live record)",
    )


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
    outcome: Json[OutcomeReport] | None = Field(
        None,
        description="the JSON of an OutcomeReport: how the cell's previous episode ended "
        "(a form field; header Deictic-Outcome of a raw body)",
    )


class ActUpload(ActUploadFields):
    """The whole multipart form, for the OpenAPI schema."""

    heightmap: bytes = Field(description=".npy (float32 metres) or 16-bit PNG (millimetres)")
    valid: bytes | None = Field(
        None,
        description="optional validity mask: .npy (bool or uint8) or 8-bit greyscale PNG, "
        "nonzero observed; when given the server cleans the heightmap first (shared.cleaning), "
        "without it a 0 cell reads as table",
    )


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
    refined: bool = Field(
        default=False,
        description="the pose lies between lattice poses: the server's local search of Q' "
        "about lattice action index found it (docs/server.md, refinement)",
    )
    offset: tuple[float, float, float] = Field(
        default=(0.0, 0.0, 0.0),
        description="(dx, dy, dtheta) in metres and radians from lattice action index's pose "
        "to the pose that was scored (theta before it is folded into [0, pi)); zero unless "
        "refined. A learner learns a cell's step at this pose (docs/server.md, refinement)",
    )


class ActResponse(ActionChoice):
    """``POST /v1/act``: the best action, and the ``top_k`` best in order."""

    policy_version: str = Field(description="content digest of the checkpoint that answered")
    top_k: list[ActionChoice] = Field(description="the best actions, best first (top_k of them)")


CanaryState = Literal["watching", "rollback_due", "passed", "unjudged", "rolled_back", "replaced"]
"""Where a new version's canary stands (docs/server.md, canary): compared with the version
before it (``watching``), found worse and about to be rolled back (``rollback_due``), through
its window without being found worse (``passed``; ``unjudged`` when the version before had
too few outcomes to compare with), rolled back by the canary (``rolled_back``), or ended
before a decision by an upload or a management rollback (``replaced``)."""


class CanaryVerdict(_Strict):
    """The canary's comparison of a new version with the one it replaced."""

    state: CanaryState
    baseline: str = Field(description="the version it is compared with (the one it replaced)")
    episodes: int = Field(description="its outcomes counted since it began to serve")
    successes: int
    baseline_episodes: int = Field(
        description="the baseline's outcomes the last test compared with (its last window)"
    )
    baseline_successes: int
    p_value: float | None = Field(
        description="one-sided Fisher exact p of 'worse than the baseline' at the last test "
        "(null before the first)"
    )
    reason: str | None = Field(description="why it was rolled back or ended, if it was")
    decided_at: float | None = Field(description="unix time of the decision, if made")


class LiveRecord(_Strict):
    """A version's success on the cell, from the outcomes reported for it."""

    version: str
    episodes: int = Field(description="episodes reported for this version (each id once)")
    successes: int
    rate: float | None = Field(description="successes / episodes (null without episodes)")
    interval: tuple[float, float] = Field(description="Wilson 95% interval of the rate")
    recent_episodes: int = Field(description="episodes in its last window (canary_window)")
    recent_successes: int
    labels: dict[str, int] = Field(description="episodes by label source (judge, operator)")
    canary: CanaryVerdict | None = Field(
        description="the canary's comparison with the version it replaced; null for a "
        "version that was not compared (the first, a restored one, canary off)"
    )


class CanaryRollback(_Strict):
    """A rollback the canary made, and why."""

    from_version: str = Field(description="the version found worse, no longer serving")
    to_version: str = Field(description="the version that serves again")
    reason: str
    at: float = Field(description="unix time of the rollback")


class OutcomeReceipt(_Strict):
    """``POST /v1/outcome``: what became of the report, and the version's record after it."""

    result: Literal["counted", "duplicate", "unknown_version"] = Field(
        description="counted; duplicate (that episode id was counted before: nothing "
        "changed); unknown_version (this server keeps no record of that version: ignored)"
    )
    record: LiveRecord | None = Field(description="the version's live record (null if unknown)")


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
    card: dict[str, Any] | None = Field(
        default=None,
        description="model card of a shipped policy (task, stage, recipe, seed, training "
        "command, code version, held-out success with its interval); null for others",
    )
    refine: str = Field(
        default="off",
        description="the local search /v1/act runs between lattice poses: 'off' or "
        "CANDIDATESxOFFSETSxTURNS (docs/server.md, refinement)",
    )
    live: list[LiveRecord] = Field(
        default_factory=list,
        description="each version's live record from the cell's outcome reports: the "
        "serving one (last) and those served before it, no longer served included",
    )
    canary_rollback: CanaryRollback | None = Field(
        default=None, description="the last rollback the canary made, and why (null: none)"
    )


class PolicyList(_Strict):
    """``GET /v1/policies``: every serving policy by name, and the one requests naming none get."""

    default: str = Field(description="the policy of requests that name none")
    policies: dict[str, PolicyInfo] = Field(
        description="each policy that serves now, by name (the default too, once loaded)"
    )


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


def _check_sides(shape: tuple[int, ...], expect: tuple[int, int] | None) -> tuple[int, int]:
    """``shape`` as (H, W) if it is one the wire accepts and ``expect`` (the contract) allows."""
    if len(shape) != 2 or not all(1 <= s <= MAX_SIDE for s in shape):
        raise HeightmapDecodeError(
            "bad_shape", f"heightmap must be 2-D with sides 1..{MAX_SIDE}, got {tuple(shape)}"
        )
    h, w = int(shape[0]), int(shape[1])
    if expect is not None and (h, w) != tuple(expect):
        raise HeightmapDecodeError(
            "contract_mismatch",
            f"heightmap shape {h}x{w} differs from the policy's {expect[0]}x{expect[1]}; "
            "heightmaps are never resampled",
        )
    return h, w


def _check_array(arr: NDArray[Any]) -> NDArray[np.float32]:
    _check_sides(arr.shape, None)
    out = np.array(arr, dtype=np.float32, order="C", copy=True)  # writable, for torch
    if not np.isfinite(out).all():
        bad = int((~np.isfinite(out)).sum())
        raise HeightmapDecodeError("non_finite", f"heightmap holds {bad} NaN or infinite values")
    return out


def decode_heightmap(
    payload: HeightmapPayload, expect: tuple[int, int] | None = None
) -> NDArray[np.float32]:
    """The (H, W) float32 array of a JSON payload, or HeightmapDecodeError.

    The base64 is no larger than the request body; the shape, the data's length
    and ``expect`` (the contract's shape, if given) are checked before an array is made.
    """
    h, w = _check_sides(payload.shape, None)
    try:
        raw = base64.b64decode(payload.data, validate=True)
    except (binascii.Error, ValueError) as e:
        raise HeightmapDecodeError("bad_base64", f"heightmap data is not base64: {e}") from None
    if len(raw) != h * w * 4:
        raise HeightmapDecodeError(
            "bad_shape",
            f"shape {h}x{w} needs {h * w * 4} bytes of float32, the data has {len(raw)}",
        )
    _check_sides((h, w), expect)
    return _check_array(np.frombuffer(raw, dtype="<f4").reshape(h, w))


def encode_npy(data: NDArray[np.floating]) -> bytes:
    """``.npy`` bytes of a float32 heightmap (for multipart uploads)."""
    buf = io.BytesIO()
    np.save(buf, np.asarray(data, dtype=np.float32), allow_pickle=False)
    return buf.getvalue()


NPY_HEADER_BYTES = 4096
"""Longest ``.npy`` header read (np.save writes about 128 bytes for a 2-D array)."""
_NPY_ITEM = (
    r"'(descr|fortran_order|shape)'\s*:\s*"
    r"('[<>|=]?[a-zA-Z]\d{0,2}'|True|False|\((?:\s*\d{1,12}\s*,)*\s*(?:\d{1,12}\s*)?\))"
)
_NPY_DICT = re.compile(rf"\{{\s*{_NPY_ITEM}(?:\s*,\s*{_NPY_ITEM})*\s*,?\s*\}}\s*")
_NPY_ITEMS = re.compile(_NPY_ITEM)


class NpyHeader(NamedTuple):
    """What a ``.npy`` header declares, and where its data starts."""

    dtype: np.dtype[Any]
    fortran: bool
    shape: tuple[int, ...]
    offset: int


def npy_header(raw: bytes) -> NpyHeader:
    """Parse a ``.npy`` header (format 1.0 to 3.0) without numpy's literal evaluator.

    Only the dictionary np.save writes is read: the keys descr (a simple type
    string), fortran_order and shape (a tuple of integers), each once. Anything
    else is HeightmapDecodeError ``bad_npy``; nothing is allocated for the data.
    """
    magic, version = raw[:6], raw[6:8]
    if magic != b"\x93NUMPY" or version not in (b"\x01\x00", b"\x02\x00", b"\x03\x00"):
        raise HeightmapDecodeError("bad_npy", "not a .npy file of format 1.0 to 3.0")
    width = 2 if version == b"\x01\x00" else 4
    start = 8 + width
    size = int.from_bytes(raw[8:start], "little")
    text = raw[start : start + size].decode("latin1")
    if len(raw) < start or size > NPY_HEADER_BYTES or len(text) != size:
        raise HeightmapDecodeError("bad_npy", f".npy header of {size} bytes is cut or too long")
    if _NPY_DICT.fullmatch(text) is None:
        raise HeightmapDecodeError(
            "bad_npy", "the .npy header is not the dictionary np.save writes"
        )
    items = {m[1]: m[2] for m in _NPY_ITEMS.finditer(text)}
    if len(items) != 3 or len(_NPY_ITEMS.findall(text)) != 3:
        raise HeightmapDecodeError(
            "bad_npy", "the .npy header must name descr, fortran_order, shape"
        )
    descr, fortran, shape = items["descr"], items["fortran_order"], items["shape"]
    if descr[0] != "'" or fortran not in ("True", "False") or shape[0] != "(":
        raise HeightmapDecodeError("bad_npy", "the .npy header's values have the wrong types")
    try:
        dtype = np.dtype(descr.strip("'"))
    except (TypeError, ValueError):
        raise HeightmapDecodeError("bad_npy", f".npy dtype {descr} is unknown") from None
    dims = tuple(int(d) for d in shape.strip("()").split(",") if d.strip())
    return NpyHeader(dtype, fortran == "True", dims, start + size)


def decode_npy(raw: bytes, expect: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """A ``.npy`` upload (float32 or float64 metres), never unpickled.

    The header is parsed first (:func:`npy_header`); its dtype, shape and
    ``expect`` (the contract's shape) are checked, and the data's length against
    them, before any array is made.
    """
    head = npy_header(raw)
    dtype = head.dtype
    if dtype.hasobject:
        raise HeightmapDecodeError("bad_npy", "object (pickled) .npy arrays are refused")
    if dtype.kind != "f" or dtype.itemsize not in (4, 8):
        raise HeightmapDecodeError(
            "bad_dtype", f".npy heightmap must be float32 (or float64) metres, got {dtype}"
        )
    h, w = _check_sides(head.shape, expect)
    need = h * w * dtype.itemsize
    if len(raw) - head.offset != need:
        raise HeightmapDecodeError(
            "bad_npy", f".npy data holds {len(raw) - head.offset} bytes, its header declares {need}"
        )
    arr = np.frombuffer(raw, dtype=dtype, count=h * w, offset=head.offset)
    return _check_array(arr.reshape((h, w), order="F" if head.fortran else "C"))


def to_mm(data: NDArray[np.floating]) -> NDArray[np.uint16]:
    """A heightmap in metres as whole millimetres, clipped to 0..65.535 m (the 16-bit PNG
    and raw ``uint16`` bodies)."""
    mm = np.clip(np.rint(np.asarray(data, dtype=np.float64) * PNG_SCALE), 0, 65535)
    return mm.astype(np.uint16)


def from_mm(mm: NDArray[np.integer]) -> NDArray[np.float32]:
    """Millimetres back to float32 metres (:func:`to_mm`'s inverse, to the millimetre)."""
    return np.asarray(mm).astype(np.float32) / np.float32(PNG_SCALE)


def encode_png_mm(data: NDArray[np.floating]) -> bytes:
    """A 16-bit greyscale PNG of a heightmap in millimetres (clipped to 0..65.535 m)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(to_mm(data)).save(buf, format="PNG")
    return buf.getvalue()


PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def png_header(raw: bytes) -> tuple[int, int, int, int]:
    """(height, width, bit depth, colour type) from a PNG's IHDR chunk, CRC checked.

    Reads 33 bytes and decodes nothing; HeightmapDecodeError ``bad_png`` if they
    are not a PNG signature and a well-formed IHDR.
    """
    ihdr = raw[8:33]
    if raw[:8] != PNG_SIGNATURE or len(ihdr) != 25 or ihdr[:8] != b"\x00\x00\x00\x0dIHDR":
        raise HeightmapDecodeError("bad_png", "unreadable PNG: no IHDR chunk after the signature")
    if zlib.crc32(ihdr[4:21]) != int.from_bytes(ihdr[21:25], "big"):
        raise HeightmapDecodeError("bad_png", "unreadable PNG: IHDR checksum mismatch")
    w, h = int.from_bytes(ihdr[8:12], "big"), int.from_bytes(ihdr[12:16], "big")
    return h, w, ihdr[16], ihdr[17]


def decode_png_mm(raw: bytes, expect: tuple[int, int] | None = None) -> NDArray[np.float32]:
    """Metres from a 16-bit greyscale PNG in millimetres, or HeightmapDecodeError.

    The IHDR's size, bit depth and colour type, and ``expect`` (the contract's
    shape), are checked before Pillow sees the file, so nothing larger than the
    contract is ever decompressed.
    """
    from PIL import Image, UnidentifiedImageError

    h, w, depth, colour = png_header(raw)
    if (depth, colour) != (16, 0):
        raise HeightmapDecodeError(
            "bad_dtype",
            f"PNG heightmap must be 16-bit greyscale, got {depth}-bit colour type {colour}",
        )
    _check_sides((h, w), expect)
    try:
        with Image.open(io.BytesIO(raw), formats=["PNG"]) as im:
            if im.size != (w, h) or im.mode not in ("I;16", "I;16B", "I;16L", "I"):
                raise HeightmapDecodeError("bad_png", "unreadable PNG: IHDR and image disagree")
            im.load()
            arr = np.array(im)
    except HeightmapDecodeError:
        raise
    except (
        UnidentifiedImageError,
        Image.DecompressionBombError,
        OSError,
        SyntaxError,
        ValueError,
        EOFError,
        zlib.error,
    ) as e:
        raise HeightmapDecodeError("bad_png", f"unreadable PNG: {e}") from None
    return _check_array(from_mm(arr))


def encode_mask(valid: NDArray[np.bool_]) -> MaskPayload:
    """The JSON payload of a (H, W) validity mask."""
    arr = np.ascontiguousarray(np.asarray(valid, dtype=bool).astype(np.uint8))
    if arr.ndim != 2:
        raise ValueError(f"mask must be 2-D, got shape {arr.shape}")
    h, w = arr.shape
    return MaskPayload(data=base64.b64encode(arr.tobytes()).decode("ascii"), shape=(h, w))


def decode_mask(payload: MaskPayload, expect: tuple[int, int]) -> NDArray[np.bool_]:
    """The (H, W) bool mask of a JSON payload on the heightmap's ``expect`` shape."""
    h, w = _check_sides(payload.shape, expect)
    try:
        raw = base64.b64decode(payload.data, validate=True)
    except (binascii.Error, ValueError) as e:
        raise HeightmapDecodeError("bad_base64", f"mask data is not base64: {e}") from None
    if len(raw) != h * w:
        raise HeightmapDecodeError(
            "bad_shape", f"mask shape {h}x{w} needs {h * w} bytes, the data has {len(raw)}"
        )
    return np.frombuffer(raw, dtype=np.uint8).reshape(h, w) != 0


def decode_mask_upload(raw: bytes, expect: tuple[int, int]) -> NDArray[np.bool_]:
    """A multipart mask part: ``.npy`` (bool or uint8) or an 8-bit greyscale PNG."""
    if raw.startswith(b"\x93NUMPY"):
        head = npy_header(raw)
        if head.dtype.hasobject or head.dtype.kind not in "bu" or head.dtype.itemsize != 1:
            raise HeightmapDecodeError(
                "bad_dtype", f".npy mask must be bool or uint8, got {head.dtype}"
            )
        h, w = _check_sides(head.shape, expect)
        if len(raw) - head.offset != h * w:
            raise HeightmapDecodeError("bad_npy", ".npy mask data does not match its header")
        arr = np.frombuffer(raw, dtype=np.uint8, count=h * w, offset=head.offset)
        return arr.reshape((h, w), order="F" if head.fortran else "C") != 0
    if raw.startswith(PNG_SIGNATURE):
        from PIL import Image, UnidentifiedImageError

        h, w, depth, colour = png_header(raw)
        if (depth, colour) not in ((8, 0), (1, 0)):
            raise HeightmapDecodeError(
                "bad_dtype", f"PNG mask must be 8- or 1-bit greyscale, got {depth}-bit {colour}"
            )
        _check_sides((h, w), expect)
        try:
            with Image.open(io.BytesIO(raw), formats=["PNG"]) as im:
                im.load()
                arr = np.array(im)
        except (UnidentifiedImageError, OSError, SyntaxError, ValueError, zlib.error) as e:
            raise HeightmapDecodeError("bad_png", f"unreadable PNG mask: {e}") from None
        if arr.shape != (h, w):
            raise HeightmapDecodeError("bad_png", "unreadable PNG mask: IHDR and image disagree")
        return arr != 0
    raise ApiError("unknown_format", "mask file is neither .npy nor PNG")


def encode_mask_png(valid: NDArray[np.bool_]) -> bytes:
    """An 8-bit greyscale PNG of a validity mask (255 observed, 0 unknown)."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(valid, dtype=bool).astype(np.uint8) * 255).save(buf, format="PNG")
    return buf.getvalue()


RAW_MEDIA = "application/octet-stream"
"""Media type of a raw /v1/act body: the heightmap's values, row major, nothing else."""
RAW_PREFIX = "deictic-"
"""Prefix of the headers that carry a raw body's other fields (``Deictic-Pixel-Size``...)."""
RawDtype = Literal["float32", "uint16"]
"""Element type of a raw body: little-endian float32 metres, or uint16 millimetres (the PNG's
scale, 1 mm steps up to 65.535 m)."""
RAW_ITEM_BYTES: dict[str, int] = {"float32": 4, "uint16": 2}
"""Bytes per value of each raw element type."""
RAW_TOKEN_BYTES = 8192
"""Longest state token ``ApiClient.act`` puts in a header; a longer one goes as JSON (an HTTP
server's header limit is often 8 to 16 kB)."""
OUTCOME_HEADER = "Deictic-Outcome"
"""Header of a raw /v1/act body that carries an :class:`OutcomeReport` as JSON."""
OUTCOME_RESULT_HEADER = "Deictic-Outcome-Result"
"""Header of a /v1/act answer that says what became of the request's outcome report
(an :class:`OutcomeReceipt` result)."""


def raw_act_request(
    data: NDArray[np.floating],
    pixel_size: float,
    origin: tuple[float, float],
    holding: bool,
    state_token: str | None = None,
    top_k: int = 1,
    dtype: RawDtype = "float32",
    outcome: OutcomeReport | None = None,
) -> tuple[bytes, dict[str, str]]:
    """The raw ``POST /v1/act`` body of a (H, W) heightmap in metres, and its headers.

    The body is H*W little-endian values, row major; the headers give the
    media type, ``Deictic-Shape: H,W``, ``Deictic-Dtype`` and the fields of
    :class:`shared.api.ActUploadFields` (``Deictic-Pixel-Size``, ``Deictic-Origin-X``,
    ``Deictic-Origin-Y``, ``Deictic-Holding``, ``Deictic-Top-K``, ``Deictic-State-Token``),
    and ``Deictic-Outcome``, the JSON of ``outcome``, when given.
    Floats are written as ``repr``, which reads back exactly.
    """
    if not (math.isfinite(pixel_size) and pixel_size > 0):
        raise ValueError(f"pixel_size must be positive and finite, got {pixel_size}")
    arr = np.asarray(data)
    if arr.ndim != 2:
        raise ValueError(f"heightmap must be 2-D, got shape {arr.shape}")
    if dtype == "float32":
        raw = np.ascontiguousarray(arr, dtype="<f4").tobytes()
    else:
        raw = np.ascontiguousarray(to_mm(arr), dtype="<u2").tobytes()
    h, w = arr.shape
    headers = {
        "Content-Type": RAW_MEDIA,
        "Deictic-Shape": f"{h},{w}",
        "Deictic-Dtype": dtype,
        "Deictic-Pixel-Size": repr(float(pixel_size)),
        "Deictic-Origin-X": repr(float(origin[0])),
        "Deictic-Origin-Y": repr(float(origin[1])),
        "Deictic-Holding": "true" if holding else "false",
        "Deictic-Top-K": str(int(top_k)),
    }
    if state_token is not None:
        headers["Deictic-State-Token"] = state_token
    if outcome is not None:
        headers[OUTCOME_HEADER] = outcome.model_dump_json()
    return raw, headers


def act_request(
    data: NDArray[np.floating],
    pixel_size: float,
    origin: tuple[float, float],
    holding: bool,
    state_token: str | None = None,
    top_k: int = 1,
    valid: NDArray[np.bool_] | None = None,
    outcome: OutcomeReport | None = None,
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
        valid=None if valid is None else encode_mask(valid),
        outcome=outcome,
    )


def heightmap_request(
    hm: Heightmap,
    holding: bool,
    state_token: str | None = None,
    top_k: int = 1,
    valid: NDArray[np.bool_] | None = None,
    outcome: OutcomeReport | None = None,
) -> ActRequest:
    """An :class:`ActRequest` for a :class:`shared.heightmap.Heightmap` (and its mask, and
    the previous episode's outcome)."""
    return act_request(
        hm.data, hm.pixel_size, hm.origin, holding, state_token, top_k, valid, outcome
    )
