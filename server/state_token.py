"""Stateless history for the policy server: an HMAC-signed token the client carries.

f_k(s) (Eq. 3) needs, for k = 2, the patch of the pick that filled the hand,
and a place needs to know how far the held object reaches below the TCP. The
server computes both when it answers and returns them in an opaque token; the
client sends it back with its next request. Any replica that holds the same
signing key can read it, so no server keeps per-robot state.

Format: ``v1.<payload>.<mac>``, both base64url without padding; payload is
zlib-compressed JSON; mac is HMAC-SHA256 over ``v1.<payload>``. Tokens are
integrity-checked, not encrypted (a heightmap patch is no secret). A token is
bound to the policy *contract* (k, crop size, heightmap grid), not to the
weights: the held patch means the same to every checkpoint of one contract, so
an episode survives a hot swap, while a token from another contract is refused.
"""

from __future__ import annotations

import base64
import binascii
import hashlib
import hmac
import json
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from shared.api import ApiError

PREFIX = "v1"
MIN_KEY_BYTES = 16


class StateTokenError(ApiError):
    """A forged, malformed, expired or other-contract token.

    Kinds: bad_state_token, state_token_expired, state_token_mismatch.
    """


@dataclass(frozen=True, eq=False)
class HandState:
    """What the server must remember across one request: the content of the hand."""

    held: NDArray[np.float32] | None
    """(crop, crop) patch of the pick that filled the hand (k = 2), else None."""
    held_below: float
    """How far the held object reaches below the TCP (pick z minus support height), metres."""
    version: str = ""
    """Policy version that minted the token (for logs; not checked)."""


def contract_id(k: int, crop_size: int, heightmap: dict[str, Any]) -> str:
    """A short digest of what a token's content depends on."""
    text = json.dumps(
        {"k": int(k), "crop": int(crop_size), "heightmap": heightmap},
        sort_keys=True,
        separators=(",", ":"),
    )
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _b64(raw: bytes) -> str:
    return base64.urlsafe_b64encode(raw).rstrip(b"=").decode("ascii")


def _unb64(text: str) -> bytes:
    return base64.urlsafe_b64decode(text + "=" * (-len(text) % 4))


class StateTokenCodec:
    """Mints and verifies state tokens with one secret key."""

    def __init__(
        self, key: bytes, ttl_s: float = 86400.0, clock: Callable[[], float] = time.time
    ) -> None:
        if len(key) < MIN_KEY_BYTES:
            raise ValueError(f"state-token key must have at least {MIN_KEY_BYTES} bytes")
        self._key = key
        self.ttl_s = ttl_s
        """Seconds a token stays valid (<= 0: forever)."""
        self._clock = clock

    def _mac(self, signed: bytes) -> bytes:
        return hmac.new(self._key, signed, hashlib.sha256).digest()

    def mint(self, contract: str, hand: HandState) -> str:
        """A token carrying ``hand`` for policies of ``contract``."""
        held = None
        shape: list[int] = []
        if hand.held is not None:
            arr = np.ascontiguousarray(hand.held, dtype="<f4")
            held, shape = _b64(arr.tobytes()), list(arr.shape)
        body = {
            "c": contract,
            "t": round(self._clock(), 3),
            "b": float(hand.held_below),
            "h": held,
            "s": shape,
            "v": hand.version,
        }
        payload = _b64(zlib.compress(json.dumps(body, separators=(",", ":")).encode(), 6))
        signed = f"{PREFIX}.{payload}"
        return f"{signed}.{_b64(self._mac(signed.encode()))}"

    def read(self, token: str, contract: str) -> HandState:
        """The hand state of a token, or StateTokenError (checked before anything is parsed)."""
        parts = token.split(".")
        if len(parts) != 3 or parts[0] != PREFIX:
            raise StateTokenError("bad_state_token", "state_token is not a token this server made")
        signed = f"{parts[0]}.{parts[1]}"
        try:
            mac = _unb64(parts[2])
        except (binascii.Error, ValueError):
            raise StateTokenError("bad_state_token", "state_token signature is malformed") from None
        if not hmac.compare_digest(mac, self._mac(signed.encode("utf-8", "replace"))):
            raise StateTokenError("bad_state_token", "state_token signature does not verify")
        try:
            body = json.loads(zlib.decompress(_unb64(parts[1])))
            if body["c"] != contract:
                raise StateTokenError(
                    "state_token_mismatch",
                    "state_token was minted for a policy with another contract "
                    "(k, crop size or heightmap grid); start the episode without a token",
                )
            if self.ttl_s > 0 and self._clock() - float(body["t"]) > self.ttl_s:
                raise StateTokenError("state_token_expired", "state_token has expired")
            held = None
            if body["h"] is not None:
                held = np.frombuffer(_unb64(body["h"]), dtype="<f4").reshape(body["s"]).copy()
            return HandState(held=held, held_below=float(body["b"]), version=str(body["v"]))
        except StateTokenError:
            raise
        except (KeyError, TypeError, ValueError, zlib.error) as e:
            # Only reachable with our own key: a token from an incompatible server build.
            raise StateTokenError("bad_state_token", f"state_token payload unreadable: {e}") from e
