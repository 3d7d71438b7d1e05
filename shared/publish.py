"""Push a checkpoint to a running policy server (``PUT /v1/policy``), e.g. from the learner.

The server validates the file and swaps it in atomically; a refused file
leaves the serving policy as it was and raises :class:`PublishError` here.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import httpx

POLICY_PATH = "/v1/policy"


class PublishError(RuntimeError):
    """The server refused the checkpoint, or could not be reached."""

    def __init__(self, status: int | None, kind: str, detail: Any) -> None:
        super().__init__(f"publish failed ({status or 'no answer'}, {kind}): {detail}")
        self.status = status
        """HTTP status, or None when no answer came."""
        self.kind = kind
        self.detail = detail


def policy_url(url: str) -> str:
    """``http://host:port`` or the full policy URL -> the ``/v1/policy`` URL."""
    base = url.rstrip("/")
    return base if base.endswith(POLICY_PATH) else base + POLICY_PATH


def publish_checkpoint(
    url: str,
    path: str | Path,
    token: str,
    timeout: float = 60.0,
    allow_contract_change: bool = False,
) -> dict[str, Any]:
    """Upload checkpoint ``path`` to the server at ``url``; returns the new /v1/policy info.

    ``token`` is the server's management bearer token.
    """
    raw = Path(path).read_bytes()
    params = {"allow_contract_change": "true"} if allow_contract_change else None
    try:
        r = httpx.put(
            policy_url(url),
            content=raw,
            params=params,
            headers={
                "Authorization": f"Bearer {token}",
                "Content-Type": "application/octet-stream",
            },
            timeout=timeout,
        )
    except httpx.HTTPError as e:
        raise PublishError(None, "unreachable", str(e)) from e
    try:
        body = r.json()
    except ValueError:
        body = {"error": "bad_response", "detail": r.text[:200]}
    if r.status_code != 200:
        raise PublishError(r.status_code, str(body.get("error", "error")), body.get("detail"))
    info: dict[str, Any] = body
    return info
